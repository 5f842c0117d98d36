"""Sensor readings of Assumption 1 from the cubic B-spline of the field; Remark 5 noise.

Floating-point errors raise, except underflow: the far tail of a Gaussian underflowing to 0 is the right answer.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from schemas.scenario import Noise
from services.environment.grid import FaceVelocity, Grid
from services.environment.sensors import FieldSampler, Sample, add_noise

X0, Y0, SIGMA = 10.02, 5.03, 0.5    # puff centre off the grid lines


@pytest.fixture(autouse=True)
def _raise_on_fp_errors():
    with np.errstate(all="raise", under="ignore"):
        yield


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


def paper_grid(nx: int = 200) -> Grid:
    return Grid(0.0, 20.0, 0.0, 10.0, nx, nx // 2)


def puff(x: np.ndarray, y: np.ndarray):
    """Gaussian exp(-r^2 / (2 sigma^2)), its gradient and its Laplacian (r^2 / sigma^4 - 2 / sigma^2) c."""
    dx, dy = x - X0, y - Y0
    r2 = dx * dx + dy * dy
    c = np.exp(-r2 / (2.0 * SIGMA**2))
    grad = np.stack([-dx / SIGMA**2 * c, -dy / SIGMA**2 * c], axis=-1)
    return c, grad, (r2 / SIGMA**4 - 2.0 / SIGMA**2) * c


def puff_errors(nx: int, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Errors of c, grad c, laplacian c: the maxima relative to each one's maximum (1, 1/(sigma sqrt e), 2/sigma^2),
    and the RMS relative to each one's RMS over the points."""
    grid = paper_grid(nx)
    X, Y = grid.centers()
    s = FieldSampler(grid, puff(X, Y)[0], FaceVelocity.zero(grid)).sample(points)
    exact = puff(points[:, 0], points[:, 1])
    got = (s.c, s.grad_c, s.laplacian_c)
    scale = (1.0, 1.0 / (SIGMA * np.sqrt(np.e)), 2.0 / SIGMA**2)
    worst = [np.abs(a - b).max() / m for a, b, m in zip(got, exact, scale, strict=True)]
    rms = [np.sqrt(np.mean((a - b) ** 2) / np.mean(b**2)) for a, b in zip(got, exact, strict=True)]
    return np.array(worst), np.array(rms)


def test_puff_readings_match_the_exact_field(rng):
    """h = 0.1: max errors 2.0e-5 (c), 3.3e-4 (grad), 5.4e-3 (Laplacian) of their maxima here; bounds 1e-4, 1e-3,
    1e-2 (over other seeds the Laplacian's reached 6.1e-3).

    Halving h divides the RMS errors by ~17-19, ~8.5-9, ~4.0-4.4 (orders 4, 3, 2 of a cubic spline); asserted >= 2^3.5,
    2^2.5, 2^1.8. (The maxima over random points are too irregular to show the order.)
    """
    points = np.column_stack([rng.uniform(X0 - 2.0, X0 + 2.0, 2000), rng.uniform(Y0 - 2.0, Y0 + 2.0, 2000)])
    worst, rms = zip(*(puff_errors(nx, points) for nx in (100, 200, 400)), strict=True)
    assert np.all(worst[1] <= [1e-4, 1e-3, 1e-2]), worst[1]
    ratios = np.array(rms[:-1]) / np.array(rms[1:])
    assert np.all(ratios >= 2.0 ** np.array([3.5, 2.5, 1.8])), ratios


