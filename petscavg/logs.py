"""Logging set-up of the command-line entries (``python -m petscavg``, ``python -m petscavg.post``).

Modules log through ``logging.getLogger(__name__)`` and never configure handlers; only an entry
point calls :func:`configure_logging`.  Rank 0 logs at INFO to stdout (with ``-quiet`` only
warnings and the records marked ``extra=ALWAYS``, such as the final line), the other ranks only
warnings, to stderr.  Once the output folder is known, :func:`log_to_file` adds the full INFO
log of rank 0 in a file (``OUTDIR/petscavg.log``), from the start of the run.
"""

from __future__ import annotations

import logging
import sys

# ``log.info(text, extra=ALWAYS)``: shown also with -quiet
ALWAYS = {"always": True}

_FORMAT = logging.Formatter("%(message)s")


class _Quiet(logging.Filter):
    """With -quiet: warnings and above, and the records marked ALWAYS."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING or getattr(record, "always", False)


class _Buffer(logging.Handler):
    """Keeps rank 0's records until the log file exists."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        if len(self.records) < 10000:
            self.records.append(record)


def _root() -> logging.Logger:
    return logging.getLogger("petscavg")


def configure_logging(rank: int = 0, quiet: bool = False) -> None:
    """Handlers of the ``petscavg`` logger for this rank.  Not collective."""
    handler = logging.StreamHandler(sys.stdout if rank == 0 else sys.stderr)
    handler.setFormatter(_FORMAT)
    root = _root()
    for old in root.handlers:
        if isinstance(old, logging.FileHandler):
            old.close()
    root.handlers[:] = [handler]
    if rank == 0:
        root.addHandler(_Buffer())
    root.setLevel(logging.INFO if rank == 0 else logging.WARNING)
    root.propagate = False
    set_quiet(quiet)


def set_quiet(quiet: bool) -> None:
    """-quiet: the terminal shows warnings, errors and the final line only.  Not collective."""
    for handler in _root().handlers:
        if type(handler) is logging.StreamHandler:
            for old in [f for f in handler.filters if isinstance(f, _Quiet)]:
                handler.removeFilter(old)
            if quiet:
                handler.addFilter(_Quiet())


def log_to_file(path: str) -> None:
    """Rank 0: write the whole log (INFO, also with -quiet) to ``path`` from now on, after
    the records logged so far.  Call on rank 0 only.  Not collective."""
    root = _root()
    handler = logging.FileHandler(path, mode="w", encoding="utf-8")
    handler.setFormatter(_FORMAT)
    handler.setLevel(logging.INFO)
    for buffered in [h for h in root.handlers if isinstance(h, _Buffer)]:
        for record in buffered.records:
            handler.handle(record)
        root.removeHandler(buffered)
    root.addHandler(handler)


def to_file_only(text: str) -> None:
    """Add a line to the log file (if there is one) but not to the terminal: an error that
    the caller prints on stderr itself.  Not collective."""
    record = logging.LogRecord("petscavg", logging.ERROR, __file__, 0, text, None, None)
    for handler in _root().handlers:
        if isinstance(handler, (logging.FileHandler, _Buffer)):
            handler.handle(record)


def close_log_file() -> None:
    """Flush and close the log file (before the output folder may be removed).  Not collective."""
    root = _root()
    for handler in [h for h in root.handlers if isinstance(h, (logging.FileHandler, _Buffer))]:
        handler.close()
        root.removeHandler(handler)
