"""Files that appear complete or not at all.

Every output file is written under a temporary name beside its final one,
``.partial-<name>`` (the suffix is kept, so that libraries that choose the format by the
suffix still see it), and renamed when complete; a failure removes the temporary file.  A
failed run therefore never leaves a file that looks finished.
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

PARTIAL_PREFIX = ".partial-"


def partial_name(path: str) -> str:
    """The temporary name of ``path`` while it is being written."""
    folder, name = os.path.split(path)
    return os.path.join(folder, PARTIAL_PREFIX + name)


@contextlib.contextmanager
def atomic_path(path: str) -> Iterator[str]:
    """Yield the temporary name to write; rename it to ``path`` when the block succeeds,
    remove it when the block fails.  Not collective."""
    tmp = partial_name(path)
    try:
        yield tmp
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise
    os.replace(tmp, path)


def write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path`` atomically.  Not collective."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
