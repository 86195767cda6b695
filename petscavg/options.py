"""Every parameter of a run, read from the PETSc options database (one place for defaults).

Options have no prefix (``-gamma 1e7``); each solver reads its own options under its prefix:
``-v_`` (KSP of the phase-field system), ``-phi_`` (TAO of each deformation), ``-riesz_``
(KSP of the H1 Riesz map), ``-seg_`` (KSP of the Ambrosio-Tortorelli segmentation).
An options file is a list of options: ``-options_file inputs/bars2d.opts``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields
from typing import Optional

from petsc4py import PETSc

from .errors import UserError

DEFAULT_SHAPES = "bar:180,bar:118"

# name, type, default, help.  The table is the documentation (``-help`` prints it).
OPTIONS = [
    ("shapes", str, DEFAULT_SHAPES,
     "comma list of inputs: files or generated shapes bar:ANGLE (2D), cylinder:ANGLE (3D)"),
    ("outdir", str, "", "output directory (default ./petscavg-output/<case>)"),
    ("case", str, "", "name of the run (default: the options file's name, or bars2d)"),
    ("level", int, 8, "finest level L: grid of 2^L + 1 nodes per direction"),
    ("coarse_level", int, 4, "coarsest level l0 of the multilevel scheme"),
    ("gamma", float, 1e7, "weight of the mismatch F (gamma)"),
    ("mu", float, 1e-2, "weight of the length L of the average (mu > 0)"),
    ("a1", float, 1e10, "weight of the length change term of W"),
    ("a2", float, 0.0, "weight of the area change term of W (3D)"),
    ("a3", float, 1e10, "weight of the volume change term of W"),
    ("p", float, 4.0, "exponent p of (I1 - d)^(p/2)"),
    ("q", float, 4.0, "exponent q of (I2 - d)^(q/2)"),
    ("r", float, 2.0, "exponent r of the volume term"),
    ("s", float, 2.0, "exponent s of the volume term"),
    ("delta", float, 1e-4, "stiffness of the soft material outside the objects"),
    ("elastic_domain", str, "object",
     "object: soft material outside the objects; homogeneous: uniform material (fig. 4.1)"),
    ("weights", str, "", "comma list of per-shape weights lambda_i (normalised; default 1/n)"),
    ("eps_factor", float, 1.0, "phase-field width eps = C h on each level (C)"),
    ("sigma", float, 0.05, "smoothing length sigma of the H1 metric (7.4), in units of Omega"),
    ("descent_steps", int, 5, "deformation descent steps per shape and alternation (K)"),
    ("descent", str, "lmvm",
     "deformation descent: lmvm (TAO LMVM, Riesz map as initial Hessian) or sd "
     "(preconditioned steepest descent, the paper's method)"),
    ("threshold", float, 2e-4, "stop a level when the change of (V, Phi_i) is below this"),
    ("max_it", int, 60, "maximum alternations per level"),
    ("resolution", int, 0, "raster resolution of the input masks (default 2^L + 1)"),
    ("align", str, "centroid", "pre-alignment of file inputs: none, centroid or principal"),
    ("margin", float, 0.1, "free space around the inputs' common box (fraction of its side)"),
    ("label", str, "nonzero", "labels of label volumes that make the object: nonzero or 1,2,..."),
    ("components", int, 0, "keep the n largest connected components of each mask (0: all)"),
    ("grey_threshold", float, -1.0, "grey threshold in [0, 1] of the normalised image (-1: Otsu)"),
    ("grey", bool, False, "segment grey images (Ambrosio-Tortorelli, -seg_* options) "
     "instead of thresholding them"),
    ("monitor_output", int, 0, "also write a time series every N alternations (0: never)"),
    ("figures", bool, True, "write PNG figures of the result"),
]

_DEFAULTS = {name: default for name, _, default, _ in OPTIONS}


@dataclass
class Parameters:
    """All parameters of a run.  Built with :func:`read_parameters` (not collective)."""

    shapes: str = DEFAULT_SHAPES
    outdir: str = ""
    case: str = ""
    level: int = 8
    coarse_level: int = 4
    gamma: float = 1e7
    mu: float = 1e-2
    a1: float = 1e10
    a2: float = 0.0
    a3: float = 1e10
    p: float = 4.0
    q: float = 4.0
    r: float = 2.0
    s: float = 2.0
    delta: float = 1e-4
    elastic_domain: str = "object"
    weights: str = ""
    eps_factor: float = 1.0
    sigma: float = 0.05
    descent_steps: int = 5
    descent: str = "lmvm"
    threshold: float = 2e-4
    max_it: int = 60
    resolution: int = 0
    align: str = "centroid"
    margin: float = 0.1
    label: str = "nonzero"
    components: int = 0
    grey_threshold: float = -1.0
    grey: bool = False
    monitor_output: int = 0
    figures: bool = True
    options_files: list = field(default_factory=list)

    @property
    def homogeneous(self) -> bool:
        return self.elastic_domain == "homogeneous"

    def shape_list(self) -> list[str]:
        return [s.strip() for s in self.shapes.split(",") if s.strip()]

    def weights_for(self, n: int) -> list[float]:
        """Per-shape weights lambda_i, normalised to sum 1 (default 1/n)."""
        if not self.weights:
            return [1.0 / n] * n
        try:
            w = [float(x) for x in self.weights.split(",")]
        except ValueError:
            raise UserError(f"-weights: not a list of numbers: '{self.weights}'") from None
        if len(w) != n:
            raise UserError(f"-weights: {len(w)} weights for {n} shapes")
        if any(x < 0 for x in w):
            raise UserError("-weights: weights must be non-negative")
        total = sum(w)
        if total <= 0:
            raise UserError("-weights: at least one weight must be positive")
        return [x / total for x in w]

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def validate(self) -> None:
        """Raise UserError for values that make no sense."""
        if self.coarse_level < 2:
            raise UserError(f"-coarse_level {self.coarse_level}: must be at least 2")
        if self.level < self.coarse_level:
            raise UserError(f"-level {self.level} is below -coarse_level {self.coarse_level}")
        positive = {"gamma": self.gamma, "mu": self.mu, "eps_factor": self.eps_factor,
                    "sigma": self.sigma}
        for name, value in positive.items():
            if not value > 0:
                raise UserError(f"-{name} {value}: must be positive")
        for name in ("a1", "a2", "a3"):
            if getattr(self, name) < 0:
                raise UserError(f"-{name} {getattr(self, name)}: must be non-negative")
        if self.a3 <= 0:
            raise UserError("-a3 must be positive: the volume term prevents fold-overs")
        if not 0 < self.delta <= 1:
            raise UserError(f"-delta {self.delta}: must be in (0, 1]")
        for name in ("p", "q"):
            if getattr(self, name) < 2:
                raise UserError(f"-{name} {getattr(self, name)}: must be at least 2")
        for name in ("r", "s"):
            if not getattr(self, name) > 0:
                raise UserError(f"-{name} {getattr(self, name)}: must be positive")
        if self.elastic_domain not in ("object", "homogeneous"):
            raise UserError(f"-elastic_domain {self.elastic_domain}: "
                            "expected object or homogeneous")
        if self.descent not in ("lmvm", "sd"):
            raise UserError(f"-descent {self.descent}: expected lmvm or sd")
        if self.descent_steps < 1:
            raise UserError("-descent_steps must be at least 1")
        if self.max_it < 1:
            raise UserError("-max_it must be at least 1")
        if not self.threshold >= 0:
            raise UserError("-threshold must be non-negative")
        if self.align not in ("none", "centroid", "principal"):
            raise UserError(f"-align {self.align}: expected none, centroid or principal")
        if not 0 <= self.margin < 1:
            raise UserError(f"-margin {self.margin}: must be in [0, 1)")
        if self.components < 0:
            raise UserError("-components must be non-negative")
        if self.grey_threshold != -1.0 and not 0 <= self.grey_threshold <= 1:
            raise UserError(f"-grey_threshold {self.grey_threshold}: must be in [0, 1] "
                            "(or -1: Otsu)")
        if not self.shape_list():
            raise UserError("no input shapes (-shapes or files on the command line)")


def default_option(name: str, value: str) -> None:
    """Set a solver option unless the user gave it (the command line always wins)."""
    opts = PETSc.Options()
    if not opts.hasName(name):
        opts.setValue(name, value)


def _get(opts: PETSc.Options, name: str, kind, default):
    if not opts.hasName(name):
        return default
    raw = opts.getString(name, "")
    try:
        if kind is bool:
            if raw.lower() in ("", "1", "true", "yes", "on"):
                return True
            if raw.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError
        if kind is int:
            value = float(raw)
            if value != int(value):
                raise ValueError
            return int(value)
        return kind(raw)
    except ValueError:
        kname = {int: "an integer", float: "a number", bool: "true or false"}.get(kind, "text")
        raise UserError(f"-{name} '{raw}': expected {kname}") from None


def read_parameters(files: Optional[list] = None) -> Parameters:
    """Parameters from the options database; ``files`` are inputs from the command line."""
    opts = PETSc.Options()
    values = {name: _get(opts, name, kind, default) for name, kind, default, _ in OPTIONS}
    if files:
        if opts.hasName("shapes"):
            raise UserError("give input files either on the command line or with -shapes")
        values["shapes"] = ",".join(files)
    params = Parameters(**values)
    if not params.case:
        ofile = opts.getString("options_file", "")
        if ofile:
            params.case = os.path.splitext(os.path.basename(ofile))[0]
        elif params.shapes == DEFAULT_SHAPES:
            params.case = "bars2d"
        else:
            params.case = "average"
    if not params.outdir:
        params.outdir = os.path.join(".", "petscavg-output", params.case)
    return params


def usage() -> str:
    """The usage text of ``-help``."""
    lines = [
        "usage: python -m petscavg [FILE ...] [-options_file FILE] [-option value ...]",
        "",
        "Nonlinear elastic shape average of 2D or 3D shapes (Rumpf & Wirth 2009).",
        "Inputs: files (images: png gif tif bmp pgm jpg; volumes: nii nii.gz npy npz h5;",
        "surfaces: stl obj ply off vtk vtu) or generated shapes given with -shapes.",
        "",
        "options (default):",
    ]
    for name, kind, default, text in OPTIONS:
        lines.append(f"  -{name:<16s} {text} ({default!r})")
    from .segmentation import DEFAULTS as seg

    for name, value in seg.items():
        lines.append(f"  -seg_{name:<12s} segmentation of grey images, (4.1) ({value!r})")
    lines += [
        "",
        "solver options: -v_ksp_* (phase-field system), -phi_tao_* (deformations),",
        "-riesz_ksp_* -riesz_pc_* (H1 Riesz map, PCMG), -log_view for a profile.",
        "",
        "output: OUTDIR/average.xdmf + average.h5 (finest level), average_level<l>.* per level,",
        "summary.json; see README.md for the layout.",
    ]
    return "\n".join(lines)
