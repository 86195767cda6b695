"""Per-shape weights lambda_i of a weighted average (section 8), from ``-weights a,b,c``."""

from __future__ import annotations

from .errors import UserError


def parse_weights(text: str, n: int) -> list[float]:
    """The weights of ``text`` (a comma list) for n shapes, normalised to sum 1; an empty
    text gives 1/n each.  Raises UserError for a list that does not fit.  Not collective."""
    if not str(text).strip():
        return [1.0 / n] * n
    try:
        w = [float(x) for x in str(text).split(",")]
    except ValueError:
        raise UserError(f"-weights: not a list of numbers: '{text}'") from None
    if len(w) != n:
        raise UserError(f"-weights: {len(w)} weights for {n} shapes")
    if any(x < 0 for x in w):
        raise UserError("-weights: weights must be non-negative")
    total = sum(w)
    if total <= 0:
        raise UserError("-weights: at least one weight must be positive")
    return [x / total for x in w]
