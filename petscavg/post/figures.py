"""PNG figures of a run, in the manner of the paper's figures 2.2, 2.4, 7.1, 8.5 and 8.7.

Read from ``average.h5`` (the finest level) and ``summary.json`` of OUTDIR:

* ``inputs.png``: the input phase fields v_i (grey: 0 on the shape's contour, 1 away from
  it) with the contour of the input mask chi_i = 1/2 (orange);
* ``average.png``: the average phase field V with the average object's contour,
  average_mask = 1/2 (red), and the contours of the deformed masks chi_i o Phi_i^-1 = 1/2
  (thin, one colour per shape): where they agree the shapes are matched;
* ``deformations.png``: one row per shape (figure 2.2 from left to right): v_i; Phi_i acting
  on a checkerboard, drawn as the *image under Phi_i of input i's checkerboard-textured
  domain*: every cell of the grid on Omega is drawn at its deformed position, light/dark grey
  outside input i, light/dark orange inside it (the shape's own texture carried along), with
  the average's contour on top, where the orange should land; |D Phi_i|_2 (isometry: sqrt d)
  and det D Phi_i (isometry: 1) on diverging colour maps centred on the isometry value; in 3D
  also |cof D Phi_i|_2 (figure 8.5);
* ``energy.png``: the energy terms against the alternation (figure 7.1), log scale, with the
  level changes marked: elastic W_i and mismatch F_i per shape, the length L[V], and the
  total E = sum_i (lambda_i W_i + gamma/n F_i) + mu L with its three weighted parts;
* ``surfaces.png`` (3D, drawn from :mod:`petscavg.post.surfaces`): the average surface and each
  input's surface coloured by its signed distance to the average (figure 8.7).

Drawing conventions (styles, slices, axes, files) are :mod:`petscavg.post.canvas`'s.
3D fields are shown on their mid slices x = 1/2, y = 1/2 and z = 1/2 (one row or column
each); the deformation on a slice is the in-plane part of Phi_i.  Coordinates are those of
Omega = [0, 1]^d; for image inputs the y axis points down, as in the image.  Only matplotlib's
object-oriented API with the Agg canvas is used: no screen is ever opened.

Colour ranges of |D Phi|_2 and det D Phi: a range given as factors of the isometry value
(``(0.97, 1.03)``: the paper's figure 2.4), or by default a symmetric range around it that
covers the 2nd to 98th percentiles of all shapes' values, rounded up to a round number.
"""

from __future__ import annotations

import logging
import math
import os
from typing import Optional

import numpy as np

from ..errors import UserError
from ..weights import parse_weights
from .canvas import (SHAPE_COLOURS, STYLE, Plane, check_png, contour, finite, frame_axes,
                     isometry_range, new_figure, nice, paged, planes, save_png, scale_note,
                     set_title, show_field)
from .result import Result, run_spread

log = logging.getLogger(__name__)

# surfaces.png draws at most about this many triangles per surface (matplotlib 3D is slow)
PICTURE_TRIANGLES = 40_000
# shapes per page of deformations.png (more make deformations_2.png, ...)
_PER_PAGE = {2: 6, 3: 2}
_INPUTS_PER_PAGE = {2: 30, 3: 8}
# checks per side of Omega in the deformed checkerboard, and nodes drawn per side at most
_CHECKS = 16
_MAX_MESH_NODES = 257
_CHECK_COLOURS = ["#f2f2f2", "#c4c4c4", "#fdae6b", "#d94801"]


# ---------------------------------------------------------------------------------------------
# Entries


def write_figures(outdir: str, comm=None, *, length_range: Optional[tuple] = None,
                  det_range: Optional[tuple] = None) -> list[str]:
    """Write the PNG figures of the run in ``outdir``; returns their paths (on rank 0).

    Collective: the figures are drawn spread over the ranks; a failure raises on every rank.
    """
    done = run_spread(comm, figure_tasks(outdir, length_range=length_range,
                                         det_range=det_range))
    return None if done is None else [p for paths in done for p in paths]


