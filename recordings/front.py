"""The plume front c = c0 as curves, for checks that need its shape: coverage of the chain, winding.

Contours come from contourpy (matplotlib's contouring engine) on the cell-centre grid of a FieldSnapshot.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FrontCurve:
    points: np.ndarray  # (m, 2)
    closed: bool

    @property
    def length(self) -> float:
        return float(np.hypot(*np.diff(self.points, axis=0).T).sum())

    @property
    def centroid(self) -> np.ndarray:
        return self.points.mean(axis=0)


def front_curves(c: np.ndarray, geom: tuple[float, float, float, float], c0: float) -> list[FrontCurve]:
    """All pieces of the contour c = c0 of a cell-centred field c (ny, nx) with geom = (x0, y0, hx, hy)."""
    import contourpy  # noqa: PLC0415  (only analysis needs it)

    x0, y0, hx, hy = geom
    ny, nx = c.shape
    gen = contourpy.contour_generator(x0 + (np.arange(nx) + 0.5) * hx, y0 + (np.arange(ny) + 0.5) * hy, c,
                                      line_type=contourpy.LineType.Separate)
    out = []
    for line in gen.lines(c0):
        pts = np.asarray(line, dtype=float)
        if len(pts) >= 2:
            out.append(FrontCurve(pts, bool(np.allclose(pts[0], pts[-1]))))
    return out


def nearest_curve(curves: list[FrontCurve], x: np.ndarray) -> FrontCurve | None:
    """The front piece the robots at x (n, 2) are on: least mean distance from the robots to it."""
    if not curves:
        return None

    def mean_dist(cv: FrontCurve) -> float:
        d = np.hypot(*(x[:, None, :] - cv.points[None, :, :]).transpose(2, 0, 1))
        return float(d.min(axis=1).mean())

    return min(curves, key=mean_dist)


def chain_length(x: np.ndarray) -> float:
    """Sum of the distances between chain neighbours, x (n, 2) in chain order."""
    return float(np.hypot(*np.diff(x, axis=0).T).sum()) if len(x) > 1 else 0.0


def winding(x: np.ndarray, center: np.ndarray) -> float:
    """Total signed angle (rad) that a trajectory x (s, 2) sweeps about `center`."""
    ang = np.unwrap(np.arctan2(x[:, 1] - center[1], x[:, 0] - center[0]))
    return float(ang[-1] - ang[0])
