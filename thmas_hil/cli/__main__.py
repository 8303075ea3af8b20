"""``python -m thmas_hil.cli``: the console script."""

import sys

from thmas_hil.cli import entry_point

sys.exit(entry_point())