def figure_files(outdir: str, *, length_range: Optional[tuple] = None,
                 det_range: Optional[tuple] = None) -> list[str]:
    """The figures of :func:`write_figures`, drawn by this process alone.  Not collective."""
    return [p for task in figure_tasks(outdir, length_range=length_range, det_range=det_range)
            for p in task()]


def figure_tasks(outdir: str, *, length_range: Optional[tuple] = None,
                 det_range: Optional[tuple] = None) -> list:
    """One independent piece of work per figure (each reads the run itself and returns the
    paths it wrote, checked not blank), the costliest first, for :func:`run_spread`."""
    import matplotlib

    def task(draw, **kwargs):
        def work() -> list[str]:
            with matplotlib.rc_context(STYLE), Result(outdir) as result:
                written = draw(result, **kwargs)
            written = [written] if isinstance(written, str) else list(written or [])
            for path in written:
                check_png(path)
            return written
        return work

    return [task(draw_deformations, length_range=length_range, det_range=det_range),
            task(draw_energy), task(draw_inputs), task(draw_average)]


# ---------------------------------------------------------------------------------------------
# Slices: 2D fields as they are, 3D fields on their three mid planes


# ---------------------------------------------------------------------------------------------
# Helpers


# ---------------------------------------------------------------------------------------------
# inputs.png, average.png


def draw_inputs(result: Result) -> list[str]:
    n, dim = result.n_shapes, result.dim
    written = []
    for name, shapes in paged("inputs", list(range(n)), _INPUTS_PER_PAGE[dim]):
        if dim == 2:
            ncols = min(len(shapes), 5)
            nrows = math.ceil(len(shapes) / ncols)
            cells = [(i, planes(2)[0]) for i in shapes]
        else:
            ncols, nrows = 3, len(shapes)
            cells = [(i, p) for i in shapes for p in planes(3)]
        fig = new_figure(ncols, nrows)
        axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False)).ravel()
        im = None
        for ax, (i, plane) in zip(axes, cells):
            v = plane.nodes(result[f"input_{i}"])
            chi = plane.nodes(result[f"mask_{i}"])
            if finite(ax, v, f"v_{i}"):
                im = show_field(ax, result, v, cells=False, cmap="gray", vmin=0.0, vmax=1.0)
            contour(ax, result, chi, colors="tab:orange", linewidths=1.2)
            where = f", {plane.name}" if plane.name else ""
            ax.set_title(f"$v_{{{i}}}$: {result.label(i)}{where}")
            frame_axes(ax, result, plane)
        for ax in axes[len(cells):]:
            ax.set_axis_off()
        if im is not None:
            fig.colorbar(im, ax=axes.tolist(), shrink=0.6,
                         label="phase field $v_i$ (0 on the contour)")
        set_title(fig, "Inputs: phase fields $v_i$ and masks $\\chi_i = 1/2$ (orange)",
               f"level {result.level} ({result.n}$^{dim}$ nodes)", scale_note(result))
        written.append(save_png(fig, os.path.join(result.outdir, name)))
    return written


def draw_average(result: Result) -> str:
    dim = result.dim
    shown = planes(dim)
    fig = new_figure(len(shown), 1, width=5.6 if dim == 2 else 3.6,
                  height=4.6 if dim == 2 else 3.5)
    axes = np.atleast_1d(fig.subplots(1, len(shown), squeeze=False)).ravel()
    V = result["V"]
    average = result["average_mask"]
    deformed = [result[f"deformed_mask_{i}"] for i in range(result.n_shapes)]
    im = None
    for ax, plane in zip(axes, shown):
        values = plane.nodes(V)
        if finite(ax, values, "V"):
            im = show_field(ax, result, values, cells=False, cmap="gray", vmin=0.0, vmax=1.0)
        handles = []
        from matplotlib.lines import Line2D

        for i, field in enumerate(deformed):
            colour = SHAPE_COLOURS[i % len(SHAPE_COLOURS)]
            if contour(ax, result, plane.nodes(field), colors=colour, linewidths=0.9,
                        linestyles="--"):
                handles.append(Line2D([], [], color=colour, ls="--", lw=0.9,
                                      label=f"$\\chi_{{{i}}}\\circ\\Phi_{{{i}}}^{{-1}}$"))
        if contour(ax, result, plane.nodes(average), colors="red", linewidths=2.0):
            handles.insert(0, Line2D([], [], color="red", lw=2.0, label="average object"))
        if handles and (plane.normal is None or plane.normal == 0) and len(handles) <= 9:
            ax.legend(handles=handles, loc="lower right", framealpha=0.85)
        ax.set_title("$V$" + (f", {plane.name}" if plane.name else ""))
        frame_axes(ax, result, plane)
    if im is not None:
        fig.colorbar(im, ax=axes.tolist(), shrink=0.8, label="average phase field $V$")
    set_title(fig, f"Average of {result.n_shapes} shapes: phase field $V$",
           "average object: average_mask = 1/2 (red)", scale_note(result))
    return save_png(fig, os.path.join(result.outdir, "average.png"))


