"""The drawing conventions shared by petscavg's figures: style, pages, slices and axes.

2D fields are drawn as they are, 3D fields on their three mid planes (:class:`Plane`); axes are
in Omega = [0, 1]^d with the y axis down for image inputs, as in the image; files are written
atomically.  Only matplotlib's object-oriented API with the Agg canvas is used.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from ..output.atomic import atomic_path
from .result import Result

log = logging.getLogger(__name__)


DPI = 110


# mathtext in Computer Modern: its fontset maps \mathcal to a font of its own (the default
# DejaVu fontset hands the name "cal" to FreeType as a file name, and a file or folder named
# "cal" in the working directory then broke the energy figure)
STYLE = {"font.size": 10, "axes.titlesize": 10.5, "figure.titlesize": 13,
          "axes.labelsize": 10, "legend.fontsize": 8.5, "image.interpolation": "nearest",
          "mathtext.fontset": "cm"}


SHAPE_COLOURS = ["tab:blue", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
                  "tab:cyan", "tab:gray"]


@dataclass(frozen=True)
class Plane:
    """A plane of Omega shown as an image: all of Omega in 2D, a mid slice in 3D.

    ``normal`` is the axis (0, 1, 2 = x, y, z) held at 1/2 (None in 2D); ``axes`` are the
    (horizontal, vertical) axes of the picture.
    """

    normal: Optional[int]
    axes: tuple

    @property
    def name(self) -> str:
        return "" if self.normal is None else f"{'xyz'[self.normal]} = 1/2"

    def nodes(self, field: np.ndarray) -> np.ndarray:
        """(vertical, horizontal) array of a node field (vector components kept last)."""
        if self.normal is None:
            return field
        return np.take(field, (field.shape[0] - 1) // 2, axis=2 - self.normal)

    def cells(self, field: np.ndarray) -> np.ndarray:
        """Cell field on the plane: the mean of the two cell layers that meet there."""
        if self.normal is None:
            return field
        m = field.shape[0] // 2
        axis = 2 - self.normal
        return 0.5 * (np.take(field, m - 1, axis=axis) + np.take(field, m, axis=axis))

    def in_plane(self, vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (horizontal, vertical) components of a node vector field on the plane."""
        on = self.nodes(vectors)
        return on[..., self.axes[0]], on[..., self.axes[1]]


def planes(dim: int) -> list[Plane]:
    if dim == 2:
        return [Plane(None, (0, 1))]
    # dropping the normal's C axis leaves the others in C order: rows = the larger axis
    return [Plane(k, tuple(a for a in range(3) if a != k)) for k in range(3)]


def new_figure(ncols: int, nrows: int, width: float = 3.1, height: float = 3.0):
    import warnings

    with warnings.catch_warnings():
        # mplot3d is not used; its toolkit may come from another matplotlib on the path
        # (Debian's, beside a virtual environment's), which only makes matplotlib warn
        warnings.filterwarnings("ignore", message="Unable to import Axes3D")
        from matplotlib.figure import Figure

    return Figure(figsize=(width * ncols + 0.6, height * nrows + 0.9), dpi=DPI,
                  layout="constrained")


def set_title(fig, *pieces: str) -> None:
    """Figure title from pieces (never split), joined greedily into lines that fit the width."""
    import re

    limit = max(30, int(fig.get_figwidth() * 10.5))  # characters of 13 pt text per line
    shown = lambda text: len(re.sub(r"\\[a-zA-Z]+|[${}^_]", "x", text))  # noqa: E731

    lines: list[str] = []
    for piece in pieces:
        if lines and shown(lines[-1]) + 2 + shown(piece) <= limit:
            lines[-1] += "; " + piece
        else:
            lines.append(piece)
    fig.suptitle("\n".join(lines))


def save_png(fig, path: str) -> str:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI, bbox_inches="tight")  # keeps legends below
    return path


