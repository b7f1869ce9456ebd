"""``python -m perloc.cli``."""

import sys

from perloc.cli import main

# under the guard: Dask's worker processes import this module again, and must not run it
if __name__ == "__main__":
    sys.exit(main())
