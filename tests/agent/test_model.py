"""AgentModel: the step contract the bus relies on, and closed loops on analytic fields.

Closed loops use `analytic.simulate`: AgentModel steps, messages of step k-1 delivered at step k, the world
integrating (2) with the body-frame command. Figures quoted in comments are what these cases measure.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from schemas.messages import NeighbourMsg, Sensors
from schemas.scenario import Control
from services.agent import laws
from services.agent.model import AgentModel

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


def _sensors(i, step, x=(1.0, 2.0), grad_c=(-0.1, 0.05), c=0.12, theta=0.3, laplacian_c=0.01, v=(0.5, 0.2)):
    return Sensors(step=step, t=step * DT, id=i, x=x, theta=theta, c=c, grad_c=grad_c,
                   laplacian_c=laplacian_c, v=v)


def _msg(sender, receiver, step, x_hat=(0.0, 0.0), a_grad_c=(0.0, 1.0), boundary=False):
    return NeighbourMsg(step=step, t=step * DT, sender=sender, receiver=receiver, x_hat=x_hat,
                        a_grad_c=a_grad_c, boundary=boundary)


def _agent(i, ids, step=0, **kw):
    a = AgentModel(i, _ctl(**kw), DT, K)
    a.set_topology(ids, step)
    return a


# -- the contract --------------------------------------------------------------------------------------


def test_neighbours_per_role():
    ids = [7, 3, 9, 4, 5]
    assert _agent(7, [7]).neighbours == ()
    assert _agent(7, [7, 3]).neighbours == (3,)
    assert _agent(3, [7, 3]).neighbours == (7,)
    assert _agent(7, ids).neighbours == (3, 5)  # first: chain neighbour and the other boundary robot
    assert _agent(5, ids).neighbours == (4, 7)
    assert _agent(9, ids).neighbours == (3, 4)
    assert [_agent(i, ids).role_at(0) for i in ids] == ["first", "follower", "follower", "follower", "last"]
    for i in ids:  # symmetric: whoever i sends to sends to i
        assert all(i in _agent(j, ids).neighbours for j in _agent(i, ids).neighbours)


def test_first_step_single_robot_command_and_estimate():
    a = _agent(0, [0], k4=2.0)
    s = _sensors(0, 0)
    cmd, out = a.step(s, {})
    x_r, g = np.array(s.x), np.array(s.grad_c)
    innov = laws.innovation(x_r, s.c, g, x_r, C0)  # x_hat starts at x_r
    k3 = laws.k3_adaptive(innov, g, 1.0, DT)
    x_hat_dot, u = laws.track(x_r, s.c, g, s.laplacian_c, np.array(s.v), x_r, 2.0, K, C0, k3, 5.0)
    assert out == []
    assert (cmd.step, cmd.id, cmd.mode, cmd.k4, cmd.switched, cmd.saturated) == (0, 0, "track", 2.0, False, False)
    assert cmd.u == tuple(u)
    assert cmd.x_hat == tuple(x_r + DT * x_hat_dot)  # x_hat_{k+1}, explicit Euler
    assert np.allclose(laws.rotation(s.theta) @ cmd.tau, u, atol=1e-15)
    assert cmd.r == laws.heading_rate(u, s.theta, 4.0)
    cmd1, _ = a.step(_sensors(0, 1), {})
    assert a.x_hat == cmd1.x_hat


def test_messages_carry_the_new_estimate_and_tangent():
    ids = [0, 1, 2]
    a = _agent(1, ids)
    s = _sensors(1, 0)
    cmd, out = a.step(s, {})
    assert cmd.k4 == 0.0  # a follower has no messages at step 0
    assert [(m.receiver, m.sender, m.step, m.boundary) for m in out] == [(0, 1, 0, False), (2, 1, 0, False)]
    assert all(m.x_hat == cmd.x_hat and m.a_grad_c == tuple(laws.A @ np.array(s.grad_c)) for m in out)
    first, last = _agent(0, ids), _agent(2, ids)
    assert first.step(_sensors(0, 0), {})[0].k4 == 3.0
    c_last, out_last = last.step(_sensors(2, 0), {})
    assert c_last.k4 == -3.0
    assert [m.receiver for m in out_last] == [1, 0]
    assert all(m.boundary for m in out_last)


def test_step_rejects_what_the_bus_must_never_deliver():
    ids = [0, 1, 2]
    a = _agent(1, ids)
    a.step(_sensors(1, 0), {})
    assert a.expects(1) == {0, 2}
    with pytest.raises(ValueError, match="no message from"):
        a.step(_sensors(1, 1), {0: _msg(0, 1, 0)})
    with pytest.raises(ValueError, match="step 1 from 2"):
        a.step(_sensors(1, 1), {0: _msg(0, 1, 0), 2: _msg(2, 1, 1)})
    with pytest.raises(ValueError, match="to 0"):
        a.step(_sensors(1, 1), {0: _msg(0, 1, 0), 2: _msg(2, 0, 0)})
    with pytest.raises(ValueError, match="sensors of robot"):
        a.step(_sensors(2, 1), {})
    with pytest.raises(ValueError, match="after step 0"):
        a.step(_sensors(1, 2), {0: _msg(0, 1, 1), 2: _msg(2, 1, 1)})
    with pytest.raises(ValueError, match="no topology"):
        AgentModel(1, _ctl(), DT, K).step(_sensors(1, 0), {})
    cmd, _ = a.step(_sensors(1, 1), {0: _msg(0, 1, 0), 2: _msg(2, 1, 0), 9: _msg(9, 1, 0)})  # extras ignored
    assert cmd.step == 1


def test_inbox_order_does_not_change_the_result():
    ids = [0, 1, 2]
    msgs = {0: _msg(0, 1, 4, x_hat=(0.5, 2.5)), 2: _msg(2, 1, 4, x_hat=(1.7, 1.4))}
    outs = []
    for order in ([0, 2], [2, 0]):
        a = _agent(1, ids)
        outs.append(a.step(_sensors(1, 5), {j: msgs[j] for j in order}))
    assert outs[0] == outs[1]
    assert outs[0][0].k4 != 0.0


def test_chain_heals_after_a_loss():
    """Robot 2 of [0, 1, 2, 3] is lost at step 3: at that step 1 and 3 hear only old neighbours."""
    ids = [0, 1, 2, 3]
    agents = {i: _agent(i, ids) for i in ids}
    out: list[NeighbourMsg] = []
    for step in range(6):
        if step == 3:
            del agents[2]
            for a in agents.values():
                a.set_topology([0, 1, 3], 3)
            assert agents[1].expects(3) == {0} and agents[3].expects(3) == {0}
            assert agents[0].expects(3) == {1, 3} and agents[3].role_at(3) == "last"
        inbox = {i: {m.sender: m for m in out if m.receiver == i and m.sender in agents} for i in agents}
        out = []
        for i, a in agents.items():
            _, msgs = a.step(_sensors(i, step, x=(float(i), 0.0)), inbox[i])
            out += msgs
        assert agents[1].expects(step + 1) == set(agents[1].neighbours)
    assert agents[1].neighbours == (0, 3)
    agents[1].set_topology([0, 1, 3], 0)  # the chain in force, repeated late: no-op
    assert agents[1].expects(6) == {0, 3}
    with pytest.raises(ValueError, match="has computed"):
        agents[1].set_topology([1, 0, 3], 5)


def test_topology_set_ahead_of_time_waits_for_its_step():
    a = _agent(1, [0, 1, 2])
    a.step(_sensors(1, 0), {})
    a.set_topology([1, 2], 2)  # robot 0 lost; robot 1 becomes the first boundary robot from step 2
    assert a.neighbours == (2,) and a.neighbours_at(1) == (0, 2)
    _, out1 = a.step(_sensors(1, 1), {0: _msg(0, 1, 0), 2: _msg(2, 1, 0)})
    assert [m.receiver for m in out1] == [0, 2] and not out1[0].boundary
    assert a.expects(2) == {2}
    cmd2, out2 = a.step(_sensors(1, 2), {2: _msg(2, 1, 1, x_hat=(9.0, 9.0))})
    assert [m.receiver for m in out2] == [2] and out2[0].boundary
    assert (cmd2.k4, cmd2.switched) == (3.0, False)


def test_boundary_switch_latches():
    ids = [0, 5]
    a = _agent(0, ids, t_switch=0.02, l_dis=1.0)
    near, far = _msg(5, 0, 0, x_hat=(1.5, 2.0)), (30.0, 2.0)
    assert a.step(_sensors(0, 0), {})[0].k4 == 3.0
    cmd1, _ = a.step(_sensors(0, 1), {5: near})  # t = 0.01 < t_switch: still patrolling
    assert (cmd1.k4, cmd1.switched) == (3.0, False)
    cmd2, _ = a.step(_sensors(0, 2), {5: _msg(5, 0, 1, x_hat=cmd1.x_hat)})
    assert cmd2.switched and cmd2.k4 == 0.0  # switched, partner at its own estimate: (18) gives 0
    cmd3, _ = a.step(_sensors(0, 3), {5: _msg(5, 0, 2, x_hat=far)})
    assert cmd3.switched and abs(cmd3.k4) == pytest.approx(20.0 * math.dist(cmd2.x_hat, far))


def test_off_plume_hold_and_climb_never_nan():
    ctl = _ctl(climb_speed=0.8)
    for grad, mode, speed in [((0.0, 0.0), "hold", 0.0), ((5e-324, 0.0), "climb", 0.8),
                              ((2e-4, -1e-4), "climb", 0.8), ((math.nan, 0.0), "hold", 0.0)]:
        a = AgentModel(0, ctl, DT, K)
        a.set_topology([0, 1], 0)
        cmd, out = a.step(_sensors(0, 0, grad_c=grad, c=0.0, laplacian_c=0.0), {})
        values = [*cmd.tau, *cmd.u, *cmd.x_hat, cmd.r, cmd.k4, *out[0].x_hat, *out[0].a_grad_c]
        assert cmd.mode == mode
        assert all(math.isfinite(x) for x in values)
        assert math.hypot(*cmd.tau) == pytest.approx(speed)
        assert np.allclose(cmd.x_hat, np.array((1.0, 2.0)) + DT * np.array(cmd.u))  # x_hat follows the robot
    a = AgentModel(0, ctl, DT, K)
    a.set_topology([0], 0)
    cmd, _ = a.step(_sensors(0, 0, x=(math.nan, 1.0), theta=math.inf), {})
    assert cmd.mode == "hold" and all(math.isfinite(x) for x in (*cmd.tau, cmd.r, *cmd.x_hat))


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

    Measured RMS |c - c0| / c0 after t = 3 s: adaptive k3 (k2 = 1) 4e-5; fixed k3 = 5: 0.43 started
    0.5 m off (time constant 1 / (k3 |grad c|^2) ~ 11 s), 0.044 started on the front.
    """
    adaptive = _rms_front_error(_puff_single())
    assert adaptive < 1e-3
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
    speed_u = np.linalg.norm(run.u[:, 0], axis=1)
    speed_tau = np.linalg.norm(run.tau[:, 0], axis=1)
    assert np.all(speed_tau <= v_max * (1 + 1e-12))
    assert np.array_equal(run.saturated[:, 0], speed_u > v_max)
    assert 0 < run.saturated.sum() < len(run.saturated)


