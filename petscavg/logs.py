"""Logging set-up of the command-line entries (``python -m petscavg``, ``python -m petscavg.post``).

Modules log through ``logging.getLogger(__name__)`` and never configure handlers; only an entry
point calls :func:`configure_logging`.  Rank 0 logs at INFO to stdout, the other ranks only
warnings, to stderr.
"""

from __future__ import annotations

import logging
import sys


def configure_logging(rank: int = 0) -> None:
    """Handlers of the ``petscavg`` logger for this rank.  Not collective."""
    handler = logging.StreamHandler(sys.stdout if rank == 0 else sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    root = logging.getLogger("petscavg")
    root.handlers[:] = [handler]
    root.setLevel(logging.INFO if rank == 0 else logging.WARNING)
    root.propagate = False
