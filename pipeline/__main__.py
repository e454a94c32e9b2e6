"""``python -m pipeline``: see ``pipeline.cli``."""

import sys

from pipeline.cli import main

# The guard matters: a LocalCluster starts its workers with multiprocessing, which re-imports __main__.
if __name__ == "__main__":
    sys.exit(main())