# ---------------------------------------------------------------------------------------------
# deformations.png


def _checkerboard(ax, result: Result, plane: Plane, displacement: np.ndarray,
                  mask: np.ndarray) -> None:
    """The image under Phi of the checkerboard-textured plane (module docstring)."""
    from matplotlib.colors import ListedColormap

    n = result.n
    stride = 1
    while (n - 1) // stride + 1 > _MAX_MESH_NODES:
        stride *= 2
    x = result.nodes[::stride]
    ux, uy = (c[::stride, ::stride] for c in plane.in_plane(displacement))
    inside = plane.nodes(mask)[::stride, ::stride]
    X = x[None, :] + ux
    Y = x[:, None] + uy
    centres = 0.5 * (x[1:] + x[:-1])
    checks = np.floor(centres * _CHECKS).astype(int)
    parity = (checks[:, None] + checks[None, :]) % 2
    within = 0.25 * (inside[1:, 1:] + inside[:-1, 1:] + inside[1:, :-1] + inside[:-1, :-1])
    codes = parity + 2 * (within > 0.5)
    ax.pcolormesh(X, Y, codes, cmap=ListedColormap(_CHECK_COLOURS), vmin=-0.5, vmax=3.5,
                  shading="flat", antialiased=False, rasterized=True)


def _colourbar(fig, im, axes, label: str) -> None:
    fig.colorbar(im, ax=list(axes), location="bottom", shrink=0.85, aspect=30, pad=0.02,
                 label=label)


