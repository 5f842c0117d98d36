"""The paper's method as a controller (`services.agent.paper`): one step against hand-derived formulas, the switch,
the off-plume modes, and closed loops on analytic fields (`analytic.simulate`: the Robot harness, messages of
step k-1 delivered at step k, the world integrating (2)).

Each closed-loop test states the spec bound (what the paper's claim needs) and a regression bound near what is
measured here (at most twice it), with the measured figure in its docstring.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.messages import NeighbourMsg, Sensors, Vec2
from schemas.scenario import Control, Robots
from services.agent.controller import load
from services.agent.robot import Robot

try:  # tests/agent as a package (tests/__init__.py present) or as a rootdir-less folder
    from tests.agent import analytic
except ImportError:
    import analytic

C0, K, DT = 0.1, 0.5, 0.01


@pytest.fixture(autouse=True)
def _raise_on_fp_errors():
    with np.errstate(all="raise"):
        yield


def _ctl(**kw) -> Control:
    base = {"c0": C0, "k4": 3.0, "k5": 5.0, "k6": 5.0, "k7": 20.0, "l_dis": 2.0, "t_switch": 3.0}
    return Control(**(base | kw))


def _robot(i, ids, controller="paper", **kw):
    spec = load(controller)
    r = Robot(i, spec, spec.make(i, Robots(count=max(ids), control=_ctl(**kw)), K, DT))
    r.set_topology(ids, 0)
    return r


def _sensors(i, step, x=(1.0, 2.0), grad_c=(-0.1, 0.05), c=0.12, theta=0.3, laplacian_c=0.01, v=(0.5, 0.2)):
    return Sensors(step=step, t=step * DT, id=i, x=Vec2(*x), theta=theta, c=c, grad_c=Vec2(*grad_c),
                   laplacian_c=laplacian_c, v=Vec2(*v))


def _msg(sender, receiver, step, x_hat=(0.0, 0.0), a_grad_c=(0.0, 1.0)):
    return NeighbourMsg(step=step, t=step * DT, sender=sender, receiver=receiver, kind="plume.PaperPayload",
                        payload={"x_hat": {"x": x_hat[0], "y": x_hat[1]}, "a_grad_c": {"x": a_grad_c[0],
                                                                                     "y": a_grad_c[1]}})


def _xy(v):
    return (v["x"], v["y"])


def test_first_step_of_a_single_robot_by_hand():
    """Step 0 of (15)-(16) with x_hat = x_r, worked out here from the printed formulas with the derived sign:
    innov = c - c0, k3 = k2 / (|innov| |g|) (Remark 3, under the cap), x_hat' = (v.g - k lap) g / |g|^2
    + v_d A g / |g| - k3 innov g, u = x_hat' (k6 (x_hat - x_r) = 0); tau = R(theta)^T u."""
    r = _robot(1, [1], k4=2.0)
    s = _sensors(1, 0)
    cmd, out = r.step(s, {})
    gx, gy, c, lap, vx, vy, theta = -0.1, 0.05, 0.12, 0.01, 0.5, 0.2, 0.3
    g2 = gx * gx + gy * gy
    innov = c - C0
    k3 = 1.0 / (abs(innov) * math.sqrt(g2))
    assert k3 < 1.0 / (DT * g2)  # under the deadbeat cap here
    normal = (vx * gx + vy * gy - K * lap) / g2
    ux = normal * gx + 2.0 * (-gy) / math.sqrt(g2) - k3 * innov * gx
    uy = normal * gy + 2.0 * gx / math.sqrt(g2) - k3 * innov * gy
    tel = cmd.telemetry
    assert out == []
    assert (tel["mode"], tel["k4"], tel["switched"], tel["saturated"]) == ("track", 2.0, False, False)
    assert _xy(tel["x_hat"]) == pytest.approx((1.0 + DT * ux, 2.0 + DT * uy), rel=1e-14)
    ct, st = math.cos(theta), math.sin(theta)
    assert (cmd.tau.x, cmd.tau.y) == pytest.approx((ct * ux + st * uy, -st * ux + ct * uy), rel=1e-12)
    assert cmd.r == pytest.approx(4.0 * (math.atan2(uy, ux) - theta), rel=1e-12)


