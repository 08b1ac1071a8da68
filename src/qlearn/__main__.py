"""``python -m qlearn ...``: the same as the ``qlearn`` console script."""

import sys

from qlearn.cli import main

sys.exit(main())
