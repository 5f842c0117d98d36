"""The Navier-Stokes flow against published and analytic answers, the direct steady solver against the
time-marched reference, and the on-disk cache.

References:
- U. Ghia, K. N. Ghia, C. T. Shin, "High-Re solutions for incompressible flow using the Navier-Stokes
  equations and a multigrid method", J. Comput. Phys. 48 (1982) 387-411, Tables I and II (Re = 100,
  129 x 129 grid): centreline velocities of the unit lid-driven cavity.
- Stokes' first problem (impulsively started plate): u = U erfc(d / (2 sqrt(nu t))) at distance d.
"""

from __future__ import annotations

import time

import msgspec
import numpy as np
import pytest
from scipy.interpolate import CubicSpline, RegularGridInterpolator
from scipy.special import erfc

from schemas.scenario import Domain, Flow, Scenario, load
from services.environment import flow, flow_cache, steady
from services.environment.grid import FaceVelocity, Grid

# Ghia et al. (1982), Table I, Re = 100: (y, u) on the vertical line x = 0.5.
GHIA_U = np.array([
    (1.0000, 1.00000), (0.9766, 0.84123), (0.9688, 0.78871), (0.9609, 0.73722), (0.9531, 0.68717),
    (0.8516, 0.23151), (0.7344, 0.00332), (0.6172, -0.13641), (0.5000, -0.20581), (0.4531, -0.21090),
    (0.2813, -0.15662), (0.1719, -0.10150), (0.1016, -0.06434), (0.0703, -0.04775), (0.0625, -0.04192),
    (0.0547, -0.03717), (0.0000, 0.00000),
])
# Ghia et al. (1982), Table II, Re = 100: (x, v) on the horizontal line y = 0.5.
GHIA_V = np.array([
    (1.0000, 0.00000), (0.9688, -0.05906), (0.9609, -0.07391), (0.9531, -0.08864), (0.9453, -0.10313),
    (0.9063, -0.16914), (0.8594, -0.22445), (0.8047, -0.24533), (0.5000, 0.05454), (0.2344, 0.17527),
    (0.2266, 0.17507), (0.1563, 0.16077), (0.0938, 0.12317), (0.0781, 0.10890), (0.0703, 0.10091),
    (0.0625, 0.09233), (0.0000, 0.00000),
])
# Absolute, in units of the lid speed. Measured 0.0038 (u), 0.0086 (v) on 64x64 and 0.0043, 0.0082 on 64x48;
# the converged solution (512x512) is itself 0.0050 (u), 0.0092 (v) from Ghia's table: it cannot be much tighter.
GHIA_TOL = 0.015


@pytest.fixture(autouse=True)
def _fp_errors():
    old = np.seterr(all="raise")
    yield
    np.seterr(**old)


def _with_grid(sc: Scenario, nx: int, ny: int) -> Scenario:
    return msgspec.structs.replace(sc, domain=msgspec.structs.replace(sc.domain, nx=nx, ny=ny))


def _u_profile(fv: FaceVelocity, x: float, y: np.ndarray, u_south: float, u_north: float) -> np.ndarray:
    """u(x, y): linear in x between face columns, then in y between cell centres and the walls."""
    g = fv.grid
    col = np.array([np.interp(x, g.xf, row) for row in fv.u])
    return np.interp(y, np.r_[g.y0, g.yc, g.y1], np.r_[u_south, col, u_north])


def _v_profile(fv: FaceVelocity, x: np.ndarray, y: float, v_west: float, v_east: float) -> np.ndarray:
    g = fv.grid
    row = np.array([np.interp(y, g.yf, c) for c in fv.v.T])
    return np.interp(x, np.r_[g.x0, g.xc, g.x1], np.r_[v_west, row, v_east])


