import sys

from pipeline.cli import stage_main

sys.exit(stage_main("adapt"))
