"""``python -m loopgap``."""

import sys

from loopgap.cli import main

sys.exit(main())