# -- chains, closed loop --------------------------------------------------------------------------------


def _chain(field, n, law="default", x0=None, steps=1200, **kw):
    if x0 is None:
        x0 = analytic.arc(field.center if hasattr(field, "center") else field.centre(0.0),
                          _radius(field), 80.0, 100.0, n)  # first robot at the clockwise end
    with np.errstate(under="ignore"):
        return analytic.simulate(field, _ctl(law=law, **kw), dt=DT, k=K, x0=x0, steps=steps)


def _radius(field):
    return field.front_radius(C0) if isinstance(field, analytic.RadialField) else field.front_radius(C0, 0.0)


def _relative_formation_error(x):
    return analytic.formation_error(x) / analytic.mean_spacing(x)


@pytest.fixture(scope="module")
def circle_runs():
    """16 robots on a 20 degree arc of a stationary circular front; boundary robots patrol at +-3 m/s."""
    f = analytic.RadialField(center=(10.0, 5.0), k=K)
    return {law: _chain(f, 16, law) for law in ("default", "paper")}


@pytest.fixture(scope="module")
def puff_run():
    """10 robots on a 20 degree arc of the puff front, which drifts at 0.54 m/s and changes radius."""
    return _chain(analytic.Puff(k=K), 10)


def _switch_step(run, i):
    assert run.switched[:, i].any()
    return int(np.argmax(run.switched[:, i]))