def test_payloads_carry_the_new_estimate_and_tangent():
    ids = [1, 2, 3]
    r = _robot(2, ids)
    s = _sensors(2, 0)
    cmd, out = r.step(s, {})
    assert cmd.telemetry["k4"] == 0.0  # a follower has no messages at step 0
    assert [(m.receiver, m.sender, m.step, m.kind) for m in out] == [(1, 2, 0, "plume.PaperPayload"),
                                                                     (3, 2, 0, "plume.PaperPayload")]
    assert all(m.payload == {"x_hat": cmd.telemetry["x_hat"]} for m in out)  # A grad c only for printed (19c)
    printed = _robot(2, ids, follower="printed").step(s, {})[1]
    assert all(_xy(m.payload["a_grad_c"]) == (-0.05, -0.1) for m in printed)
    assert _robot(1, ids).step(_sensors(1, 0), {})[0].telemetry["k4"] == 3.0
    c_last, out_last = _robot(3, ids).step(_sensors(3, 0), {})
    assert c_last.telemetry["k4"] == -3.0 and [m.receiver for m in out_last] == [2, 1]


def test_boundary_switch_latches():
    a = _robot(1, [1, 5], t_switch=0.02, l_dis=1.0)
    near, far = _msg(5, 1, 0, x_hat=(1.5, 2.0)), (30.0, 2.0)
    assert a.step(_sensors(1, 0), {})[0].telemetry["k4"] == 3.0
    cmd1, _ = a.step(_sensors(1, 1), {5: near})  # t = 0.01 < t_switch: still patrolling
    assert (cmd1.telemetry["k4"], cmd1.telemetry["switched"]) == (3.0, False)
    cmd2, _ = a.step(_sensors(1, 2), {5: _msg(5, 1, 1, x_hat=_xy(cmd1.telemetry["x_hat"]))})
    assert cmd2.telemetry["switched"] and cmd2.telemetry["k4"] == 0.0  # partner at its own estimate: (18) = 0
    cmd3, _ = a.step(_sensors(1, 3), {5: _msg(5, 1, 2, x_hat=far)})
    assert cmd3.telemetry["switched"]
    assert abs(cmd3.telemetry["k4"]) == pytest.approx(20.0 * math.dist(_xy(cmd2.telemetry["x_hat"]), far))


def test_a_neighbour_running_another_controller_counts_as_silent():
    r = _robot(2, [1, 2, 3])
    r.step(_sensors(2, 0), {})
    other = NeighbourMsg(step=0, t=0.0, sender=3, receiver=2, kind="ZigZagPayload", payload={"c": 0.1})
    cmd, _ = r.step(_sensors(2, 1), {1: _msg(1, 2, 0), 3: other})
    assert cmd.telemetry["k4"] == 0.0


def test_off_plume_hold_and_climb_never_nan():
    for grad, mode, speed in [((0.0, 0.0), "hold", 0.0), ((5e-324, 0.0), "climb", 0.8),
                              ((2e-4, -1e-4), "climb", 0.8), ((math.nan, 0.0), "hold", 0.0)]:
        r = _robot(1, [1, 2], climb_speed=0.8)
        s = _sensors(1, 0, grad_c=grad, c=0.0, laplacian_c=0.0)
        if not math.isfinite(grad[0]):  # a non-finite reading cannot cross the wire: build it directly
            s = Sensors(step=0, t=0.0, id=1, x=Vec2(1.0, 2.0), theta=0.3, c=0.0, grad_c=Vec2(*grad),
                        laplacian_c=0.0, v=Vec2(0.5, 0.2))
        cmd, out = r.step(s, {})
        t = cmd.telemetry
        assert t["mode"] == mode
        assert math.hypot(cmd.tau.x, cmd.tau.y) == pytest.approx(speed)
        ct, st = math.cos(s.theta), math.sin(s.theta)  # the world-frame velocity R(theta) tau
        u = (ct * cmd.tau.x - st * cmd.tau.y, st * cmd.tau.x + ct * cmd.tau.y)
        assert _xy(t["x_hat"]) == pytest.approx((1.0 + DT * u[0], 2.0 + DT * u[1]))  # x_hat follows the robot
        assert all(math.isfinite(v) for v in _xy(out[0].payload["x_hat"]))


def test_printed_controller_forces_every_printed_form():
    """paper-printed ignores the scenario's switches: the printed sign, (18), (19c), fixed k3, no cap."""
    spec = load("paper-printed")
    c = spec.make(1, Robots(count=1, control=_ctl()), K, DT).control
    assert (c.advection, c.boundary, c.follower, c.adaptive_k3, c.k3_cap) == ("printed", "printed", "printed",
                                                                             False, False)


# -- single robot, closed loop ----------------------------------------------------------------------------