def draw_deformations(result: Result, length_range: Optional[tuple] = None,
                      det_range: Optional[tuple] = None) -> list[str]:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    dim, n_shapes = result.dim, result.n_shapes
    root = math.sqrt(dim)
    lengths = [result[f"length_{i}"] for i in range(n_shapes)]
    dets = [result[f"det_{i}"] for i in range(n_shapes)]
    areas = [result[f"area_{i}"] for i in range(n_shapes)] if dim == 3 else []
    length_lim = isometry_range(lengths, root, length_range)
    det_lim = isometry_range(dets, 1.0, det_range)
    area_lim = isometry_range(areas, root, length_range) if areas else None
    columns = [("input", None), ("deformation", None),
               ("length", length_lim)] + ([("area", area_lim)] if dim == 3 else []) \
        + [("det", det_lim)]
    average = result["average_mask"]
    written = []
    for name, shapes in paged("deformations", list(range(n_shapes)), _PER_PAGE[dim]):
        rows = [(i, plane) for i in shapes for plane in planes(dim)]
        fig = new_figure(len(columns), len(rows), width=2.9, height=2.85)
        axes = fig.subplots(len(rows), len(columns), squeeze=False)
        images = {}
        for r, (i, plane) in enumerate(rows):
            where = f", {plane.name}" if plane.name else ""
            fields = {"length": lengths[i], "det": dets[i]}
            if dim == 3:
                fields["area"] = areas[i]
            for c, (kind, lim) in enumerate(columns):
                ax = axes[r, c]
                frame_axes(ax, result, plane, labels=(c == 0 or r == len(rows) - 1))
                if kind == "input":
                    v = plane.nodes(result[f"input_{i}"])
                    if finite(ax, v, f"v_{i}"):
                        show_field(ax, result, v, cells=False, cmap="gray", vmin=0.0, vmax=1.0)
                    contour(ax, result, plane.nodes(result[f"mask_{i}"]), colors="tab:orange",
                             linewidths=1.0)
                    ax.set_title(f"$v_{{{i}}}$: {result.label(i)}{where}")
                elif kind == "deformation":
                    _checkerboard(ax, result, plane, result[f"displacement_{i}"],
                                  result[f"mask_{i}"])
                    contour(ax, result, plane.nodes(average), colors="red", linewidths=1.0)
                    ax.set_title(f"$\\Phi_{{{i}}}$ on a checkerboard{where}")
                else:
                    data = plane.cells(fields[kind])
                    label = {"length": f"$|D\\Phi_{{{i}}}|_2$",
                             "area": f"$|\\mathrm{{cof}}\\,D\\Phi_{{{i}}}|_2$",
                             "det": f"$\\det D\\Phi_{{{i}}}$"}[kind]
                    if finite(ax, data, kind):
                        images[kind] = show_field(ax, result, data, cells=True, cmap="RdBu_r",
                                              vmin=lim[0], vmax=lim[1])
                        ax.set_title(f"{label}{where}\n[{np.nanmin(data):.4g}, "
                                     f"{np.nanmax(data):.4g}]", fontsize=9.5)
                    else:
                        ax.set_title(f"{label}{where}")
        legend = [Patch(facecolor=_CHECK_COLOURS[0], edgecolor="0.5", label="outside $\\chi_i$"),
                  Patch(facecolor=_CHECK_COLOURS[3], edgecolor="0.5", label="inside $\\chi_i$"),
                  Line2D([], [], color="red", lw=1.0, label="average object")]
        # below the panels; plain "lower left" + anchor works with matplotlib 3.6 (Debian's,
        # pulled in by paraview) as well as with newer releases ("outside ..." needs 3.7)
        fig.legend(handles=legend, loc="upper left", bbox_to_anchor=(0.0, 0.0), ncol=3,
                   frameon=False)
        iso = "\\sqrt{%d}" % dim
        bars = {"length": f"$|D\\Phi|_2$ (isometry ${iso}$)",
                "area": f"$|\\mathrm{{cof}}\\,D\\Phi|_2$ (isometry ${iso}$)",
                "det": "$\\det D\\Phi$ (isometry 1)"}
        for c, (kind, _) in enumerate(columns):
            if kind in images:
                _colourbar(fig, images[kind], axes[:, c], bars[kind])
        set_title(fig, "Deformations $\\Phi_i$ onto the average: $v_i$",
               "the image under $\\Phi_i$ of input $i$'s checkerboard-textured domain (orange: "
               "the shape)", "local change of length and volume (blue: compressed, red: "
               "stretched, white: isometric)")
        written.append(save_png(fig, os.path.join(result.outdir, name)))
    return written


# ---------------------------------------------------------------------------------------------
# energy.png


def _positive(values) -> np.ndarray:
    a = np.asarray(values, dtype=float)
    return np.where(np.isfinite(a) & (a > 0), a, np.nan)


