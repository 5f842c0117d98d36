"""The Navier-Stokes flow against published and analytic answers, and its on-disk cache.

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
from scipy.interpolate import RegularGridInterpolator
from scipy.special import erfc

from schemas.scenario import Domain, Flow, Scenario, load
from services.environment import flow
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
GHIA_TOL = 0.03  # absolute, in units of the lid speed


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
    solve = flow.solve_steady
    monkeypatch.setattr(flow, "solve_steady", lambda *a, **k: calls.append(1) or solve(*a, **k))
    first = flow.steady_state(SMALL, SMALL_FLOW)
    second = flow.steady_state(SMALL, SMALL_FLOW)
    assert len(calls) == 1
    assert first.u.tobytes() == second.u.tobytes()
    assert first.v.tobytes() == second.v.tobytes()
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == [f"ns-steady-{flow.cache_key(SMALL, SMALL_FLOW)}.npz"]  # no temporary file left


def test_cache_replaces_a_corrupt_file(tmp_path, monkeypatch):
    monkeypatch.setenv("PLUME_CACHE_DIR", str(tmp_path))
    path = tmp_path / f"ns-steady-{flow.cache_key(SMALL, SMALL_FLOW)}.npz"
    path.write_bytes(b"half a file")
    fv = flow.steady_state(SMALL, SMALL_FLOW)
    with np.load(path) as z:
        assert np.array_equal(z["u"], fv.u)


def test_cache_key_and_directory(tmp_path, monkeypatch):
    key = flow.cache_key(SMALL, SMALL_FLOW)
    assert key == flow.cache_key(Grid(0.0, 1.0, 0.0, 1.0, 16, 16), Flow(kind="navier-stokes", u_north=1.0))
    assert key != flow.cache_key(SMALL, msgspec.structs.replace(SMALL_FLOW, re=100.0 + 1e-12))
    assert key != flow.cache_key(Grid(0.0, 1.0, 0.0, 1.0, 16, 17), SMALL_FLOW)
    monkeypatch.delenv("PLUME_CACHE_DIR", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert flow.cache_dir() == tmp_path / ".cache" / "plume-cosim"


def test_no_steady_state_by_max_time_raises(tmp_path, monkeypatch):
    monkeypatch.setenv("PLUME_CACHE_DIR", str(tmp_path))
    with pytest.raises(flow.SteadyStateError, match=r"flow\.max_time = 0\.5"):
        flow.steady_state(SMALL, msgspec.structs.replace(SMALL_FLOW, max_time=0.5))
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