def test_value_is_scipy_cubic_spline_with_even_extension_and_clamped(rng):
    """Any field: c equals scipy's order-3 map_coordinates (mode "reflect"), inside, in the half-cell strip along
    the walls, and outside the domain after clamping to it."""
    grid = paper_grid()
    c = rng.random((grid.ny, grid.nx))
    pts = np.column_stack([rng.uniform(-1.0, 21.0, 2000), rng.uniform(-1.0, 11.0, 2000)])
    sampler = FieldSampler(grid, c, FaceVelocity.zero(grid))
    x, y = np.clip(pts[:, 0], 0.0, 20.0), np.clip(pts[:, 1], 0.0, 10.0)
    ref = ndimage.map_coordinates(c, [y / grid.hy - 0.5, x / grid.hx - 0.5], order=3, mode="reflect")
    assert np.abs(sampler.c_at(pts) - ref).max() < 1e-12
    assert np.abs(sampler.sample(pts).c - ref).max() < 1e-12


def test_normal_gradient_is_zero_at_the_walls(rng):
    grid = paper_grid()
    sampler = FieldSampler(grid, rng.random((grid.ny, grid.nx)), FaceVelocity.zero(grid))
    y = rng.uniform(0.0, 10.0, 50)
    for x in (0.0, 20.0):
        s = sampler.sample(np.column_stack([np.full(50, x), y]))
        assert np.abs(s.grad_c[:, 0]).max() < 1e-9


def test_laplacian_is_continuous_across_grid_lines(rng):
    """Just left and right of a knot (a cell-centre line) and of a face line, the Laplacian of a rough random
    field differs by O(eps); a bilinear or finite-difference reading would jump by O(1) of its scale there."""
    grid = paper_grid()
    sampler = FieldSampler(grid, rng.random((grid.ny, grid.nx)), FaceVelocity.zero(grid))
    y = rng.uniform(1.0, 9.0, 200)
    scale = np.abs(sampler.sample(np.column_stack([rng.uniform(1, 19, 200), y])).laplacian_c).max()
    eps = 1e-9
    for line in (grid.xc[57], grid.xf[80], grid.xc[0]):
        left = sampler.sample(np.column_stack([np.full(200, line - eps), y])).laplacian_c
        right = sampler.sample(np.column_stack([np.full(200, line + eps), y])).laplacian_c
        assert np.abs(right - left).max() < 1e-5 * scale
    x = rng.uniform(1.0, 19.0, 200)
    below = sampler.sample(np.column_stack([x, np.full(200, grid.yc[31] - eps)])).laplacian_c
    above = sampler.sample(np.column_stack([x, np.full(200, grid.yc[31] + eps)])).laplacian_c
    assert np.abs(above - below).max() < 1e-5 * scale


def test_velocity_is_exact_for_a_linear_field(rng):
    """u = 0.3 + 0.1 x - 0.2 y on the u faces, v = -0.4 + 0.05 x + 0.1 y on the v faces: bilinear is exact within
    each component's node hull; outside it the nearest hull value is returned."""
    grid = paper_grid()
    ux, uy = np.meshgrid(grid.xf, grid.yc)
    vx, vy = np.meshgrid(grid.xc, grid.yf)
    vel = FaceVelocity(grid, 0.3 + 0.1 * ux - 0.2 * uy, -0.4 + 0.05 * vx + 0.1 * vy)
    sampler = FieldSampler(grid, np.zeros((grid.ny, grid.nx)), vel)
    pts = np.column_stack([rng.uniform(0.05, 19.95, 500), rng.uniform(0.05, 9.95, 500)])
    got = sampler.sample(pts).v
    x, y = pts.T
    assert np.allclose(got[:, 0], 0.3 + 0.1 * x - 0.2 * y, rtol=0, atol=1e-12)
    assert np.allclose(got[:, 1], -0.4 + 0.05 * x + 0.1 * y, rtol=0, atol=1e-12)
    assert np.allclose(sampler.v_at(pts), got, rtol=0, atol=0)
    corner = sampler.v_at(np.array([[-3.0, 12.0]]))[0]
    assert np.allclose(corner, [0.3 - 0.2 * 9.95, -0.4 + 0.05 * 0.05 + 0.1 * 10.0], rtol=0, atol=1e-12)


