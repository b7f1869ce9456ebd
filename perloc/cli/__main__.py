"""``python -m perloc.cli``."""

import sys

from perloc.cli import main

sys.exit(main())
