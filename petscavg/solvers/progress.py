"""What the log says of a level's progress: the time the level still needs, and which
inputs hold the derivative that the stopping test measures."""

from __future__ import annotations

import math


def time_left(norms: list, gtol: float, seconds: list, left: int, window: int = 5) -> str:
    """An estimate of the time the level still needs, from the decay of the gradient norm
    over the last ``window`` alternations towards -gtol (at most ``left`` alternations)."""
    if len(norms) <= window:
        return ""
    ratio = norms[-1] / max(norms)
    rate = (math.log(norms[-1 - window]) - math.log(norms[-1])) / window
    if ratio <= gtol:
        return "  (gtol met)"
    if not rate > 0:
        return "  (|g| not falling)"
    need = min(math.log(ratio / gtol) / rate, left)
    return f"  ~{need * sum(seconds[-window:]) / window:.0f} s left"


def gradient_shares(norms: list, names: list, shown: int = 3, least: float = 0.05) -> str:
    """The inputs that hold most of |g|^2 = sum_i g_i^T R^-1 g_i, the stopping test's
    measure (``norms``: sqrt(g_i^T R^-1 g_i) per input), largest first: at most ``shown``
    of them, each holding at least ``least`` of it, by their index in the outputs and
    their name, e.g. "61 % input 3 (kidney_d.nii.gz), 24 % input 0 (kidney_a.nii.gz)";
    "" when |g| is 0."""
    squares = [x * x for x in norms]
    total = sum(squares)
    if not total > 0:
        return ""
    order = sorted(range(len(squares)), key=lambda i: -squares[i])[:shown]
    return ", ".join(f"{100 * squares[i] / total:.0f} % input {i} ({names[i]})"
                     for i in order if squares[i] >= least * total)
