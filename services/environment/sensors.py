"""What a robot senses at its position (Assumption 1): c, grad c, laplacian c and the flow velocity v.

The concentration is read from the C2 cubic B-spline that interpolates the cell-centred field,

    c(x, y) = sum_{j, i} a[j, i] B3((x - xc[i]) / hx) B3((y - yc[j]) / hy),

whose coefficients `a` come from one prefilter pass per field (a tridiagonal solve along each axis, or
`scipy.ndimage.spline_filter` in the numpy reference). Value, gradient
and Laplacian ``c_xx + c_yy`` are exact derivatives of that spline, so all three are continuous everywhere (the
Laplacian has no jump at the knots, unlike a bilinear or finite-difference reading). The field is extended
evenly across the domain boundary (half-sample symmetric, scipy's mode "reflect"): the normal derivative is
zero at the walls, as the transport's zero diffusive flux, and the half-cell strip between the last cell centre
and the wall is covered. Points outside the domain are clamped to it (to the nearest boundary point).

The velocity is bilinear in the staggered face values: u on its (xf, yc) grid, v on its (xc, yf) grid, each
clamped to its own node hull (constant in the half cell between the outermost u row, or v column, and the wall).

Backends, as the transport's: ``backend="numba"`` (the default) finds the coefficients and reads all points in
compiled loops (`services.environment.kernels`, without holding the GIL, so plume-sim's field thread does not
stall the robots; `plume-bench field` times both); ``backend="numpy"`` runs scipy and the array code below, the
reference the tests compare it with (equal to rounding).

Remark 5: `add_noise` adds independent Gaussian noise of a chosen standard deviation to each reading.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from schemas.scenario import Noise
from services.environment.grid import FaceVelocity, Grid

BACKENDS = ("numba", "numpy")


def _kernels():
    """The compiled sampler, imported on first use (the numpy backend needs no numba)."""
    from services.environment import kernels  # noqa: PLC0415

    return kernels


@functools.lru_cache(maxsize=8)
def _factors(n: int) -> tuple[np.ndarray, np.ndarray]:
    return _kernels().spline_factors(n)


# Cubic B-spline weights of the nodes i0 - 1 .. i0 + 2 at u = t - i0 in [0, 1), as [1, u, u^2, u^3] @ _B.
_B = np.array([[1.0, 4.0, 1.0, 0.0],
               [-3.0, 0.0, 3.0, 0.0],
               [3.0, -6.0, 3.0, 0.0],
               [-1.0, 3.0, -3.0, 1.0]]) / 6.0
_D = np.diag([1.0, 2.0, 3.0], k=1)              # d/du of [1, u, u^2, u^3] is [1, u, u^2, u^3] @ _D
_BASIS = np.hstack([_B, _D @ _B, _D @ _D @ _B])  # (4, 12): weights, first and second derivatives


@dataclass(frozen=True)
class Sample:
    """Readings at N points: c (N,), grad_c (N, 2) as (dc/dx, dc/dy), laplacian_c (N,), v (N, 2)."""

    c: np.ndarray
    grad_c: np.ndarray
    laplacian_c: np.ndarray
    v: np.ndarray


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim == 1:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {np.shape(points)}")
    return p


_last_derived: tuple[Grid, FaceVelocity, tuple] | None = None


def _derived(grid: Grid, vel: FaceVelocity) -> tuple:
    """What a sampler reads besides the coefficients: the grid's constants and the velocity's arrays, kept while the
    same `FaceVelocity` object comes back (a steady flow, every step: its arrays must not change in place), so that
    a thread making a sampler each field step runs a few statements between its kernels, not twenty numpy calls
    (each may wait for the GIL)."""
    global _last_derived  # noqa: PLW0603 (one entry: the flow of the run)
    last = _last_derived
    if last is not None and last[0] is grid and last[1] is vel:
        return last[2]
    stride = grid.nx + 4
    out = (stride,
           np.arange(4)[:, None] * stride + np.arange(4),                 # (4, 4) flat offsets [y, x]
           np.array([grid.x0, grid.y0], dtype=float), np.array([grid.x1, grid.y1], dtype=float),
           np.array([1.0 / grid.hx, 1.0 / grid.hy]),
           # velocity: u and v flattened into one array; per component (u, v) its offset, row stride, index hull
           np.concatenate([np.ravel(vel.u), np.ravel(vel.v)]).astype(float, copy=False),
           np.array([0, vel.u.size], dtype=np.intp), np.array([grid.nx + 1, grid.nx], dtype=np.intp),
           np.array([[0.0, 0.5], [0.5, 0.0]]),                   # node (0, 0) of u is (x0, yc0), of v (xc0, y0)
           np.array([[grid.nx, grid.ny - 1], [grid.nx - 1, grid.ny]], dtype=float))
    out = (*out, out[-1].astype(np.intp) - 1)                    # last cell index of each bilinear grid
    _last_derived = (grid, vel, out)
    return out


class FieldSampler:
    """Sensor readings of one snapshot (c, vel) at arbitrary points; coefficients computed once here.

    Parameters
    ----------
    grid : the MAC grid.
    c : (ny, nx) cell-centred concentration.
    vel : face velocity on `grid`.
    backend : "numba" (one compiled loop over the points) or "numpy" (the reference).
    """

    def __init__(self, grid: Grid, c: np.ndarray, vel: FaceVelocity, backend: str = "numba") -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.backend = backend
        if np.shape(c) != (grid.ny, grid.nx):
            raise ValueError(f"field shape {np.shape(c)} does not fit grid {grid.ny}x{grid.nx}")
        self.grid = grid
        coef = np.empty((grid.ny + 4, grid.nx + 4))
        if backend == "numba":
            kernels = _kernels()
            kernels.spline_coefficients(np.ascontiguousarray(c, dtype=float), *_factors(grid.nx), *_factors(grid.ny),
                                        coef)
        else:
            from scipy import ndimage  # noqa: PLC0415

            ndimage.spline_filter(np.asarray(c, dtype=float), order=3, mode="reflect", output=coef[2:-2, 2:-2])
            # the coefficients of an evenly extended field are evenly extended too: two ghost rows/columns a
            # side, the near ones first (with one cell the far ones mirror them)
            coef[1, 2:-2], coef[-2, 2:-2] = coef[2, 2:-2], coef[-3, 2:-2]
            coef[0, 2:-2], coef[-1, 2:-2] = coef[3, 2:-2], coef[-4, 2:-2]
            coef[:, 1], coef[:, -2] = coef[:, 2], coef[:, -3]
            coef[:, 0], coef[:, -1] = coef[:, 3], coef[:, -4]
        self._coef = coef.ravel()
        (self._stride, self._nodes, self._lo, self._hi, self._inv_h, self._uv, self._uv_offset, self._uv_stride,
         self._uv_shift, self._uv_hull, self._uv_last) = _derived(grid, vel)
        self._kernel = _kernels().sample if backend == "numba" else None

    def _grid_units(self, points: np.ndarray) -> np.ndarray:
        """Points (N, 2) clamped to the domain, in cell units from (x0, y0)."""
        t = np.maximum(_as_points(points), self._lo)
        np.minimum(t, self._hi, out=t)
        t -= self._lo
        t *= self._inv_h
        return t

    def _spline(self, t: np.ndarray, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Coefficients of the 4 x 4 nodes around each point (N, 4, 4) [y, x], and `basis` rows (N, 2, k)."""
        s = t - 0.5                                     # knots (cell centres) at integer s
        i0 = np.floor(s)
        u = s - i0
        base = i0.astype(np.intp)
        base += 1                                       # padded index of node i0 - 1
        idx = (base[:, 1] * self._stride + base[:, 0])[:, None, None] + self._nodes
        powers = np.empty((*u.shape, 4))
        powers[..., 0] = 1.0
        powers[..., 1] = u
        np.multiply(u, u, out=powers[..., 2])
        np.multiply(powers[..., 2], u, out=powers[..., 3])
        return self._coef[idx], powers @ basis

    def c_at(self, points: np.ndarray) -> np.ndarray:
        """Concentration only at `points` (N, 2) -> (N,)."""
        C, w = self._spline(self._grid_units(points), _B)
        return ((w[:, 1, None, :] @ C) @ w[:, 0, :, None])[:, 0, 0]

    def sample(self, points: np.ndarray) -> Sample:
        """All readings of Assumption 1 at `points` (N, 2)."""
        p = _as_points(points)
        if not np.isfinite(p).all():  # the compiled loop indexes by position: a NaN would read anywhere
            raise ValueError(f"points must be finite, got {p[~np.isfinite(p).all(axis=1)][:3].tolist()}")
        if self._kernel is None:
            return self._sample_numpy(p)
        out = np.zeros((len(p), 8))
        out[:, :2] = p
        self._kernel(self._coef, self._stride, _BASIS, self._lo, self._hi, self._inv_h, self._uv, self._uv_offset,
                     self._uv_stride, self._uv_shift, self._uv_hull, self._uv_last, out)
        return Sample(c=out[:, 0], grad_c=out[:, 1:3], laplacian_c=out[:, 3], v=out[:, 4:6])

    def _sample_numpy(self, points: np.ndarray) -> Sample:
        t = self._grid_units(points)
        C, basis = self._spline(t, _BASIS)
        bx = basis[:, 0].reshape(-1, 3, 4)              # x: weights, d/du, d2/du2 of the 4 nodes
        by = basis[:, 1].reshape(-1, 3, 4)
        M = by @ (C @ bx.transpose(0, 2, 1))            # M[n, q, r]: d^q/dy^q d^r/dx^r in grid units
        grad = M[:, [0, 1], [1, 0]] * self._inv_h
        lap = M[:, 0, 2] * self._inv_h[0] ** 2 + M[:, 2, 0] * self._inv_h[1] ** 2
        return Sample(c=M[:, 0, 0], grad_c=grad, laplacian_c=lap, v=self._velocity(t))

    def v_at(self, points: np.ndarray) -> np.ndarray:
        """Flow velocity at `points` (N, 2) -> (N, 2), bilinear in the face values."""
        return self._velocity(self._grid_units(points))

    def _velocity(self, t: np.ndarray) -> np.ndarray:
        """Bilinear u and v at points in cell units (N, 2), both components at once: indices (N, 2 comp, 2 axes)."""
        f = t[:, None, :] - self._uv_shift
        np.maximum(f, 0.0, out=f)
        np.minimum(f, self._uv_hull, out=f)
        i = np.minimum(f.astype(np.intp), self._uv_last)
        a = f - i
        stride = self._uv_stride
        k = self._uv_offset + i[..., 1] * stride + i[..., 0]           # (N, 2): node (i, j) of each component
        uv = self._uv
        ax, ay = a[..., 0], a[..., 1]
        lo = uv[k] + ax * (uv[k + 1] - uv[k])
        k += stride
        hi = uv[k] + ax * (uv[k + 1] - uv[k])
        return lo + ay * (hi - lo)


def add_noise(sample: Sample, noise: Noise, rng: np.random.Generator) -> Sample:
    """Remark 5: the readings plus independent zero-mean Gaussian noise, one standard deviation per reading.

    ``c + noise.c z0``, ``grad_c + noise.grad_c (z1, z2)``, ``laplacian_c + noise.laplacian_c z3``,
    ``v + noise.v (z4, z5)``, with z ~ N(0, 1) drawn as one (N, 6) block whatever the deviations, so the random
    stream advances the same way for every configuration (a zero deviation leaves its reading unchanged).
    """
    z = rng.standard_normal((sample.c.shape[0], 6))
    return Sample(c=sample.c + noise.c * z[:, 0],
                  grad_c=sample.grad_c + noise.grad_c * z[:, 1:3],
                  laplacian_c=sample.laplacian_c + noise.laplacian_c * z[:, 3],
                  v=sample.v + noise.v * z[:, 4:6])