def test_followers_spread_evenly(circle_runs, puff_run):
    """Formation error at t = 12 s: circle 0.03 % of the spacing; puff 3.8 %, held up by the drift.

    The followers' law has no feed-forward of the front's own tangential motion: a translating front pushes
    each robot along it at v^T t_i, which the chain balances by uneven gaps of the order |v| / k5.
    """
    circle, puff = circle_runs["default"], puff_run
    assert _relative_formation_error(circle.x[-1]) < 0.01
    assert _relative_formation_error(puff.x[-1]) < 0.05
    assert np.all(circle.mode == "track") and np.all(puff.mode == "track")
    for run in (circle, puff):
        assert np.sqrt(np.mean((run.c[-1] - C0) ** 2)) / C0 < 1e-5  # the paper's tracking error at the end


def test_boundary_robots_meet_after_the_switch(circle_runs, puff_run):
    """(18), default sign: switched at t = 3.91 s (circle), 4.24 s (puff); 1 s later apart by < 1e-14 m."""
    for run in (circle_runs["default"], puff_run):
        k = _switch_step(run, 0)
        assert k == _switch_step(run, -1)  # both see the same pair of estimates
        assert run.t[k] >= 3.0 and np.all(run.switched[k:, [0, -1]])
        gap = np.linalg.norm(run.x[:, 0] - run.x[:, -1], axis=1)
        assert gap[k] <= 2.0 + 0.05
        assert np.all(gap[k + 100:] < 0.2 * 2.0)


def test_printed_18_pushes_the_boundary_robots_apart(circle_runs):
    """Same case, law "paper": after the switch the pair flies apart, off the front (circle diameter 8.6 m)."""
    run = circle_runs["paper"]
    k = _switch_step(run, 0)
    gap = np.linalg.norm(run.x[:, 0] - run.x[:, -1], axis=1)
    assert gap[k + 100] > 5 * 2.0  # measured 15.6 m one second after the switch; default: 4e-15 m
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
    paper = _chain(f, 12, "paper", x0=x0, steps=1000, k4=0.0)
    e0 = _relative_formation_error(x0)
    assert e0 > 2.0
    assert _relative_formation_error(default.x[-1]) < 0.01
    assert _relative_formation_error(default.x[-1]) == pytest.approx(0.0057632, rel=1e-4)  # any centre
    assert _relative_formation_error(paper.x[-1]) > 1.0
    if centre == (0.0, 0.0):
        assert np.abs(paper.x[-1] - x0).max() < 1e-6  # the printed law does not move the followers at all
    else:
        assert (paper.mode != "track").any()
