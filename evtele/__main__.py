"""``python -m evtele``: the same command line as ``evtele``."""

from evtele.cli import entry

entry()