def check_png(path: str) -> None:
    """Raise if the PNG at ``path`` is missing or of one colour (a blank picture)."""
    from matplotlib import image

    pixels = image.imread(path)
    if pixels.ndim < 2 or pixels.size == 0 or float(np.ptp(pixels[..., :3])) == 0.0:
        raise RuntimeError(f"{path}: the picture is blank")


def paged(stem: str, items: Sequence, per_page: int) -> list[tuple[str, Sequence]]:
    """(file name, items) for pages of at most ``per_page`` items: stem.png, stem_2.png, ..."""
    pages = [items[k:k + per_page] for k in range(0, len(items), per_page)] or [items]
    return [(f"{stem}.png" if p == 0 else f"{stem}_{p + 1}.png", chunk)
            for p, chunk in enumerate(pages)]


def y_down(result: Result) -> bool:
    """Image inputs: their y axis runs down the image, so show Omega's y axis downwards."""
    return result.dim == 2 and result.frames[0].units == "pixel"


def frame_axes(ax, result: Result, plane: Plane, labels: bool = True) -> None:
    h = result.h
    ax.set_xlim(-h / 2, 1 + h / 2)
    ax.set_ylim((1 + h / 2, -h / 2) if y_down(result) else (-h / 2, 1 + h / 2))
    ax.set_aspect("equal")
    if labels:
        ax.set_xlabel("xyz"[plane.axes[0]])
        ax.set_ylabel("xyz"[plane.axes[1]])
    ax.tick_params(labelsize=8)


def finite(ax, data: np.ndarray, what: str) -> bool:
    """False (and a note in the panel instead of an empty picture) if no value is finite."""
    if np.isfinite(data).any():
        return True
    log.warning("%s: no finite values to show", what)
    ax.text(0.5, 0.5, f"{what}:\nno finite values", ha="center", va="center",
            transform=ax.transAxes, color="crimson")
    return False


def show_field(ax, result: Result, data: np.ndarray, cells: bool, **kwargs):
    h = result.h
    extent = (0.0, 1.0, 0.0, 1.0) if cells else (-h / 2, 1 + h / 2, -h / 2, 1 + h / 2)
    masked = np.ma.masked_invalid(data)
    return ax.imshow(masked, origin="lower", extent=extent, **kwargs)


def contour(ax, result: Result, field: np.ndarray, **kwargs) -> bool:
    """The 1/2 level line of a node field; False if the field does not cross 1/2."""
    if not (np.nanmin(field) < 0.5 < np.nanmax(field)):
        return False
    x = result.nodes
    ax.contour(x, x, field, levels=[0.5], **kwargs)
    return True


def scale_note(result: Result) -> str:
    frame = result.frames[0]
    if frame.units == "1":
        return r"$\Omega = [0, 1]^%d$" % result.dim
    return (r"$\Omega = [0, 1]^%d$; one unit of $\Omega$ is %.4g %s of input 0"
            % (result.dim, result.scale(0), frame.units))


def nice(x: float) -> float:
    """The smallest of 1, 1.5, 2, 3, 4, 5, 6, 8 times a power of ten that is >= x."""
    if not x > 0:
        return 0.0
    power = 10.0 ** math.floor(math.log10(x))
    for step in (1, 1.5, 2, 3, 4, 5, 6, 8, 10):
        if step * power >= x * (1 - 1e-12):
            return step * power
    return 10 * power


def isometry_range(values: Sequence[np.ndarray], centre: float,
                   factors: Optional[tuple] = None) -> tuple[float, float]:
    """Colour range around the isometry value ``centre`` (module docstring)."""
    if factors is not None:
        return factors[0] * centre, factors[1] * centre
    finite = np.concatenate([np.asarray(v, dtype=float).ravel() for v in values])
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return 0.97 * centre, 1.03 * centre
    low, high = np.percentile(finite, [2, 98])
    half = max(centre - low, high - centre, 1e-3 * centre)
    half = nice(half / centre) * centre
    return centre - half, centre + half