def draw_energy(result: Result) -> Optional[str]:
    summary = result.summary()
    history = (summary or {}).get("history") or []
    fig = new_figure(2, 2, width=5.4, height=3.5)
    axes = fig.subplots(2, 2, squeeze=False).ravel()
    if not history:
        for ax in axes:
            ax.text(0.5, 0.5, "no energy history (summary.json)", ha="center", va="center",
                    transform=ax.transAxes)
            ax.set_axis_off()
        fig.suptitle("Energy history")
        return save_png(fig, os.path.join(result.outdir, "energy.png"))
    n = result.n_shapes
    params = (summary or {}).get("parameters") or result.parameters
    gamma, mu = float(params.get("gamma", 1.0)), float(params.get("mu", 1.0))
    weights = _weights(params.get("weights", ""), n)
    x = np.arange(1, len(history) + 1)
    elastic = np.array([h["elastic"] for h in history], dtype=float).reshape(len(history), -1)
    mismatch = np.array([h["mismatch"] for h in history], dtype=float).reshape(len(history), -1)
    length = np.array([h["length"] for h in history], dtype=float)
    total = np.array([h["energy"] for h in history], dtype=float)
    levels = [h["level"] for h in history]
    labels = [result.label(i) for i in range(n)]
    many = n > 8

    def per_shape(ax, values, title):
        for i in range(values.shape[1]):
            ax.plot(x, _positive(values[:, i]), lw=0.9 if many else 1.4,
                    color=SHAPE_COLOURS[i % len(SHAPE_COLOURS)],
                    ls="-" if i < len(SHAPE_COLOURS) else "--",
                    label=None if many else f"{i}: {labels[i]}")
        ax.set_title(title + (f" ({n} shapes)" if many else ""))
        if not many:
            ax.legend(loc="best")

    per_shape(axes[0], elastic, "elastic energy $\\mathcal{W}_i[\\Phi_i]$")
    per_shape(axes[1], mismatch, "mismatch $\\mathcal{F}_i[\\Phi_i, V]$")
    axes[2].plot(x, _positive(length), color="k", lw=1.4)
    axes[2].set_title("length $\\mathcal{L}[V]$")
    ax = axes[3]
    ax.plot(x, _positive(total), color="k", lw=1.8, label="total $E$")
    ax.plot(x, _positive(elastic @ weights), color="tab:blue", lw=1.1, ls="--",
            label="$\\sum_i \\lambda_i \\mathcal{W}_i$")
    ax.plot(x, _positive(gamma / n * mismatch.sum(axis=1)), color="tab:orange", lw=1.1,
            ls="--", label=f"$\\gamma/n \\sum_i \\mathcal{{F}}_i$ ($\\gamma$ = {gamma:g})")
    ax.plot(x, _positive(mu * length), color="tab:green", lw=1.1, ls="--",
            label=f"$\\mu \\mathcal{{L}}$ ($\\mu$ = {mu:g})")
    ax.set_title("total energy $E$ and its weighted parts")
    ax.legend(loc="best")
    changes = [k for k in range(1, len(levels)) if levels[k] != levels[k - 1]]
    starts = [0] + changes
    for ax in axes:
        finite = [ln.get_ydata() for ln in ax.get_lines()]
        finite = np.concatenate([np.asarray(f, dtype=float) for f in finite]) if finite else []
        if np.isfinite(finite).any():
            ax.set_yscale("log")
            _short_log_labels(ax, finite)
        else:
            ax.text(0.5, 0.5, "no positive finite values", ha="center", va="center",
                    transform=ax.transAxes, color="crimson")
        for k in changes:
            ax.axvline(k + 0.5, color="0.55", lw=0.8, ls=":")
        for k in starts:
            ax.text(k + 1, 1.0, f" L{levels[k]}", transform=ax.get_xaxis_transform(),
                    va="top", ha="left", fontsize=8, color="0.35")
        ax.set_xlabel("alternation (v-step + deformation steps)")
        ax.grid(True, which="major", alpha=0.3)
        ax.set_xlim(0.5, len(history) + 0.5)
    set_title(fig, "Energy during the iteration (figure 7.1)",
           "dotted lines: prolongation to the next level")
    return save_png(fig, os.path.join(result.outdir, "energy.png"))


def _short_log_labels(ax, values: np.ndarray) -> None:
    """Plain tick labels (1.4, 0.9) on a log axis that spans less than two decades."""
    from matplotlib.ticker import FuncFormatter

    values = values[np.isfinite(values)]
    if values.size and np.log10(values.max() / values.min()) < 2:
        plain = FuncFormatter(lambda v, _: f"{v:.3g}")
        ax.yaxis.set_major_formatter(plain)
        ax.yaxis.set_minor_formatter(plain)


def _weights(text: str, n: int) -> np.ndarray:
    """The run's weights; 1/n each if the file's value does not fit (an old or edited file)."""
    try:
        return np.array(parse_weights(text, n))
    except UserError:
        return np.full(n, 1.0 / n)


# ---------------------------------------------------------------------------------------------
# surfaces.png


