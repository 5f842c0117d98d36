"""Numba kernels of the transport step (1), bit-identical to the numpy reference in `transport`.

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
code of every function it calls. Row loops split into helper functions, and a jitted driver looping over the
stages, made the cold compile twice as long; the stages are therefore looped over in Python (a few microseconds
per call) and `stage` is one function. The explicit signatures compile each kernel once, at import (or load it
from numba's cache, next to this file), and keep a literal argument from adding a second specialisation.
"""

from __future__ import annotations

import math

import numba
from numba import types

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