def test_uniform_velocity_and_shapes():
    grid = paper_grid(40)
    sampler = FieldSampler(grid, np.ones((grid.ny, grid.nx)), FaceVelocity.uniform(grid, (0.5, 0.2)))
    s = sampler.sample(np.array([3.0, 4.0]))
    assert s.c.shape == (1,) and s.grad_c.shape == (1, 2) and s.laplacian_c.shape == (1,) and s.v.shape == (1, 2)
    assert np.allclose(s.c, 1.0) and np.allclose(s.grad_c, 0.0) and np.allclose(s.laplacian_c, 0.0, atol=1e-12)
    assert np.allclose(s.v, [[0.5, 0.2]])
    with pytest.raises(ValueError, match="points"):
        sampler.sample(np.zeros((3, 3)))
    for backend in ("numba", "numpy"):  # the compiled loop would index anywhere with a NaN
        with pytest.raises(ValueError, match="finite"):
            FieldSampler(grid, np.ones((grid.ny, grid.nx)), FaceVelocity.zero(grid), backend).sample([[np.nan, 1.0]])
    with pytest.raises(ValueError, match="shape"):
        FieldSampler(grid, np.ones((3, 3)), FaceVelocity.zero(grid))


def clean_sample(n: int) -> Sample:
    return Sample(c=np.full(n, 0.5), grad_c=np.full((n, 2), -1.0), laplacian_c=np.full(n, 2.0),
                  v=np.full((n, 2), 0.1))


def test_noise_is_reproducible_with_the_requested_std():
    """20000 readings: each std within 3 % of the requested one (its sampling error is ~0.5 %), mean ~ 0."""
    noise = Noise(c=0.01, grad_c=0.1, laplacian_c=0.5, v=0.02)
    clean = clean_sample(20000)
    a = add_noise(clean, noise, np.random.default_rng(5))
    b = add_noise(clean, noise, np.random.default_rng(5))
    for field in ("c", "grad_c", "laplacian_c", "v"):
        assert np.array_equal(getattr(a, field), getattr(b, field))
    for field, std in (("c", 0.01), ("grad_c", 0.1), ("laplacian_c", 0.5), ("v", 0.02)):
        e = getattr(a, field) - getattr(clean, field)
        assert np.all(np.abs(e.std(axis=0) / std - 1.0) < 0.03), field
        assert np.all(np.abs(e.mean(axis=0)) < 4.0 * std / np.sqrt(e.shape[0])), field
    other = add_noise(clean, noise, np.random.default_rng(6))
    assert not np.array_equal(other.c, a.c)


def test_zero_noise_leaves_readings_unchanged(rng):
    clean = clean_sample(30)
    s = add_noise(clean, Noise(), rng)
    for field in ("c", "grad_c", "laplacian_c", "v"):
        assert np.array_equal(getattr(s, field), getattr(clean, field))


@pytest.mark.parametrize("nx, ny", [(200, 100), (41, 17)])
def test_compiled_sampler_equals_the_numpy_reference(rng, nx, ny):
    """The numba backend (Thomas solves for the coefficients, one loop over the points) gives the numpy
    reference's readings (scipy's spline_filter and array code) to rounding, inside, on and outside the walls,
    for a rough random field and a random face velocity, on grids whose sizes are not the paper's. (Below about
    15 cells scipy's recursive filter starts from a truncated sum: 6e-7 off at 5 cells, see the next test.)"""
    grid = Grid(0.0, 20.0, 0.0, 10.0, nx, ny)
    c = rng.random((ny, nx))
    vel = FaceVelocity(grid, rng.standard_normal((ny, nx + 1)), rng.standard_normal((ny + 1, nx)))
    fast, ref = FieldSampler(grid, c, vel, backend="numba"), FieldSampler(grid, c, vel, backend="numpy")
    assert np.abs(fast._coef - ref._coef).max() < 1e-14 * np.abs(ref._coef).max()
    pts = np.column_stack([rng.uniform(-1.0, 21.0, 3000), rng.uniform(-1.0, 11.0, 3000)])
    pts[:4] = [[0.0, 0.0], [20.0, 10.0], [grid.xc[1], grid.yc[0]], [grid.xf[2], grid.yf[1]]]
    a, b = fast.sample(pts), ref.sample(pts)
    for name in ("c", "grad_c", "laplacian_c", "v"):
        got, want = getattr(a, name), getattr(b, name)
        assert got.shape == want.shape
        assert np.abs(got - want).max() <= 1e-13 * np.abs(want).max(), name
    with pytest.raises(ValueError, match="backend"):
        FieldSampler(grid, c, vel, backend="fortran")


