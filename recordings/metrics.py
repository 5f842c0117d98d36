"""The paper's two performance indices (Section V.C) and what the analysis says about them.

Robots are ordered along the chain: index 0 and n-1 are the boundary robots, 1..n-2 the followers.
Every function takes one step or many: `c` has shape (..., n), `x` has shape (..., n, 2).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SETTLED = 0.05  # "below 5 %": of c0 for tracking, of the mean neighbour spacing for formation


def tracking_error(c: np.ndarray, c0: float | np.ndarray) -> np.ndarray:
    """Plume tracking error sqrt(sum_i (c(x_ri) - c0)^2 / n) (Section V.C); shape (...,)."""
    c = np.asarray(c, dtype=float)
    c0 = np.asarray(c0, dtype=float)
    if c0.ndim and c.ndim > 1:
        c0 = c0[..., None]  # one c0 per step
    return np.sqrt(np.mean((c - c0) ** 2, axis=-1))


def _gaps(x: np.ndarray) -> np.ndarray:
    """|x_{i+1} - x_i| along the chain; shape (..., n-1)."""
    return np.linalg.norm(np.diff(x, axis=-2), axis=-1)


def formation_error(x: np.ndarray) -> np.ndarray | None:
    """Group formation error sqrt(sum_{i=2}^{n-1} (|x_i - x_{i+1}| - |x_i - x_{i-1}|)^2 / (n-2)) (Section V.C).

    Only followers (i = 2..n-1 in the paper's 1-based numbering) contribute; None for n < 3, where the
    sum is empty (one or two robots have no formation error).
    """
    x = np.asarray(x, dtype=float)
    if x.shape[-2] < 3:
        return None
    d = _gaps(x)
    return np.sqrt(np.mean((d[..., 1:] - d[..., :-1]) ** 2, axis=-1))


def mean_spacing(x: np.ndarray) -> np.ndarray | None:
    """Mean distance between chain neighbours; None for n < 2."""
    x = np.asarray(x, dtype=float)
    if x.shape[-2] < 2:
        return None
    return np.mean(_gaps(x), axis=-1)


def first_below(t: np.ndarray, ratio: np.ndarray, level: float = SETTLED) -> float | None:
    """First time `ratio` < `level` (None if never)."""
    hit = np.flatnonzero(np.asarray(ratio) < level)
    return float(t[hit[0]]) if hit.size else None


def settling_time(t: np.ndarray, ratio: np.ndarray, level: float = SETTLED) -> float | None:
    """First time after which `ratio` stays below `level` to the end of the run (None if it ends above).

    NaN counts as not below.
    """
    below = np.asarray(ratio) < level
    if not below.size or not below[-1]:
        return None
    above = np.flatnonzero(~below)
    return float(t[above[-1] + 1]) if above.size else float(t[0])


@dataclass(frozen=True)
class Summary:
    """One index over a run: its value at the end, mean and max over the window t >= t_from."""

    final: float
    mean: float
    max: float
    settled_at: float | None  # first time it fell below 5 % and stayed there
    t_from: float             # start of the window for mean and max


def summarise(t: np.ndarray, e: np.ndarray, ratio: np.ndarray, t_from: float) -> Summary:
    """Summary of series `e` (with `ratio` = e relative to its scale, for the 5 % test) from `t_from`."""
    w = np.asarray(e)[np.asarray(t) >= t_from]
    finite = w[np.isfinite(w)]
    nan = float("nan")
    return Summary(final=float(e[-1]), mean=float(finite.mean()) if finite.size else nan,
                   max=float(finite.max()) if finite.size else nan,
                   settled_at=settling_time(t, ratio), t_from=t_from)


def relative(e: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """e / scale, NaN where the scale is zero (robots on top of each other have no spacing to compare with)."""
    e = np.asarray(e, dtype=float)
    scale = np.broadcast_to(np.asarray(scale, dtype=float), e.shape)
    out = np.full(e.shape, np.nan)
    np.divide(e, scale, out=out, where=scale > 0)
    return out
