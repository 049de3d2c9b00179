"""``python -m instructmpc``: the command line (see :mod:`instructmpc.cli`)."""

import sys

from .cli import main

sys.exit(main())