def _puff_single(steps=800, theta0=0.0, offset=0.5, **kw):
    f = analytic.Puff(k=K)
    x0 = f.centre(0.0) + np.array([f.front_radius(C0, 0.0) + offset, 0.0])
    return analytic.simulate(f, _ctl(**kw), dt=DT, k=K, x0=x0[None], theta0=[theta0], steps=steps)


def _rms_front_error(run, after=3.0):
    m = run.t >= after
    return float(np.sqrt(np.mean(((run.c[m] - C0) / C0) ** 2)))


def test_single_robot_tracks_the_puff_front_with_remark3():
    """Puff in uniform flow (0.5, 0.2), k = 0.5, patrol 3 m/s, started 0.5 m outside the front.

    Measured RMS |c - c0| / c0 after t = 3 s: adaptive k3 (k2 = 1) 4.4e-5; fixed k3 = 5: 0.43 started
    0.5 m off (time constant 1 / (k3 |grad c|^2) ~ 11 s), 0.042 started on the front.
    Spec: Remark 3 tracks (below 1e-3); regression: below twice what is measured.
    """
    adaptive = _rms_front_error(_puff_single())
    assert adaptive < 1e-3 and adaptive < 2 * 4.4e-5
    assert _rms_front_error(_puff_single(adaptive_k3=False, k3=5.0)) > 0.2
    assert _rms_front_error(_puff_single(offset=0.0, adaptive_k3=False, k3=5.0)) > 0.02


def test_normal_velocity_matches_a_straight_front():
    """(9) closed loop: after convergence the robot moves normal to the front at its speed v^T n + k lam."""
    f = analytic.StraightFront(n=(0.6, 0.8), v=(0.4, -0.1), lam=1.5, k=K)
    run = analytic.simulate(f, _ctl(k4=1.0), dt=DT, k=K, x0=np.array([[0.5, -1.0]]), steps=400)
    n = np.asarray(f.n)
    normal_speed = np.diff(run.x[:, 0] @ n) / DT
    assert normal_speed[-100:] == pytest.approx(f.speed, rel=1e-9)
    tangential = np.diff(run.x[:, 0] @ np.array([-0.8, 0.6])) / DT
    assert np.abs(tangential[-100:]).min() == pytest.approx(1.0, rel=1e-9)
    assert abs(run.c[-1, 0] / C0 - 1.0) < 1e-9


def test_trajectory_does_not_depend_on_the_heading_law():
    ref = _puff_single(steps=400)
    for k_theta, theta0 in [(0.0, 0.0), (4.0, 2.0), (0.0, -2.5), (40.0, 1.0)]:
        run = _puff_single(steps=400, theta0=theta0, k_theta=k_theta)
        assert np.abs(run.x - ref.x).max() < 1e-12
        assert np.array_equal(run.mode, ref.mode)
    assert np.abs(ref.theta[-1] - ref.theta[0]).max() > 1.0  # the heading law did turn the robot


def test_saturation_bounds_the_command_and_flags_it():
    v_max = 3.03  # the law asks for 3.00-3.07 m/s here: patrol 3 m/s plus the normal correction
    run = _puff_single(steps=300, v_max=v_max)
    free = _puff_single(steps=300)  # the same law without a limit: what it asks for, step by step, until they part
    speed_tau = np.linalg.norm(run.tau[:, 0], axis=1)
    asked = np.linalg.norm(free.tau[:, 0], axis=1)
    flags = run.saturated[:, 0].astype(bool)
    assert np.all(speed_tau <= v_max * (1 + 1e-12))
    assert np.allclose(speed_tau[flags], v_max, rtol=1e-12)  # cut to v_max exactly where flagged
    first = int(np.argmax(flags))
    assert asked[first] > v_max and np.all(asked[:first] <= v_max)  # the first cut is where the law first asks more
    assert 0 < flags.sum() < len(flags)


# -- chains, closed loop --------------------------------------------------------------------------------


def _chain(field, n, law="working", x0=None, steps=1200, **kw):
    """law "printed": (18) and (19c) as printed (the rest of the working method kept)."""
    if x0 is None:
        x0 = analytic.arc(field.center if hasattr(field, "center") else field.centre(0.0),
                          _radius(field), 80.0, 100.0, n)  # first robot at the clockwise end
    if law == "printed":
        kw = {"boundary": "printed", "follower": "printed", **kw}
    with np.errstate(under="ignore"):
        return analytic.simulate(field, _ctl(**kw), dt=DT, k=K, x0=x0, steps=steps)


def _radius(field):
    return field.front_radius(C0) if isinstance(field, analytic.RadialField) else field.front_radius(C0, 0.0)


def _relative_formation_error(x):
    return analytic.formation_error(x) / analytic.mean_spacing(x)


