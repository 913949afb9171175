"""``python -m evtele``: the same command line as ``evtele``."""

import sys

from evtele.cli import main

sys.exit(main())