def surface_figure(result: Result, average: tuple, inputs: list) -> str:
    """``surfaces.png``: the average surface, and each input's coloured by ``distance``.

    ``average`` is (points, triangles) in Omega; ``inputs`` holds (i, points, triangles,
    distance) with points in Omega (the aligned placement) and distance in physical units.
    Not collective.
    """
    import matplotlib
    from matplotlib import cm
    from matplotlib.colors import Normalize

    with matplotlib.rc_context(STYLE):
        panels = 1 + len(inputs)
        ncols = min(panels, 4)
        nrows = math.ceil(panels / ncols)
        fig = new_figure(ncols, nrows, width=3.4, height=3.3)
        units = result.frames[0].units
        values = np.concatenate([d for _, _, _, d in inputs]) if inputs else np.zeros(1)
        span = float(np.percentile(np.abs(values), 98)) if values.size else 0.0
        span = nice(span) if span > 0 else 1e-3 * result.scale(0)
        norm = Normalize(-span, span)
        cmap = matplotlib.colormaps["RdBu_r"]
        _mesh_axes(fig, nrows, ncols, 1, average[0], average[1], None, "average shape")
        for k, (i, points, faces, distance) in enumerate(inputs):
            face_values = distance[faces].mean(axis=1)
            _mesh_axes(fig, nrows, ncols, k + 2, points, faces, cmap(norm(face_values)),
                       f"{i}: {result.label(i)}\n|distance| mean {np.mean(np.abs(distance)):.3g}, "
                       f"max {np.max(np.abs(distance)):.3g}")
        mappable = cm.ScalarMappable(norm=norm, cmap=cmap)
        shown = "units of $\\Omega$" if units == "1" else units
        fig.colorbar(mappable, ax=fig.axes, shrink=0.75,
                     label=f"signed distance to the average\nsurface ({shown}; < 0 inside)")
        set_title(fig, "Input surfaces coloured by the distance of their image under $\\Phi_i$ to "
               "the average surface (figure 8.7)", scale_note(result))
        path = save_png(fig, os.path.join(result.outdir, "surfaces.png"))
    check_png(path)
    return path


def _mesh_axes(fig, nrows: int, ncols: int, index: int, points: np.ndarray,
               faces: np.ndarray, colours, title: str) -> None:
    """One shaded triangle surface, orthographic view drawn back to front (painter's order).

    Plain 2D polygons, not mplot3d: its toolkit may come from another matplotlib on the
    path (Debian's, next to a virtual environment's), and it is slow for big surfaces.
    """
    from matplotlib.collections import PolyCollection

    ax = fig.add_subplot(nrows, ncols, index)
    azimuth, elevation = np.radians(-60.0), np.radians(22.0)
    # view axes: right, up and towards the viewer, for a camera at (azimuth, elevation)
    towards = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                        np.sin(elevation)])
    right = np.cross([0.0, 0.0, 1.0], towards)
    right /= np.linalg.norm(right)
    up = np.cross(towards, right)
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    view = (points - centre) @ np.stack([right, up, towards], axis=1)
    tri = view[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
    light = np.array([-0.35, 0.45, 0.82])
    shade = 0.35 + 0.65 * np.clip(normal @ (light / np.linalg.norm(light)), 0.0, 1.0)
    base = np.tile([0.72, 0.74, 0.80, 1.0], (faces.shape[0], 1)) if colours is None \
        else np.array(colours, dtype=float)
    base[:, :3] *= shade[:, None]
    facing = normal[:, 2] > 0  # closed surface: the back faces are hidden anyway
    order = np.argsort(tri[facing, :, 2].mean(axis=1))
    ax.add_collection(PolyCollection(tri[facing][order][:, :, :2], facecolors=base[facing][order],
                                     edgecolors="none", antialiased=False, rasterized=True))
    half = 0.55 * float(np.ptp(view[:, :2], axis=0).max())
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.set_axis_off()
    # axis directions, as a small tripod in the corner
    for k, name in enumerate("xyz"):
        e = np.eye(3)[k] @ np.stack([right, up, towards], axis=1)
        origin = np.array([-0.85, -0.85]) * half
        ax.annotate("", xy=origin + 0.18 * half * e[:2], xytext=origin,
                    arrowprops=dict(arrowstyle="->", lw=0.8, color="0.3"))
        ax.text(*(origin + 0.24 * half * e[:2]), name, fontsize=7, color="0.3",
                ha="center", va="center")
    ax.set_title(title, fontsize=9)