@pytest.fixture(scope="module")
def circle_runs():
    """16 robots on a 20 degree arc of a stationary circular front; boundary robots patrol at +-3 m/s."""
    f = analytic.RadialField(center=(10.0, 5.0), k=K)
    return {law: _chain(f, 16, law) for law in ("working", "printed")}


@pytest.fixture(scope="module")
def puff_run():
    """10 robots on a 20 degree arc of the puff front, which drifts at 0.54 m/s and changes radius."""
    return _chain(analytic.Puff(k=K), 10)


def _switch_step(run, i):
    assert run.switched[:, i].any()
    return int(np.argmax(run.switched[:, i]))


def test_followers_spread_evenly(circle_runs, puff_run):
    """Formation error at t = 12 s: circle 0.020 % of the spacing; puff 3.05 %, held up by the drift.
    Spec: 1 % and 5 %; regression: twice the measured values.

    The followers' law has no feed-forward of the front's own tangential motion: a translating front pushes
    each robot along it at v^T t_i, which the chain balances by uneven gaps of the order |v| / k5.
    """
    circle, puff = circle_runs["working"], puff_run
    assert _relative_formation_error(circle.x[-1]) < min(0.01, 2 * 2.0e-4)
    assert _relative_formation_error(puff.x[-1]) < min(0.05, 2 * 0.0305)
    assert np.all(circle.mode == "track") and np.all(puff.mode == "track")
    for run in (circle, puff):
        assert np.sqrt(np.mean((run.c[-1] - C0) ** 2)) / C0 < 2 * 5.8e-7  # measured 4.5e-11 (circle), 5.8e-7 (puff)


def test_boundary_robots_meet_after_the_switch(circle_runs, puff_run):
    """(18), attracting sign: switched at t = 3.91 s (circle), 4.24 s (puff); 1 s later at most 3.6e-15 m apart.
    Spec: within l_dis / 5 = 0.4 m; regression: 1e-14 m (round-off)."""
    for run in (circle_runs["working"], puff_run):
        k = _switch_step(run, 0)
        assert k == _switch_step(run, -1)  # both see the same pair of estimates
        assert run.t[k] >= 3.0 and np.all(run.switched[k:, [0, -1]])
        gap = np.linalg.norm(run.x[:, 0] - run.x[:, -1], axis=1)
        assert gap[k] <= 2.0 + 0.05
        assert np.all(gap[k + 100:] < 0.2 * 2.0) and gap[k + 100:].max() < 1e-14


def test_printed_18_pushes_the_boundary_robots_apart(circle_runs):
    """Same case, (18) and (19c) as printed: after the switch the pair flies apart, off the front (circle diameter
    8.6 m): measured 15.6 m one second after the switch."""
    run = circle_runs["printed"]
    k = _switch_step(run, 0)
    gap = np.linalg.norm(run.x[:, 0] - run.x[:, -1], axis=1)
    assert gap[k + 100] > 5 * 2.0
    assert (run.mode != "track").any()  # robots driven off the plume, climbing back


@pytest.mark.parametrize("centre", [(0.0, 0.0), (5.0, 5.0), (50.0, 50.0)])
def test_printed_19c_depends_on_the_origin(centre):
    """Fixed boundary robots (k4 = 0) at 0 and 180 degrees, ten followers bunched on 0-40 degrees.

    Formation error after 10 s, relative to the spacing: default 0.58 % wherever the circle is; printed
    (19c) 244 % (never moves: x^T A grad_c = 0 on a circle about the origin) at (0, 0), ~110-135 % and
    robots off the plume at (5, 5) and (50, 50).
    """
    f = analytic.RadialField(center=centre, k=K)
    rho = f.front_radius(C0)
    x0 = np.concatenate([analytic.arc(centre, rho, 0.0, 40.0, 11), analytic.arc(centre, rho, 180.0, 180.0, 1)])
    default = _chain(f, 12, x0=x0, steps=1000, k4=0.0)
    paper = _chain(f, 12, "printed", x0=x0, steps=1000, k4=0.0)
    e0 = _relative_formation_error(x0)
    assert e0 > 2.0
    assert _relative_formation_error(default.x[-1]) < 0.01
    assert _relative_formation_error(default.x[-1]) == pytest.approx(0.0057632, rel=1e-4)  # any centre
    assert _relative_formation_error(paper.x[-1]) > 1.0
    if centre == (0.0, 0.0):
        assert np.abs(paper.x[-1] - x0).max() < 1e-6  # the printed law does not move the followers at all
    else:
        assert (paper.mode != "track").any()
