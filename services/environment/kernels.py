"""Numba kernels of the transport step (1), bit-identical to the numpy reference in `transport`, and of the
sensors (`sensors.FieldSampler`), equal to their numpy reference to rounding (see the end of this file).

The same finite-volume scheme as `transport._Fluxes` and `Transport.step`, for a cell-centred field c (ny, nx)
and the face-normal velocity parts divided by the cell size, ``up = max(u, 0) / h`` and ``um = min(u, 0) / h``:

- MC half slope of a cell with backward and forward differences a, b:
  ``half = (sign(a) + sign(b)) * min(4 min(|a|, |b|), |a + b|) * 0.125``, zero in the two end cells;
- flux over h through an interior face between cells L and R:
  ``f = up (c_L + half_L) + (c_R - half_R) um - k/h^2 (c_R - c_L)``; through the boundary faces ``um c_0`` and
  ``up c_last`` (inflow carries c = 0, no diffusion);
- rate of a cell: ``L = fy_lo - fy_hi + fx_lo - fx_hi``, summed in that order;
- a sub-step h of SSP-RK(s, 2): ``w_i = w_{i-1} + h/(s-1) L(w_{i-1})``, the sources reset after each stage,
  ``c' = c / s + w_s (s-1) / s``, the sources reset.

Why the fused form: the numpy code makes ~25 passes over the field per stage; `stage` makes one, row by row,
keeping only the slopes and fluxes of the current row in small buffers that stay in cache, with every inner loop
branch-free so that LLVM vectorises it (AVX2 here). Every floating-point operation is the one the numpy code
does, on the same operands in the same order, and there is no fastmath (so no fused multiply-add either): the
results are equal bit for bit.

Why so few functions: numba compiles each jitted function on its own and then re-optimises, in every caller, the
code of every function it calls. Row loops split into helper functions made the cold compile twice as long, so
`stage` is one function. `tick`, the driver looping over a tick's stages, costs such a second compile of `stage`
(about 3.5 s, once per installation): it is there for a thread that advances the field while another runs Python
(`plume-sim`): every return from a kernel takes the GIL back, and each take waited for the other thread's
switch interval; with one call a tick, plume-sim's thread waited 0.48 s for its field thread in a run instead
of 0.63 s. The explicit signatures compile each kernel once, at import (or load it from numba's cache, next to
this file), and keep a literal argument from adding a second specialisation.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import math
import os
import sys


def _numba_without_all_of_scipy_linalg() -> None:
    """Set up numba's CPU target with scipy's BLAS for Cython loaded on its own, not the whole of scipy.linalg.

    numba checks for a BLAS as it sets its CPU target up (`numba.np.arraymath` imports scipy.linalg.cython_blas),
    and importing that submodule imports all of scipy.linalg first: 0.2-0.3 s here, more than numba's own import,
    in every process that loads these kernels, none of which uses BLAS. The extension is loaded by itself under its
    own name for that check, then the name is taken out of `sys.modules` again: whoever imports scipy.linalg later
    (numba's own linear algebra, in a user's kernel, too) imports it the usual way and gets the same module
    (Cython returns the one it made), as a test checks. Anything unexpected: numba imports it the usual way."""
    name = "scipy.linalg.cython_blas"
    if "numba.np.arraymath" in sys.modules or "scipy.linalg" in sys.modules:
        return
    try:
        import scipy  # noqa: PLC0415 (its top level only: submodules are lazy)

        spec = importlib.machinery.PathFinder.find_spec(name, [os.path.join(os.path.dirname(scipy.__file__), "linalg")])
        blas = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(blas)
    except Exception:  # no such file, another layout: the usual way
        return
    sys.modules[name] = blas
    try:
        import numba.np.arraymath  # noqa: F401, PLC0415 (its BLAS check, now)
    finally:
        if sys.modules.get(name) is blas:
            del sys.modules[name]


_numba_without_all_of_scipy_linalg()

import numba  # noqa: E402
import numpy as np  # noqa: E402
from numba import types  # noqa: E402

_F, _I = types.float64, types.intp
_F2, _B2 = types.float64[:, ::1], types.boolean[:, ::1]


@numba.njit(_F(_F, _F, _F), cache=True)
def _half(lo, mid, hi):
    """Half the MC-limited slope of the cell `mid`, ``(sign(a) + sign(b)) min(4 min(|a|, |b|), |a + b|) / 8``.

    sign and min as np.sign and np.minimum: sign(+-0) = +0, NaN propagates through both.
    """
    a, b = mid - lo, hi - mid
    aa, ab, q = abs(a), abs(b), abs(a + b)
    m = aa if (aa <= ab) | math.isnan(aa) else ab
    m *= 4.0
    m = m if (m <= q) | math.isnan(m) else q
    sa = a if math.isnan(a) else (1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0))
    sb = b if math.isnan(b) else (1.0 if b > 0.0 else (-1.0 if b < 0.0 else 0.0))
    return (sa + sb) * m * 0.125


@numba.njit(_F(_F, _F, _F, _F, _F, _F, _F), cache=True)
def _flux(up, um, kh, c_l, h_l, c_r, h_r):
    """Flux over h through an interior face, ``up (c_L + half_L) + (c_R - half_R) um - (c_R - c_L) kh``."""
    return up * (c_l + h_l) + (c_r - h_r) * um - (c_r - c_l) * kh


# nogil: the bus threads of the field server go on while a stage runs
@numba.njit(types.void(_F2, _F2, _F2, _F2, _F2, _F2, _F, _F, _B2, _F, _F, _F, _F, _I, _F2), cache=True, nogil=True)
def stage(src, dst, upx, umx, upy, umy, kx, ky, mask, source_c, fac, inv_s, keep, mode, scratch):
    """One pass over `src` (ny, nx), row by row: the rate ``L = (fy_lo - fy_hi) + fx_lo - fx_hi``, then by `mode`

    0. ``dst = L(src)``;
    1. a forward-Euler stage ``dst = src + L(src) fac``, the sources (`mask`) reset to `source_c`;
    2. the last stage fused with the SSP combination, ``dst = dst inv_s + (src + L(src) fac) keep``, the sources
       reset (numpy: ``w += r * fac``, ``out *= inv_s``, ``w *= keep``, ``out += w``).

    upx, umx (ny, nx + 1) and upy, umy (ny + 1, nx) are the positive and negative parts of the face-normal velocity
    over h, kx, ky = k / hx^2, k / hy^2. `dst` must not be `src`; `scratch` (7, nx + 1) holds the row buffers.
    """
    ny, nx = src.shape
    h_lo, h_hi, fy_lo, fy_hi = scratch[0, :nx], scratch[1, :nx], scratch[2, :nx], scratch[3, :nx]
    half, fx, r = scratch[4, :nx], scratch[5], scratch[6, :nx]
    half[0] = half[nx - 1] = 0.0                # the end cells of a row have zero slope
    for i in range(nx):                         # the bottom face, and zero slopes in the bottom row
        h_lo[i] = 0.0
        fy_lo[i] = umy[0, i] * src[0, i]
    for j in range(ny):
        row, f = src[j], j + 1
        # y: slopes of the row f above (zero in the top row) and the fluxes through face f, its bottom
        if f == ny:
            for i in range(nx):
                fy_hi[i] = upy[ny, i] * row[i]
        else:
            above = src[f]
            if f < ny - 1:
                top = src[f + 1]
                for i in range(nx):
                    h_hi[i] = _half(row[i], above[i], top[i])
            else:
                for i in range(nx):
                    h_hi[i] = 0.0
            up, um = upy[f], umy[f]
            for i in range(nx):
                fy_hi[i] = _flux(up[i], um[i], ky, row[i], h_lo[i], above[i], h_hi[i])
        # x: slopes along the row, then the fluxes through its nx + 1 vertical faces
        up, um = upx[j], umx[j]
        for i in range(1, nx - 1):
            half[i] = _half(row[i - 1], row[i], row[i + 1])
        fx[0] = um[0] * row[0]
        for i in range(1, nx):
            fx[i] = _flux(up[i], um[i], kx, row[i - 1], half[i - 1], row[i], half[i])
        fx[nx] = up[nx] * row[nx - 1]
        for i in range(nx):
            r[i] = ((fy_lo[i] - fy_hi[i]) + fx[i]) - fx[i + 1]
        out, m = dst[j], mask[j]
        if mode == 0:
            for i in range(nx):
                out[i] = r[i]
        elif mode == 1:
            for i in range(nx):
                w = row[i] + r[i] * fac
                out[i] = source_c if m[i] else w
        else:
            for i in range(nx):
                w = out[i] * inv_s + (row[i] + r[i] * fac) * keep
                out[i] = source_c if m[i] else w
        h_lo, h_hi, fy_lo, fy_hi = h_hi, h_lo, fy_hi, fy_lo


@numba.njit(types.void(_F2, _F2, _F2, _F2, _F2, _F2, _F2, _F, _F, _B2, _F, _F, _F, _F, _I, _I, _F2), cache=True,
            nogil=True)
def tick(out, w0, w1, upx, umx, upy, umy, kx, ky, mask, source_c, fac, inv_s, keep, n, s, scratch):
    """A whole tick in place on `out`: n sub-steps of s stages (`transport.Transport._step_kernel` spells the same
    loop in Python), stage i of a sub-step reading w_{i-1} and writing w_i into `w0` or `w1`, the last combining
    into `out`. One call, so a thread advancing the field takes the GIL once a tick, not once a stage."""
    for _ in range(n):
        src = out
        for i in range(s - 1):
            dst = w0 if i % 2 == 0 else w1
            stage(src, dst, upx, umx, upy, umy, kx, ky, mask, source_c, fac, inv_s, keep, 1, scratch)
            src = dst
        stage(src, out, upx, umx, upy, umy, kx, ky, mask, source_c, fac, inv_s, keep, 2, scratch)


# -- the sensors (services.environment.sensors.FieldSampler.sample) ---------------------------------------------

@numba.njit(types.void(types.float64[::1], _I, _F2, types.float64[::1], types.float64[::1], types.float64[::1],
                       types.float64[::1], types.intp[::1], types.intp[::1], _F2, _F2, types.intp[:, ::1], _F2),
            cache=True, nogil=True)
def sample(coef, stride, basis, lo, hi, inv_h, uv, uv_offset, uv_stride, uv_shift, uv_hull, uv_last, points_out):
    """Every reading of `FieldSampler.sample` at N points, in place: `points_out` (N, 8) holds x, y in columns
    0-1 on entry and c, dc/dx, dc/dy, laplacian c, u, v in columns 0-5 on return.

    The arithmetic of the numpy reference point by point (the same clamps, knot indices, basis rows
    [1, u, u^2, u^3] @ basis and bilinear weights); the sums of the 4 x 4 spline nodes may be grouped
    differently from numpy's matrix products, so it agrees with the reference to rounding, not bit for bit.
    The velocity arrays are the sampler's: `uv_shift`, `uv_hull` and `uv_last` are (2, 2) [component, axis].
    """
    wx = np.empty((3, 4))
    wy = np.empty((3, 4))
    t = np.empty(2)
    for n in range(points_out.shape[0]):
        for a in range(2):
            p = points_out[n, a]
            p = lo[a] if p < lo[a] else p           # np.maximum(p, lo), then np.minimum(., hi)
            p = hi[a] if p > hi[a] else p
            t[a] = (p - lo[a]) * inv_h[a]
        ix = 0
        iy = 0
        for a in range(2):
            s = t[a] - 0.5
            i0 = math.floor(s)
            u = s - i0
            u2 = u * u
            u3 = u2 * u
            w = wx if a == 0 else wy
            for q in range(3):
                for b in range(4):
                    col = 4 * q + b
                    w[q, b] = basis[0, col] + u * basis[1, col] + u2 * basis[2, col] + u3 * basis[3, col]
            if a == 0:
                ix = int(i0) + 1
            else:
                iy = int(i0) + 1
        # M[q, r] = sum_a wy[q, a] sum_b C[a, b] wx[r, b]: the five derivatives the readings need
        m00 = m01 = m02 = m10 = m20 = 0.0
        for a in range(4):
            row = (iy + a) * stride + ix
            c0, c1, c2, c3 = coef[row], coef[row + 1], coef[row + 2], coef[row + 3]
            r0 = c0 * wx[0, 0] + c1 * wx[0, 1] + c2 * wx[0, 2] + c3 * wx[0, 3]
            r1 = c0 * wx[1, 0] + c1 * wx[1, 1] + c2 * wx[1, 2] + c3 * wx[1, 3]
            r2 = c0 * wx[2, 0] + c1 * wx[2, 1] + c2 * wx[2, 2] + c3 * wx[2, 3]
            m00 += wy[0, a] * r0
            m01 += wy[0, a] * r1
            m02 += wy[0, a] * r2
            m10 += wy[1, a] * r0
            m20 += wy[2, a] * r0
        out = points_out[n]
        out[0] = m00
        out[1] = m01 * inv_h[0]
        out[2] = m10 * inv_h[1]
        out[3] = m02 * inv_h[0] * inv_h[0] + m20 * inv_h[1] * inv_h[1]
        for comp in range(2):                       # bilinear u (comp 0) and v (comp 1) in their face grids
            fx = t[0] - uv_shift[comp, 0]
            fy = t[1] - uv_shift[comp, 1]
            fx = 0.0 if fx < 0.0 else fx
            fy = 0.0 if fy < 0.0 else fy
            fx = uv_hull[comp, 0] if fx > uv_hull[comp, 0] else fx
            fy = uv_hull[comp, 1] if fy > uv_hull[comp, 1] else fy
            jx = min(int(fx), uv_last[comp, 0])
            jy = min(int(fy), uv_last[comp, 1])
            ax = fx - jx
            ay = fy - jy
            k = uv_offset[comp] + jy * uv_stride[comp] + jx
            lo_v = uv[k] + ax * (uv[k + 1] - uv[k])
            k += uv_stride[comp]
            hi_v = uv[k] + ax * (uv[k + 1] - uv[k])
            out[4 + comp] = lo_v + ay * (hi_v - lo_v)


@numba.njit(types.void(_F2, types.float64[::1], types.float64[::1], types.float64[::1], types.float64[::1], _F2),
            cache=True, nogil=True)
def spline_coefficients(c, mx, cpx, my, cpy, coef):
    """The cubic B-spline coefficients of `c` (ny, nx), evenly extended, into `coef` (ny + 4, nx + 4) with two
    ghost rows and columns a side: what `scipy.ndimage.spline_filter(c, 3, mode="reflect")` gives, to rounding
    (scipy starts its recursion from a truncated sum, a little off below about 15 cells; this solve is exact).

    Along each axis the interpolation condition ``(a[i-1] + 4 a[i] + a[i+1]) / 6 = c[i]``, with the even
    extension ``a[-1] = a[0]``, ``a[n] = a[n-1]``, is a tridiagonal system (5/6 in the two corners), solved by
    the Thomas algorithm: `mx`, `my` are the inverses of its forward-sweep pivots and `cpx`, `cpy` its
    back-substitution factors (`spline_factors`). The y pass runs over whole rows, so its inner loop is over
    contiguous memory.
    """
    ny, nx = c.shape
    off = 1.0 / 6.0
    for j in range(ny):                             # x: each row on its own
        out, src = coef[j + 2], c[j]
        prev = 0.0
        for i in range(nx):
            prev = (src[i] - off * prev) * mx[i]
            out[i + 2] = prev
        for i in range(nx - 2, -1, -1):
            out[i + 2] -= cpx[i] * out[i + 3]
    out, m = coef[2], my[0]                         # y: whole rows at a time, row 0 with nothing below
    for i in range(2, nx + 2):
        out[i] = out[i] * m
    for j in range(1, ny):
        out, below, m = coef[j + 2], coef[j + 1], my[j]
        for i in range(2, nx + 2):
            out[i] = (out[i] - off * below[i]) * m
    for j in range(ny - 2, -1, -1):
        out, above, f = coef[j + 2], coef[j + 3], cpy[j]
        for i in range(2, nx + 2):
            out[i] -= f * above[i]
    for i in range(2, nx + 2):  # even ghosts, the near ones first (with one cell the far ones mirror them)
        coef[1, i] = coef[2, i]
        coef[ny + 2, i] = coef[ny + 1, i]
        coef[0, i] = coef[3, i]
        coef[ny + 3, i] = coef[ny, i]
    for j in range(ny + 4):
        r = coef[j]
        r[1] = r[2]
        r[nx + 2] = r[nx + 1]
        r[0] = r[3]
        r[nx + 3] = r[nx]


def spline_factors(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The Thomas algorithm's inverse pivots and back-substitution factors of the n x n system of
    `spline_coefficients` (diagonal 4/6, 5/6 in the corners, off-diagonals 1/6)."""
    diag = np.full(n, 4.0 / 6.0)
    diag[0] = diag[-1] = 5.0 / 6.0 if n > 1 else 1.0
    off = 1.0 / 6.0
    m, cp = np.empty(n), np.zeros(n)
    m[0] = diag[0]
    for i in range(1, n):
        cp[i - 1] = off / m[i - 1]
        m[i] = diag[i] - off * cp[i - 1]
    return 1.0 / m, cp
