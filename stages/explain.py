import sys

from pipeline.cli import stage_main

# The guard matters here: the worker pool starts processes with "spawn", which imports
# the main script again.
if __name__ == "__main__":
    sys.exit(stage_main("explain"))