@pytest.fixture(scope="module", params=[(64, 64), (64, 48)], ids=["64x64", "64x48"])
def cavity(request, tmp_path_factory) -> tuple[FaceVelocity, float]:
    """Steady cavity-re100 through make_flow, cold cache; (field, seconds)."""
    nx, ny = request.param
    sc = _with_grid(load("cavity-re100"), nx, ny)
    with pytest.MonkeyPatch.context() as mp, np.errstate(all="raise"):
        mp.setenv("PLUME_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))
        t = time.perf_counter()
        model = flow.make_flow(sc)
        return model.velocity(), time.perf_counter() - t


def test_cavity_centrelines_match_ghia(cavity):
    fv, seconds = cavity
    u = _u_profile(fv, 0.5, GHIA_U[:, 0], 0.0, 1.0)
    v = _v_profile(fv, GHIA_V[:, 0], 0.5, 0.0, 0.0)
    du, dv = np.abs(u - GHIA_U[:, 1]).max(), np.abs(v - GHIA_V[:, 1]).max()
    print(f"{fv.grid.nx}x{fv.grid.ny}: max |u - Ghia| = {du:.4f}, max |v - Ghia| = {dv:.4f}, {seconds:.1f} s")
    assert du < GHIA_TOL
    assert dv < GHIA_TOL


# Centreline extrema (min u on x = 0.5, max and min v on y = 0.5) of the converged discrete solution:
# Richardson extrapolation of this solver's 256x256 and 512x512 fields (measured here; the two differ by
# 6e-5 at most). Ghia's table is about 0.003 (u) and 0.008 (v, near its minimum) away from these, which is
# why the comparison with it cannot be tighter than GHIA_TOL suggests.
CAVITY_EXTREMA = (-0.21404246, 0.17957302, -0.25380336)
# Bounds 2x the measured errors, which are second order: 5.0e-3, 1.2e-3, 3.0e-4 on 32, 64, 128 squared.
EXTREMA_TOL = {(64, 64): 2.5e-3, (64, 48): 4e-3}  # measured 1.2e-3 and 1.9e-3


def test_cavity_centreline_extrema_converge(cavity):
    fv, _ = cavity
    g = fv.grid
    u = CubicSpline(np.r_[g.y0, g.yc, g.y1], np.r_[0.0, fv.u[:, g.nx // 2], 1.0])  # x = 0.5 is a face column
    v = CubicSpline(np.r_[g.x0, g.xc, g.x1], np.r_[0.0, fv.v[g.ny // 2], 0.0])  # and y = 0.5 a face row
    t = np.linspace(0.0, 1.0, 20001)
    err = np.abs(np.array([u(t).min(), v(t).max(), v(t).min()]) - CAVITY_EXTREMA)
    print(f"{g.nx}x{g.ny}: centreline extrema errors {err}")
    assert err.max() < EXTREMA_TOL[g.nx, g.ny]


def test_cavity_is_divergence_free_with_closed_walls(cavity):
    fv, _ = cavity
    assert np.abs(fv.divergence()).max() < flow.DIVERGENCE_TOL
    assert not fv.u[:, [0, -1]].any()
    assert not fv.v[[0, -1], :].any()


def test_frozen_field_is_read_only(cavity):
    fv, _ = cavity
    with pytest.raises(ValueError, match="read-only"):
        fv.u[0, 1] = 1.0


SMALL = Grid(0.0, 1.0, 0.0, 1.0, 16, 16)
SMALL_FLOW = Flow(kind="navier-stokes", re=100.0, u_north=1.0)


def test_cache_second_call_loads_bit_for_bit_without_solving(tmp_path, monkeypatch):
    monkeypatch.setenv("PLUME_CACHE_DIR", str(tmp_path))
    calls = []
    solve = flow.solve_direct
    monkeypatch.setattr(flow, "solve_direct", lambda *a, **k: calls.append(1) or solve(*a, **k))
    first = flow.steady_state(SMALL, SMALL_FLOW)
    second = flow.steady_state(SMALL, SMALL_FLOW)
    assert len(calls) == 1
    assert first.u.tobytes() == second.u.tobytes()
    assert first.v.tobytes() == second.v.tobytes()
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == [f"ns-steady-{flow_cache.cache_key(SMALL, SMALL_FLOW)}.npz"]  # no temporary file left


def test_cache_replaces_a_corrupt_file(tmp_path, monkeypatch):
    monkeypatch.setenv("PLUME_CACHE_DIR", str(tmp_path))
    path = tmp_path / f"ns-steady-{flow_cache.cache_key(SMALL, SMALL_FLOW)}.npz"
    path.write_bytes(b"half a file")
    fv = flow.steady_state(SMALL, SMALL_FLOW)
    with np.load(path) as z:
        assert np.array_equal(z["u"], fv.u)


def test_cache_key_and_directory(tmp_path, monkeypatch):
    key = flow_cache.cache_key(SMALL, SMALL_FLOW)
    assert key == flow_cache.cache_key(Grid(0.0, 1.0, 0.0, 1.0, 16, 16), Flow(kind="navier-stokes", u_north=1.0))
    assert key != flow_cache.cache_key(SMALL, msgspec.structs.replace(SMALL_FLOW, re=100.0 + 1e-12))
    assert key != flow_cache.cache_key(SMALL, msgspec.structs.replace(SMALL_FLOW, v_west=1e-12))
    assert key != flow_cache.cache_key(Grid(0.0, 1.0, 0.0, 1.0, 16, 17), SMALL_FLOW)
    # the direct solve does not march in time: its field, and so its key, ignores the marching settings
    assert key == flow_cache.cache_key(SMALL, msgspec.structs.replace(SMALL_FLOW, steady_tol=1e-3, max_time=1.0))
    monkeypatch.delenv("PLUME_CACHE_DIR", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert flow_cache.cache_dir() == tmp_path / ".cache" / "plume-cosim"


def test_no_steady_state_by_max_time_raises():
    with pytest.raises(flow.SteadyStateError, match=r"flow\.max_time = 0\.5"):
        flow.solve_steady(SMALL, msgspec.structs.replace(SMALL_FLOW, max_time=0.5))


def test_no_direct_steady_state_raises_and_caches_nothing(tmp_path, monkeypatch):
    """Re = 1000 on 16x16 cells (cell Peclet number 62): Newton from Stokes diverges."""
    monkeypatch.setenv("PLUME_CACHE_DIR", str(tmp_path))
    with pytest.raises(flow.SteadyStateError, match=r"re = 1000\.0.*did not converge"):
        flow.steady_state(SMALL, msgspec.structs.replace(SMALL_FLOW, re=1000.0))
    assert not list(tmp_path.iterdir())


def test_uniform_and_none():
    sc = load("puff")
    model = flow.make_flow(sc)
    assert isinstance(model, flow.FlowModel)
    model.advance(0.01)
    fv = model.velocity()
    assert np.all(fv.u == 0.5)
    assert np.all(fv.v == 0.2)
    still = flow.make_flow(msgspec.structs.replace(sc, flow=Flow(kind="none")))
    assert not still.velocity().u.any()
    assert not still.velocity().v.any()


def test_unsteady_stokes_first_problem():
    """Walls started impulsively, +1 north and -1 south, in a long box: mid-box u(y, t) is Stokes' first
    problem twice, erfc((1 - y) / s) - erfc(y / s), s = 2 sqrt(t / re), within 0.01 at t = 0.1.

    The opposite walls carry opposite fluxes, so no return flow is needed away from the end walls.
    """
    grid = Grid(0.0, 4.0, 0.0, 1.0, 32, 256)
    conf = Flow(kind="navier-stokes", steady=False, re=100.0, u_north=1.0, u_south=-1.0)
    model = flow.EvolvingFlow(grid, conf)
    assert not model.velocity().u.any()
    for _ in range(10):
        model.advance(0.01)  # each in 6 sub-steps: the CFL bound is 0.5 hy / 1 = 0.00195
    fv, s = model.velocity(), 2.0 * np.sqrt(0.1 / conf.re)
    exact = erfc((1.0 - grid.yc) / s) - erfc(grid.yc / s)
    assert np.abs(fv.u[:, grid.nx // 2] - exact).max() < 0.01
    assert np.abs(fv.divergence()).max() < flow.DIVERGENCE_TOL


def test_unsteady_tends_to_the_steady_state():
    """Sub-stepped evolution (advance(0.02) = 2 steps of the steady solver's 0.01) reaches its field."""
    conf = msgspec.structs.replace(SMALL_FLOW, steady=False)
    model = flow.make_flow(Scenario(name="small", domain=Domain(x=(0.0, 1.0), y=(0.0, 1.0), nx=16, ny=16),
                                    flow=conf))
    assert isinstance(model, flow.EvolvingFlow)
    for _ in range(1500):
        model.advance(0.02)
    assert model.t == pytest.approx(30.0)
    assert model._stepper is not None
    assert model._stepper.dt == flow.time_step(SMALL, SMALL_FLOW.re, 1.0) == 0.01
    steady, now = flow.solve_steady(SMALL, SMALL_FLOW), model.velocity()
    assert np.abs(now.u - steady.u).max() < 1e-5
    assert np.abs(now.v - steady.v).max() < 1e-5


def test_paper_flow_bends_the_plumes():
    """Both paper scenarios share one flow (solved once per test session, cached); about 0.2 at both sources
    (the vortex carries each plume about 2 m in the 10 s of the run: the front visibly tilts), 1 at the walls."""
    single, multi = load("paper-single"), load("paper-multi")
    assert single.domain == multi.domain
    assert single.flow == multi.flow
    t = time.perf_counter()
    fv = flow.make_flow(single).velocity()
    seconds = time.perf_counter() - t
    g = fv.grid
    u = RegularGridInterpolator((g.yc, g.xf), fv.u)
    v = RegularGridInterpolator((g.yf, g.xc), fv.v)
    speeds = [float(np.hypot(u((y, x)), v((y, x)))) for x, y in single.plume.sources]
    uc, vc = fv.at_centers()
    top = np.hypot(uc, vc).max()
    print(f"paper flow: {seconds:.1f} s, speed at sources {speeds}, max {top:.3f}")
    assert all(0.15 <= s <= 1.0 for s in speeds)
    assert top < 1.1
    assert np.abs(fv.divergence()).max() < flow.DIVERGENCE_TOL


# The direct steady solver (steady.py) against the time-marched reference (flow.solve_steady).

CAVITY32 = Grid(0.0, 1.0, 0.0, 1.0, 32, 32)
# The paper's box and flow (schemas/scenarios/paper-multi.toml) at a quarter of its 240x160 resolution.
PAPER_BOX = Grid(-5.0, 25.0, -5.0, 15.0, 60, 40)
PAPER_FLOW = Flow(kind="navier-stokes", re=5.0, u_north=1.0, u_south=-1.0, v_east=-1.0, v_west=1.0,
                  steady_tol=1e-4, max_time=400.0)


def _walls(conf: Flow) -> flow.Walls:
    return flow.Walls.from_conf(conf)


def _differences(a, b) -> tuple[float, float]:
    """(max |a - b| over both components, relative L2 difference |a - b| / |b|)."""
    top = max(np.abs(a.u - b.u).max(), np.abs(a.v - b.v).max())
    sq = np.sum((a.u - b.u) ** 2) + np.sum((a.v - b.v) ** 2)
    return float(top), float(np.sqrt(sq / (np.sum(b.u**2) + np.sum(b.v**2))))


def _stepper_gamma(grid: Grid, conf: Flow, fv: FaceVelocity) -> float:
    """Seibold's upwinding weight as the time stepper has it at the marched steady state."""
    dt = flow.time_step(grid, conf.re, _walls(conf).speed)
    return flow.ProjectionStepper(grid, conf.re, _walls(conf), dt).gamma(fv.u, fv.v)


@pytest.fixture(scope="module", params=["cavity-32x32", "paper-box-60x40"])
def marched_and_direct(request):
    """(grid, conf, time-marched field, direct field with centred fluxes, direct with the stepper's gamma)."""
    grid, conf = {"cavity-32x32": (CAVITY32, SMALL_FLOW), "paper-box-60x40": (PAPER_BOX, PAPER_FLOW)}[request.param]
    with np.errstate(all="raise"):
        marched = flow.solve_steady(grid, conf)
        direct = flow.solve_direct(grid, conf)
        s = steady.solve(grid, conf.re, _walls(conf), _stepper_gamma(grid, conf, marched))
    return grid, conf, marched, direct, FaceVelocity(grid, s.u, s.v)


# Measured (max, relative L2) differences from the marched field. Centred: cavity 0.0338, 0.0292; paper box
# 0.0336, 0.0318. With the stepper's gamma (0.35, 0.49): cavity 0.0185, 0.0090; paper box 0.0175, 0.0059.
# Bounds are 1.5x those. The rest is the projection method's O(dt) splitting error, largest at the corners
# (`test_marched_tends_to_the_direct_solution_as_dt_shrinks`).
MARCHED_BOUNDS = {(32, 32): ((0.051, 0.044), (0.028, 0.0135)), (60, 40): ((0.050, 0.048), (0.026, 0.0089))}


def test_direct_matches_marched(marched_and_direct):
    grid, _, marched, direct, upwind = marched_and_direct
    (top, rel), (top_up, rel_up) = _differences(direct, marched), _differences(upwind, marched)
    print(f"{grid.nx}x{grid.ny}: direct - marched: centred max {top:.4f}, rel L2 {rel:.4f}; "
          f"stepper's gamma max {top_up:.4f}, rel L2 {rel_up:.4f}")
    (b_top, b_rel), (b_top_up, b_rel_up) = MARCHED_BOUNDS[grid.nx, grid.ny]
    assert top < b_top
    assert rel < b_rel
    assert top_up < b_top_up
    assert rel_up < b_rel_up


def test_direct_is_divergence_free_to_round_off(marched_and_direct):
    _, _, _, direct, upwind = marched_and_direct
    for fv in (direct, upwind):
        assert np.abs(fv.divergence()).max() < 1e-12  # measured 1.3e-15 (cavity), 0 (paper box)
        assert not fv.u[:, [0, -1]].any()
        assert not fv.v[[0, -1], :].any()


def _steady_residual(fv: FaceVelocity, p: np.ndarray, conf: Flow, gamma: float) -> tuple[np.ndarray, ...]:
    """F = N(u, v) - (1/re) laplacian u + grad p on the interior faces, written out here with ghost values
    and N from ProjectionStepper.convection; also nu |laplacian u|, the scale of F's terms."""
    g, w, nu = fv.grid, _walls(conf), 1.0 / conf.re
    stepper = flow.ProjectionStepper(g, conf.re, w, 1.0)
    stepper.gamma = lambda u, v: gamma  # the steady equations have no dt: fix the upwinding weight
    n_u, n_v = stepper.convection(fv.u, fv.v)
    ue = np.vstack([2.0 * w.u_south - fv.u[:1], fv.u, 2.0 * w.u_north - fv.u[-1:]])
    ve = np.hstack([2.0 * w.v_west - fv.v[:, :1], fv.v, 2.0 * w.v_east - fv.v[:, -1:]])
    lap_u = np.diff(fv.u, 2, axis=1) / g.hx**2 + np.diff(ue, 2, axis=0)[:, 1:-1] / g.hy**2
    lap_v = np.diff(ve, 2, axis=1)[1:-1] / g.hx**2 + np.diff(fv.v, 2, axis=0) / g.hy**2
    f_u = n_u - nu * lap_u + np.diff(p, axis=1) / g.hx
    f_v = n_v - nu * lap_v + np.diff(p, axis=0) / g.hy
    return f_u, f_v, nu * max(np.abs(lap_u).max(), np.abs(lap_v).max())


def test_direct_solves_the_discrete_steady_equations(marched_and_direct):
    grid, conf, marched, direct, upwind = marched_and_direct
    gamma_marched = _stepper_gamma(grid, conf, marched)
    for fv, gamma in ((direct, 0.0), (upwind, gamma_marched)):
        p = steady.SteadySystem(grid, conf.re, _walls(conf), gamma).pressure(fv.u, fv.v)
        f_u, f_v, scale = _steady_residual(fv, p, conf, gamma)
        res = max(np.abs(f_u).max(), np.abs(f_v).max()) / scale
        print(f"{grid.nx}x{grid.ny}, gamma {gamma:.2f}: max |F| / (nu max |laplacian u|) = {res:.1e}")
        assert p[0, 0] == 0.0
        assert res < 1e-10  # measured 8e-13 to 1.8e-12; Newton stops at an estimated error of 1e-10
    # The marched field does not solve them: its steady state has the extra nu dt A grad p term.
    p = steady.SteadySystem(grid, conf.re, _walls(conf), gamma_marched).pressure(marched.u, marched.v)
    f_u, f_v, scale = _steady_residual(marched, p, conf, gamma_marched)
    res = max(np.abs(f_u).max(), np.abs(f_v).max()) / scale
    print(f"{grid.nx}x{grid.ny}, marched: max |F| / (nu max |laplacian u|) = {res:.1e}")
    assert res > 1e-3


def test_marched_tends_to_the_direct_solution_as_dt_shrinks():
    """The projection method's steady state is that of the steady equations up to O(dt): halving dt (via cfl;
    the upwinding weight gamma ~ dt shrinks with it) about halves its difference from the centred direct field.

    16x16 cavity at re = 20, where the CFL bound sets dt. Measured max differences 0.0490, 0.0272, 0.0143 at
    cfl 0.5, 0.25, 0.125 (ratios 1.80, 1.90: first order, the O(dt^2) part fading).
    """
    conf = Flow(kind="navier-stokes", re=20.0, u_north=1.0, steady_tol=1e-7)
    direct = flow.solve_direct(SMALL, conf)
    tops = [_differences(flow.solve_steady(SMALL, conf, cfl=cfl), direct)[0] for cfl in (0.25, 0.125)]
    print(f"16x16 cavity, re 20: max |marched - direct| = {tops[0]:.4f} (cfl 0.25), {tops[1]:.4f} (cfl 0.125)")
    assert 1.75 < tops[0] / tops[1] < 2.1
    assert tops[1] < 0.02


def test_steady_fluxes_are_the_steppers(rng):
    """SteadySystem's momentum is ProjectionStepper's convection plus viscosity, and its Jacobian (assembled
    and as products) is the derivative of that, on random fields with walls moving every way and hx != hy."""
    grid, walls = Grid(0.0, 2.0, 0.0, 1.5, 12, 9), flow.Walls(0.7, -0.3, 0.4, -1.1)
    stepper = flow.ProjectionStepper(grid, 10.0, walls, 0.01)
    u, v = rng.standard_normal((grid.ny, grid.nx + 1)), rng.standard_normal((grid.ny + 1, grid.nx))
    u[:, [0, -1]] = v[[0, -1], :] = 0.0
    system = steady.SteadySystem(grid, 10.0, walls, stepper.gamma(u, v))
    x = system.interior(u, v)
    n_u, n_v = stepper.convection(u, v)
    viscous = system.nu * (system.a @ x - system.b)
    assert np.abs(system.momentum(x) - viscous - np.r_[n_u.ravel(), n_v.ravel()]).max() < 1e-12
    w, eps = rng.standard_normal(x.size), 1e-6
    jvp = system.momentum_jvp(x, w)
    assert np.abs(system.momentum_jacobian(x) @ w - jvp).max() < 1e-12
    fd = (system.momentum(x + eps * w) - system.momentum(x - eps * w)) / (2.0 * eps)
    assert np.abs(fd - jvp).max() < 1e-6


def test_paper_box_lid_driven_solves(tmp_path, monkeypatch):
    """The paper's box, 240x160, re = 5, only the north wall moving (u_north = 1; the flow of paper-lid.toml):
    one clockwise vortex under the lid. Cold cache, through steady_state as make_flow calls it."""
    monkeypatch.setenv("PLUME_CACHE_DIR", str(tmp_path))
    grid = Grid(-5.0, 25.0, -5.0, 15.0, 240, 160)
    conf = Flow(kind="navier-stokes", re=5.0, u_north=1.0)
    t = time.perf_counter()
    fv = flow.steady_state(grid, conf)
    seconds = time.perf_counter() - t
    uc, vc = fv.at_centers()
    print(f"paper box, lid only: {seconds:.1f} s, max speed {np.hypot(uc, vc).max():.3f}")
    assert np.abs(fv.divergence()).max() < 1e-12
    assert np.hypot(uc, vc).max() < 1.0
    assert fv.u[-1, grid.nx // 4: -grid.nx // 4].min() > 0.5  # dragged along under the lid ...
    assert fv.u[: grid.ny // 2].max() < 0.1  # ... returning slowly below
    assert len(list(tmp_path.iterdir())) == 1
