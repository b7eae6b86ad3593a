"""`python -m singer` == the `singer` console script."""

import sys

from singer.cli import main

# The guard matters: spawn-started pool workers re-import the parent's __main__ module.
if __name__ == "__main__":
    sys.exit(main())
