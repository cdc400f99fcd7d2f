"""``python -m racelog``: the command line."""

import sys

from racelog.cli import main

sys.exit(main())
