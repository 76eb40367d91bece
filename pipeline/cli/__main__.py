"""`python -m pipeline.cli`: the `whyfail` command without its console script."""

import sys

from pipeline.cli import main

if __name__ == "__main__":  # imported by a package walk, it runs nothing
    sys.exit(main())
