"""Every parameter of a run, read from the PETSc options database (one place for defaults).

Options have no prefix (``-gamma 1e7``); each solver reads its own options under its prefix:
``-v_`` (KSP of the phase-field system), ``-phi_`` (TAO of each deformation), ``-riesz_``
(KSP of the H1 Riesz map), ``-seg_`` (KSP of the Ambrosio-Tortorelli segmentation).
An options file is a list of options: ``-options_file inputs/bars2d.opts``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Optional

from .errors import UserError
from .weights import parse_weights

if TYPE_CHECKING:  # imported where used: the table is read before PETSc starts (__main__)
    from .solvers.segmentation import SegmentationParameters

DEFAULT_SHAPES = "bar:180,bar:118"
# the finest level of -level 0, by the inputs' dimension
DEFAULT_LEVEL = {2: 8, 3: 6}
# the coarsest level of -coarse_level 0, by the inputs' dimension (never above the finest).
# In 3D a start on 17^3 rather than 33^3: shapes of real size there are a dozen nodes across,
# too few for the thin edges of the 33^3 phase fields to pull them together from the identity
# (README, "Choosing the coarsest level")
DEFAULT_COARSE_LEVEL = {2: 5, 3: 4}

# name, type, default, help.  The table is the documentation (``-help`` prints it).
OPTIONS = [
    ("shapes", str, DEFAULT_SHAPES,
     "comma list of inputs: files or generated shapes bar:ANGLE (2D), cylinder:ANGLE (3D)"),
    ("outdir", str, "", "output directory (default ./petscavg-output/<case>)"),
    ("case", str, "", "name of the run (default: the options file's name, or bars2d)"),
    ("level", int, 0, "finest level L: grid of 2^L + 1 nodes per direction (0: 8 in 2D, "
     "6 in 3D)"),
    ("coarse_level", int, 0, "coarsest level l0 of the multilevel scheme (0: 5 in 2D, 4 in "
     "3D, or the finest level if that is below)"),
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
    ("descent_steps", int, 2, "deformation descent steps per shape and alternation (K)"),
    ("descent", str, "lbfgs",
     "lbfgs: the paper's alternation (V solve, then L-BFGS per shape: a history per shape, "
     "one TAO and its line search for all); lmvm: the alternation with one TAO LMVM per "
     "shape (16 vectors more per shape); sd: the alternation with the paper's "
     "preconditioned steepest descent; reduced: one TAO LMVM over all deformations of the "
     "reduced energy min_V E (V solved in every evaluation)"),
    ("average_boundary", str, "one", "V on the boundary of Omega: one (V = 1 there, continuous "
     "with its extension by 1 outside) or natural (the paper's natural boundary condition)"),
    ("composition", str, "q1", "V o Phi_i in the mismatch: q1 (the bilinear V, the paper's) or "
     "c1 (V's quadratic B-spline quasi-interpolant: the mismatch is smooth in the deformations; "
     "2D only)"),
    ("h0", str, "auto", "initial Hessian of the LMVM descent: tangent (R scaled by -h0_scale "
     "plus a model of the shape's Hessian at its current deformation, renewed every "
     "-h0_renew alternations: the parts of known sign of the Hessian of W and the "
     "Gauss-Newton term of the mismatch along grad V o Phi_i, components coupled), trace "
     "(elastic with the stiffness at the current deformation, the tangent model's trace per "
     "component, renewed every -h0_renew alternations: elastic's memory), elastic "
     "(R scaled plus the elastic stiffness and the Gauss-Newton term at the identity, on "
     "every component), anisotropic (elastic with the Gauss-Newton term as the tensor "
     "grad v_i grad v_i^T), metric (the H1 metric R of (7.4), the paper's) or auto: tangent "
     "in 2D, trace in 3D, elastic with -descent reduced"),
    ("h0_scale", float, 1.0, "weight of the metric R in -h0 tangent, trace, elastic and "
     "anisotropic"),
    ("h0_renew", int, 0, "-h0 tangent and trace: alternations between renewals of the model "
     "(also renewed after each checkpoint); 0: 4 (tangent in 3D: 20)"),
    ("det_floor", float, -1.0, "a trial step of a shape's descent whose smallest det D Phi "
     "falls below this fraction of the smallest det where the descent started is rejected "
     "like a fold (0: none; -1: 0.75 with -h0 elastic, trace and anisotropic, and with "
     "tangent in 3D; none otherwise)"),
    ("blend", str, "auto", "-descent lbfgs: where the unit quasi-Newton step would fold a cell "
     "or take it below the det floor, the direction on its nodes is H_i^-1 g (half of it on "
     "the ring around them): on, off, or auto (on in 3D, off in 2D)"),
    ("stop", str, "gradient", "stopping test of a level: gradient (-gtol and -ftol) or change "
     "(the paper's: the change of (V, Phi_i) below -threshold twice)"),
    ("gtol", float, 1e-2, "converged when sqrt(g^T R^-1 g) of dE/du at the optimal V has fallen "
     "by this factor from its largest value on the level (and -ftol holds)"),
    ("ftol", float, 1e-6, "... and the relative energy decrease of the last step "
     "is below this"),
    ("threshold", float, 2e-4, "-stop change: stop a level when the change of (V, Phi_i) is below "
     "this (the paper's criterion)"),
    ("max_it", int, 200, "maximum alternations (or descent iterations, reduced) per level"),
    ("resolution", int, 0, "raster resolution of the input masks (default 2^L + 1)"),
    ("align", str, "centroid", "pre-alignment: none, centroid or principal (of file inputs, "
     "when they are placed), rigid or similarity (centroid placement, then each input "
     "registered to the running average by the overlap of the masks: the starting deformation)"),
    ("margin", float, 0.1, "free space around the inputs' common box (fraction of its side)"),
    ("label", str, "nonzero", "labels of label volumes that make the object: nonzero or 1,2,..."),
    ("components", int, 0, "keep the n largest connected components of each mask (0: all)"),
    ("grey_threshold", float, -1.0, "grey threshold in [0, 1] of the normalised image (-1: Otsu)"),
    ("grey", bool, False, "segment grey images (Ambrosio-Tortorelli, -seg_* options) "
     "instead of thresholding them"),
    ("grey_window", str, "", "-grey 1 volumes: the intensity window lo,hi in the volume's "
     "units (e.g. -200,300 for a CT in Hounsfield units) mapped to [0, 1], clipped; '': "
     "-grey_percentiles"),
    ("grey_percentiles", str, "0,100", "-grey 1 volumes: the percentiles of the values "
     "mapped to 0 and 1 when no -grey_window is given (e.g. 1,99)"),
    ("joint", bool, False, "joint segmentation and averaging of grey images (4.3): the "
     "smoothed images u_i and edge sets v_i are unknowns beside V and Phi_i (implies -grey 1; "
     "the elastic domain is homogeneous unless -elastic_domain is given; -seg_alpha, "
     "-seg_beta, -seg_nu weigh (4.1))"),
    ("monitor_output", int, 0, "also write a time series every N alternations (0: never)"),
    ("figures", bool, True, "write PNG figures of the result"),
    ("bench", bool, False, "also measure the triad bandwidth for the performance report"),
    ("checkpoint_every", int, 20, "alternations between checkpoints within a level (the "
     "quasi-Newton histories restart there, in every run, so that a restart is exact); "
     "0: checkpoints after each level only"),
    ("restart", str, "", "continue the interrupted run in this output folder from its last "
     "checkpoint (give the same inputs and options as that run)"),
    ("overwrite", bool, False, "replace the files of an earlier run in -outdir (else refused)"),
    ("quiet", bool, False, "print only warnings, errors and the final line (OUTDIR/petscavg.log "
     "has the full log)"),
    ("memory_check", bool, True, "refuse a run whose estimated memory exceeds what this "
     "machine has available (0: run anyway)"),
    # Segmentation of grey images (4.1), for grey values in [0, 1] on Omega = [0, 1]^d with
    # eps = h.  Only two ratios matter for the minimiser.  sqrt(beta / alpha) = 0.03 is the
    # length over which u is smoothed away from edges (it suppresses pixel noise before the
    # v-step sees |grad u|^2).  An edge of contrast J whose gradient is spread over a width w
    # is marked (v -> 0) when 4 eps beta (J / w)^2 / nu >> 1, so beta / nu = 1 marks unit
    # jumps blurred over a few cells on every level from 2^4 to 2^8 cells, while the smoothed
    # noise of a 10-20 % noisy image stays far below the threshold.  alpha is of the paper's
    # order (figure 3.1); the alternation converges fast on coarse levels and creeps on fine
    # noisy ones, hence the cap of 10 alternations.
    ("seg_alpha", float, 1e10, "segmentation (4.1): weight alpha of the fidelity to the image"),
    ("seg_beta", float, 1e7, "segmentation (4.1): weight beta of the smoothing of u"),
    ("seg_nu", float, 1e7, "segmentation (4.1): weight nu of the edge length"),
    ("seg_k", float, 0.0, "segmentation (4.1): k of (v^2 + k)"),
    ("seg_iterations", int, 10, "segmentation (4.1): maximum alternations per level"),
    ("seg_tol", float, 1e-3, "segmentation (4.1): stop when max |v - v_old| < tol"),
]

_D = {name: default for name, _, default, _ in OPTIONS}

# -det_floor's default where it applies (Parameters.det_floor_for).  Two
# KiTS19 kidneys, default levels 5 and 6, -h0 elastic, 2 ranks, one run after the other: to
# the 200-alternation cap on level 6 either way, energy 8.5233e6 with the floor against
# 8.5729e6 without (3640 against 7174 evaluations, 363 against 369 s), the latter reached
# after 107 s of level 6's alternations instead of 312.  Five KiTS19 left kidneys at the
# same levels: 734.4 s against 736.9 s to the cap, energy 9.0014e6 against 9.0695e6 (reached
# after 301 s of level 6 instead of 628), the same Dice.  Three cylinders converge as before
# (the floor is never reached there).  The tangent model in 3D, the two kidneys at the
# same levels: 526.3 s against 599.5 s, level 5 converged in 100 alternations against 142,
# level 6's energy at the cap 8.4414e6 against 8.4815e6 (reached after 215 s of level 6
# instead of 522); on 33^3 alone (-level 5) 101 alternations against 82, to an energy lower
# by 6e-5.  In 2D its levels took longer to pass the stopping test (apple-1,2: levels 6-8
# at the cap, 82 s, instead of converged in 43 s, to an energy lower by 1e-4): none there.
DEFAULT_DET_FLOOR = 0.75

# -h0 auto in 3D is trace (Parameters.h0_for).  Five KiTS19 left kidneys with the paper's
# kidney model (inputs/kidneys3d.opts), default levels 5 and 6, 2 ranks, two runs 35
# minutes apart on an otherwise idle machine: both levels at the 200-alternation cap either
# way, -h0 trace to energy 6.7601e6 in 1407.5 s, -h0 elastic to 6.7939e6 in 1299.7 s, which
# trace passed at level 6's 22nd alternation, about 370 s into its run (its level 5 took
# 235.5 s against 142.6 s, and on 33^3 alone trace takes 1.2 times as long to the same
# energy: a renewal costs about as much as an alternation's descents there); mean / worst
# Dice 0.970 / 0.956 against 0.969 / 0.954.  Three cylinders at 65^3: 134.3 s against
# 132.0 s, both levels converged to the same energy (2.5827e6).


@dataclass
class Parameters:
    """All parameters of a run, one field per row of :data:`OPTIONS` (whose defaults they
    take).  Built with :func:`read_parameters`; ``Parameters(level=5)`` in tests.  Not
    collective."""

    shapes: str = _D["shapes"]
    outdir: str = _D["outdir"]
    restart: str = _D["restart"]
    case: str = _D["case"]
    level: int = _D["level"]
    coarse_level: int = _D["coarse_level"]
    gamma: float = _D["gamma"]
    mu: float = _D["mu"]
    a1: float = _D["a1"]
    a2: float = _D["a2"]
    a3: float = _D["a3"]
    p: float = _D["p"]
    q: float = _D["q"]
    r: float = _D["r"]
    s: float = _D["s"]
    delta: float = _D["delta"]
    elastic_domain: str = _D["elastic_domain"]
    weights: str = _D["weights"]
    eps_factor: float = _D["eps_factor"]
    sigma: float = _D["sigma"]
    descent_steps: int = _D["descent_steps"]
    descent: str = _D["descent"]
    stop: str = _D["stop"]
    h0: str = _D["h0"]
    average_boundary: str = _D["average_boundary"]
    composition: str = _D["composition"]
    h0_scale: float = _D["h0_scale"]
    h0_renew: int = _D["h0_renew"]
    det_floor: float = _D["det_floor"]
    blend: str = _D["blend"]
    checkpoint_every: int = _D["checkpoint_every"]
    gtol: float = _D["gtol"]
    ftol: float = _D["ftol"]
    threshold: float = _D["threshold"]
    max_it: int = _D["max_it"]
    resolution: int = _D["resolution"]
    align: str = _D["align"]
    margin: float = _D["margin"]
    label: str = _D["label"]
    components: int = _D["components"]
    grey_threshold: float = _D["grey_threshold"]
    grey: bool = _D["grey"]
    joint: bool = _D["joint"]
    grey_window: str = _D["grey_window"]
    grey_percentiles: str = _D["grey_percentiles"]
    monitor_output: int = _D["monitor_output"]
    figures: bool = _D["figures"]
    bench: bool = _D["bench"]
    overwrite: bool = _D["overwrite"]
    quiet: bool = _D["quiet"]
    memory_check: bool = _D["memory_check"]
    seg_alpha: float = _D["seg_alpha"]
    seg_beta: float = _D["seg_beta"]
    seg_nu: float = _D["seg_nu"]
    seg_k: float = _D["seg_k"]
    seg_iterations: int = _D["seg_iterations"]
    seg_tol: float = _D["seg_tol"]

    @property
    def homogeneous(self) -> bool:
        return self.elastic_domain == "homogeneous"

    def shape_list(self) -> list[str]:
        return [s.strip() for s in self.shapes.split(",") if s.strip()]

    def blend_for(self, dim: int) -> bool:
        """-blend with auto resolved: on in 3D, off in 2D (measured in solvers/blend.py)."""
        return self.blend == "on" or (self.blend == "auto" and dim == 3)

    def h0_for(self, dim: int) -> str:
        """The initial Hessian -h0 names, with auto resolved: tangent in 2D; trace in 3D
        (where the tangent model's matrix costs 5.7 kB per node and shape: the trace model
        is one scalar operator, as the elastic one); elastic with -descent reduced (which
        renews nothing).  Measured in the comment above :class:`Parameters`."""
        if self.h0 != "auto":
            return self.h0
        if self.descent == "reduced":
            return "elastic"
        return "tangent" if dim == 2 else "trace"

    def h0_renew_for(self, dim: int) -> int:
        """Alternations between renewals of the tangent and the trace model, with 0
        resolved: 4, and 20 for the tangent model in 3D (the trace model's renewal is an
        assembly of elastic's scalar operator).  Measured with -h0 tangent on two KiTS19
        kidneys (2 ranks): at 33^3 (-level 5) every 4, 8, 16, 32 alternations converged in 122, 101, 90, 82 (55.1, 39.3,
        30.8, 26.6 s), at the same energy and Dice; on 65^3 (levels 5 and 6) every 20 took
        524.6 s against 929.6 s to the 200-alternation cap, to about the same energy
        (8.4815e6 against 8.4763e6).  In 2D every 20 was faster but left apple-1,2's level
        6 at the cap, which every 4 converges."""
        if self.h0_renew:
            return self.h0_renew
        return 20 if dim == 3 and self.h0_for(dim) == "tangent" else 4

    def det_floor_for(self, h0: str, dim: int) -> float:
        """The det floor of the descents, with -1 resolved for the initial Hessian ``h0`` in
        dimension ``dim``: 0.75 for the models at the identity (elastic, anisotropic), which
        do not see the volume term's barrier and overshoot towards det = 0 where a shape is
        compressed, for the trace model, which sees a d-th of it on the volume change, and
        for the tangent model in 3D, where it was faster too; none for the tangent model in
        2D and for the metric (the paper's scheme).  Measured in
        ``DEFAULT_DET_FLOOR``'s comment."""
        if self.det_floor >= 0:
            return self.det_floor
        if h0 in ("elastic", "anisotropic", "trace") or (h0 == "tangent" and dim == 3):
            return DEFAULT_DET_FLOOR
        return 0.0

    def weights_for(self, n: int) -> list[float]:
        """Per-shape weights lambda_i, normalised to sum 1 (default 1/n)."""
        return parse_weights(self.weights, n)

    def segmentation(self) -> SegmentationParameters:
        """The weights and limits of the grey-image segmentation (``-seg_*``)."""
        from .solvers.segmentation import SegmentationParameters

        return SegmentationParameters(alpha=self.seg_alpha, beta=self.seg_beta, nu=self.seg_nu,
                                      k=self.seg_k, iterations=self.seg_iterations,
                                      tol=self.seg_tol)

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def grey_range(self) -> tuple:
        """(-grey_window as (lo, hi) or None, -grey_percentiles as (lo, hi))."""
        from .inputs.sources import number_pair

        return (number_pair("grey_window", self.grey_window),
                number_pair("grey_percentiles", self.grey_percentiles, (0.0, 100.0)))

    def resolve_level(self, dim: int) -> None:
        """-level 0 (the default) becomes the finest level for inputs of dimension dim:
        ``DEFAULT_LEVEL`` (257^2 in 2D; 65^3 in 3D, where 257^3 needs about 90 GB for two
        shapes on one rank, ``inputs.memory``), and not below -coarse_level.  -coarse_level
        0 (the default) becomes ``DEFAULT_COARSE_LEVEL``, or the finest level if a given
        -level is below that."""
        if self.level == 0:
            self.level = max(DEFAULT_LEVEL[dim], self.coarse_level)
        if self.coarse_level == 0:
            self.coarse_level = min(DEFAULT_COARSE_LEVEL[dim], self.level)

    def validate(self) -> None:
        """Raise UserError for values that make no sense."""
        if self.coarse_level < 2 and self.coarse_level != 0:
            raise UserError(f"-coarse_level {self.coarse_level}: must be at least 2 (or 0: "
                            "by dimension)")
        self.grey_range()
        if self.joint and self.descent == "reduced":
            raise UserError("-joint 1 works with the alternation (-descent lbfgs, lmvm or sd), not "
                            "with -descent reduced")
        if self.level < 0 or self.level == 1:
            raise UserError(f"-level {self.level}: must be at least 2 (or 0: by dimension)")
        if self.level and self.coarse_level and self.level < self.coarse_level:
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
        if self.descent not in ("reduced", "lmvm", "lbfgs", "sd"):
            raise UserError(f"-descent {self.descent}: expected reduced, lmvm, lbfgs or sd")
        if self.average_boundary not in ("one", "natural"):
            raise UserError(f"-average_boundary {self.average_boundary}: expected one or natural")
        if self.composition not in ("q1", "c1"):
            raise UserError(f"-composition {self.composition}: expected q1 or c1")
        if self.h0 not in ("auto", "tangent", "trace", "elastic", "anisotropic", "metric"):
            raise UserError(f"-h0 {self.h0}: expected auto, tangent, trace, elastic, anisotropic "
                            "or metric")
        if self.h0 in ("tangent", "trace") and self.descent == "reduced":
            raise UserError(f"-h0 {self.h0} is renewed between the alternations of -descent "
                            "lbfgs, lmvm or sd; -descent reduced takes elastic, anisotropic or metric")
        if not (self.det_floor == -1 or 0 <= self.det_floor < 1):
            raise UserError(f"-det_floor {self.det_floor:g}: expected a fraction in [0, 1) "
                            "(or -1: the default of -h0)")
        if self.det_floor > 0 and self.descent == "reduced":
            raise UserError("-det_floor applies to the descents of each shape (-descent "
                            "lbfgs, lmvm or sd), not to -descent reduced")
        if self.blend not in ("on", "off", "auto"):
            raise UserError(f"-blend {self.blend}: expected on, off or auto")
        if self.h0_renew < 0:
            raise UserError(f"-h0_renew {self.h0_renew}: must be at least 1 (or 0: the "
                            "default of the dimension)")
        if not self.h0_scale > 0:
            raise UserError(f"-h0_scale {self.h0_scale}: must be positive")
        if self.stop not in ("gradient", "change"):
            raise UserError(f"-stop {self.stop}: expected gradient or change")
        if not 0 < self.gtol < 1:
            raise UserError(f"-gtol {self.gtol}: must be in (0, 1)")
        if not self.ftol >= 0:
            raise UserError(f"-ftol {self.ftol}: must be non-negative")
        if self.descent_steps < 1:
            raise UserError("-descent_steps must be at least 1")
        if self.checkpoint_every < 0:
            raise UserError(f"-checkpoint_every {self.checkpoint_every}: must be 0 or more")
        if self.max_it < 1:
            raise UserError("-max_it must be at least 1")
        if not self.threshold >= 0:
            raise UserError("-threshold must be non-negative")
        if self.align not in ("none", "centroid", "principal", "rigid", "similarity"):
            raise UserError(f"-align {self.align}: expected none, centroid, principal, rigid "
                            "or similarity")
        if not 0 <= self.margin < 1:
            raise UserError(f"-margin {self.margin}: must be in [0, 1)")
        if self.components < 0:
            raise UserError("-components must be non-negative")
        if self.grey_threshold != -1.0 and not 0 <= self.grey_threshold <= 1:
            raise UserError(f"-grey_threshold {self.grey_threshold}: must be in [0, 1] "
                            "(or -1: Otsu)")
        if not self.shape_list():
            raise UserError("no input shapes (-shapes or files on the command line)")
        self.segmentation().validate()


def _get(opts, name: str, kind, default):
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
    from petsc4py import PETSc

    opts = PETSc.Options()
    values = {name: _get(opts, name, kind, default) for name, kind, default, _ in OPTIONS}
    if files:
        if opts.hasName("shapes"):
            raise UserError("give input files either on the command line or with -shapes")
        values["shapes"] = ",".join(files)
    if values["joint"]:  # (4.3): grey inputs segmented, W over all of Omega
        values["grey"] = True
        if not opts.hasName("elastic_domain"):
            values["elastic_domain"] = "homogeneous"
    params = Parameters(**values)
    if not params.case:
        ofile = opts.getString("options_file", "")
        if ofile:
            params.case = os.path.splitext(os.path.basename(ofile))[0]
        elif params.shapes == DEFAULT_SHAPES:
            params.case = "bars2d"
        else:
            params.case = "average"
    if params.restart:
        if params.outdir and os.path.abspath(params.outdir) != os.path.abspath(params.restart):
            raise UserError(f"-restart {params.restart} and -outdir {params.outdir}: a restart "
                            "writes into the folder it continues")
        params.outdir = params.restart
    if not params.outdir:
        params.outdir = os.path.join(".", "petscavg-output", params.case)
    return params


def usage() -> str:
    """The usage text of ``-help``."""
    lines = [
        "usage: python -m petscavg [FILE ...] [-options_file FILE] [-option value ...]",
        "(input files may also come after or between the options)",
        "",
        "Nonlinear elastic shape average of 2D or 3D shapes (Rumpf & Wirth 2009).",
        "Inputs: files (images: png gif tif bmp pgm jpg; volumes: nii nii.gz npy npz h5;",
        "surfaces: stl obj ply off vtk vtu) or generated shapes given with -shapes.",
        "",
        "options (default):",
    ]
    for name, kind, default, text in OPTIONS:
        lines.append(f"  -{name:<16s} {text} ({default!r})")
    lines += [
        "",
        "solver options: -v_ksp_* (phase-field system), -phi_tao_* (deformations),",
        "-riesz_ksp_* -riesz_pc_* (H1 Riesz map, PCMG), -log_view for a profile.",
        "",
        "output: OUTDIR/average.xdmf + average.h5 (finest level), average_level<l>.* per level,",
        "summary.json; see README.md for the layout.",
    ]
    return "\n".join(lines)


def option_kinds() -> dict:
    """Name -> type of every option of the table (``bool`` options are flags)."""
    return {name: kind for name, kind, _, _ in OPTIONS}