@pytest.mark.parametrize("nx, ny", [(37, 5), (6, 2), (3, 1)])
def test_compiled_spline_interpolates_on_small_grids(rng, nx, ny):
    """The defining property of the coefficients: the spline equals the field at every cell centre. The
    tridiagonal solves hold it to rounding on any grid (scipy's filter is off by 6e-7 at 5 cells, 4e-4 at 2), and
    the ghost coefficients extend it evenly (a grid one cell high once read a ghost before it was set)."""
    grid = Grid(0.0, 20.0, 0.0, 10.0, nx, ny)
    c = rng.random((ny, nx))
    X, Y = grid.centers()
    sampler = FieldSampler(grid, c, FaceVelocity.zero(grid), backend="numba")
    got = sampler.sample(np.column_stack([X.ravel(), Y.ravel()]))
    assert np.abs(got.c - c.ravel()).max() < 1e-14
    # between the centres and out to the walls too (the ghost coefficients): a constant field is read exactly
    flat = FieldSampler(grid, np.full((ny, nx), 0.7), FaceVelocity.zero(grid), backend="numba")
    pts = np.column_stack([rng.uniform(0.0, 20.0, 500), rng.uniform(0.0, 10.0, 500)])
    assert np.abs(flat.sample(pts).c - 0.7).max() < 1e-14


def test_compiled_coefficients_read_nothing_but_the_field(rng):
    """Every coefficient, ghosts included, comes from the field: an output buffer full of NaN (what np.empty may
    hold) or of zeros gives the same coefficients. (A pass that read the buffer's first ghost row times 0 once
    let garbage through as NaN, at step 951 of a run.)"""
    from services.environment import kernels

    c = rng.random((17, 41))
    fx, fy = kernels.spline_factors(41), kernels.spline_factors(17)
    a, b = np.full((21, 45), np.nan), np.zeros((21, 45))
    kernels.spline_coefficients(c, *fx, *fy, a)
    kernels.spline_coefficients(c, *fx, *fy, b)
    assert np.isfinite(a).all() and np.array_equal(a, b)


def test_a_sampler_reads_each_flow_it_is_given(rng):
    """What a sampler derives from the velocity is kept while the same flow comes back (a steady flow, every field
    step), and made again for another: the readings are those of the flow each sampler was given."""
    grid = paper_grid()
    ux, uy = np.meshgrid(grid.xf, grid.yc)
    vx, vy = np.meshgrid(grid.xc, grid.yf)
    one = FaceVelocity(grid, 0.3 + 0.1 * ux, -0.4 + 0.1 * vy)
    other = FaceVelocity(grid, -0.2 * uy, 0.05 * vx)
    c = rng.random((grid.ny, grid.nx))
    pts = np.column_stack([rng.uniform(0.05, 19.95, 50), rng.uniform(0.05, 9.95, 50)])
    fresh = {id(v): FieldSampler(grid, c, v, backend="numpy").sample(pts).v for v in (one, other)}
    for v in (one, one, other, one, other, other):  # hits and misses of the kept flow, in turn
        assert np.array_equal(FieldSampler(grid, c, v).sample(pts).v, fresh[id(v)])
