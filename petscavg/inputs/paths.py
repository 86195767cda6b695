"""Input paths: globs and ``.txt`` lists expanded, suffixes recognised, files checked.

Not collective: pure Python, the same result on every rank.
"""

from __future__ import annotations

import glob
import os
import re
from typing import Optional


from ..errors import UserError


IMAGE_SUFFIXES = (".png", ".gif", ".tif", ".tiff", ".bmp", ".pgm", ".ppm", ".pbm", ".pnm",
                  ".jpg", ".jpeg")


NIFTI_SUFFIXES = (".nii", ".nii.gz")


ARRAY_SUFFIXES = (".npy", ".npz", ".h5", ".hdf5")


GIFTI_SUFFIXES = (".gii", ".gii.gz")


def expand_inputs(items: list[str]) -> list[str]:
    """Expand globs (sorted) and list files (``.txt``, one path per line) into file paths.

    Lines of a list file are paths relative to the list file's folder (absolute paths and
    ``~`` are kept); blank lines and lines starting with ``#`` are skipped; lines may be globs
    or list files themselves.  Other items are returned unchanged (their existence is checked
    when they are read).  A glob that matches nothing is a UserError.
    """
    out: list[str] = []
    for item in items:
        out.extend(_expand(item, depth=0))
    return out


def _expand(item: str, depth: int) -> list[str]:
    if depth > 8:
        raise UserError(f"{item}: list files nest more than 8 deep (does a list include itself?)")
    item = os.path.expanduser(item)
    if glob.has_magic(item):
        matches = sorted(glob.glob(item))
        if not matches:
            raise UserError(f"{item}: no file matches this pattern")
        return [p for m in matches for p in _expand_file(m, depth)]
    return _expand_file(item, depth)


def _expand_file(path: str, depth: int) -> list[str]:
    if not path.lower().endswith(".txt"):
        return [path]
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except FileNotFoundError:
        raise UserError(f"{path}: no such list file") from None
    except (OSError, UnicodeDecodeError) as err:
        raise UserError(f"{path}: cannot read the list file ({one_line(err)})") from None
    base = os.path.dirname(path)
    out = []
    for number, line in enumerate(lines, 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if _numbers(line):
            raise UserError(f"{path}: line {number} holds numbers, not a file name: a .txt "
                            "input is a list of input files, one per line (coordinates of "
                            "outlines are not read; rasterise them to images first)")
        line = os.path.expanduser(line)
        out.extend(_expand(line if os.path.isabs(line) else os.path.join(base, line), depth + 1))
    if not out:
        raise UserError(f"{path}: the list file names no input")
    return out


def _numbers(line: str) -> bool:
    """Whether a line is whitespace- or comma-separated numbers only (a table, not a path)."""
    try:
        for token in line.replace(",", " ").split():
            float(token)
    except ValueError:
        return False
    return True


def one_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


def file_suffix(path: str) -> str:
    low = path.lower()
    for double in (".nii.gz", ".gii.gz"):
        if low.endswith(double):
            return double
    return os.path.splitext(low)[1]


_DATASET = re.compile(r"^(?P<file>.+\.(?:h5|hdf5|npz)):(?P<key>.+)$", re.IGNORECASE)


def split_dataset(path: str) -> tuple[str, Optional[str]]:
    """``file.h5:/group/data`` -> ("file.h5", "/group/data"); other paths -> (path, None)."""
    m = _DATASET.match(path)
    if m and not os.path.exists(path):
        return m.group("file"), m.group("key")
    return path, None


def check_file(path: str) -> None:
    if not os.path.exists(path):
        raise UserError(f"{path}: no such file")
    if os.path.isdir(path):
        raise UserError(f"{path}: is a folder, not a file")
    if not os.access(path, os.R_OK):
        raise UserError(f"{path}: permission denied")
    if os.path.isfile(path) and os.path.getsize(path) == 0:
        raise UserError(f"{path}: the file is empty")
