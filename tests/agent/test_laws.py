"""The laws of services.agent.laws against analytic fields with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.agent import laws

try:  # tests/agent as a package (tests/__init__.py present) or as a rootdir-less folder
    from tests.agent import analytic
except ImportError:
    import analytic

C0 = 0.1
K = 0.5


@pytest.fixture(autouse=True)
def _raise_on_fp_errors():
    with np.errstate(all="raise"):
        yield


def _at(field, x, t=0.0):
    c, g, lap, v = field.sample(np.atleast_2d(x), t)
    return float(c[0]), g[0], float(lap[0]), v[0]


def test_a_rotates_the_gradient_onto_the_unit_tangent():
    g = np.array([0.3, -0.4])
    t = laws.tangent(g)
    assert np.array_equal(laws.A, [[0.0, -1.0], [1.0, 0.0]])
    assert math.isclose(np.linalg.norm(t), 1.0, rel_tol=1e-15)
    assert abs(np.dot(t, g)) < 1e-16


def test_robot_on_a_stationary_circular_front_stays():
    """v_d = 0 on the fixed front of a stationary field: the observer drift and u vanish (9), (15), (16)."""
    field = analytic.RadialField(center=(3.0, -2.0), k=K)
    rho = field.front_radius(C0)
    for phi in np.linspace(0.0, 2.0 * math.pi, 7):
        x_r = np.array(field.center) + rho * np.array([math.cos(phi), math.sin(phi)])
        c, g, lap, v = _at(field, x_r)
        x_hat_dot, u = laws.track(x_r, c, g, lap, v, x_r.copy(), 0.0, K, C0, 5.0, 5.0)
        assert np.linalg.norm(x_hat_dot) < 1e-12
        assert np.linalg.norm(u) < 1e-12
        # the sign of the advection term as (7) prints it makes the fixed front drift at 2 k lap(c) / |grad c|
        drift = laws.front_velocity(g, lap, v, 0.0, K, advection="printed")
        assert math.isclose(np.linalg.norm(drift), 2 * K * abs(lap) / np.linalg.norm(g), rel_tol=1e-12)


@pytest.mark.parametrize(("n", "v", "lam"), [((1.0, 0.0), (0.0, 0.0), 1.0), ((0.6, 0.8), (0.7, -0.3), 2.0),
                                             ((0.0, -1.0), (-0.4, 1.5), 0.5)])
def test_front_velocity_matches_a_moving_straight_front(n, v, lam):
    """(9): normal speed = v^T n + k lam of the exact solution; tangential speed = v_d."""
    field = analytic.StraightFront(n=n, v=v, lam=lam, k=K, offset=1.0)
    x = np.array([0.3, -0.2])
    _, g, lap, vv = _at(field, x, t=0.7)
    n_hat = -g / np.linalg.norm(g)  # the front moves towards lower c, along +n here
    x_dot = laws.front_velocity(g, lap, vv, 1.25, K)
    assert math.isclose(np.dot(x_dot, n_hat), field.speed, rel_tol=1e-12, abs_tol=1e-14)
    assert math.isclose(np.dot(x_dot, laws.tangent(g)), 1.25, rel_tol=1e-12)
    printed = laws.front_velocity(g, lap, vv, 1.25, K, advection="printed")
    assert math.isclose(np.dot(printed, n_hat), field.speed - 2 * float(np.dot(v, n)), abs_tol=1e-12)


def test_remark3_gain_far_from_and_on_the_front():
    g, dt, k2 = np.array([0.1, 0.05]), 0.01, 1.0
    cap = 1.0 / (dt * (g @ g))
    far = 0.2
    assert math.isclose(laws.k3_adaptive(far, g, k2, dt), k2 / (far * np.linalg.norm(g)), rel_tol=1e-15)
    assert laws.k3_adaptive(0.0, g, k2, dt) == cap  # innov = 0: no division, the deadbeat cap
    assert laws.k3_adaptive(1e-6, g, k2, dt) == cap
    # the correction -k3 innov grad_c has length k2 until the cap takes over
    assert math.isclose(laws.k3_adaptive(far, g, k2, dt) * far * np.linalg.norm(g), k2, rel_tol=1e-15)


def test_capped_gain_is_deadbeat_on_a_linear_field():
    """c linear, no flow or diffusion: one explicit step of (15) with the cap lands x_hat on c = c0."""
    g, c_r, x_r, dt = np.array([0.02, -0.01]), 0.1001, np.array([1.0, 2.0]), 0.01
    x_hat = x_r.copy()
    innov = laws.innovation(x_r, c_r, g, x_hat, C0)
    k3 = laws.k3_adaptive(innov, g, 1.0, dt)
    assert k3 == laws.k3_limit(g, dt)
    x_hat_next = x_hat + dt * np.asarray(laws.observer(x_r, c_r, g, 0.0, np.zeros(2), x_hat, 0.0, K, C0, k3))
    assert abs(laws.innovation(x_r, c_r, g, x_hat_next, C0)) < 1e-17


def test_printed_18_repels_and_default_attracts():
    g = np.array([-1.0, 0.0])  # tangent A g = (0, -1)
    t = np.asarray(laws.tangent(g))
    x_other = np.array([0.0, 0.0])
    x_i = x_other + 0.5 * t  # robot i is ahead of its partner along t
    paper = laws.k4_boundary(x_i, x_other, g, 20.0, "printed")
    default = laws.k4_boundary(x_i, x_other, g, 20.0)
    assert paper == pytest.approx(10.0)  # moves on along +t: away from the partner
    assert default == pytest.approx(-10.0)  # back towards it
    assert laws.k4_boundary(x_other, x_other, g, 20.0) == 0.0


def test_printed_19c_equals_default_on_a_straight_front_only():
    k5 = 5.0
    g = np.array([0.0, -0.3])  # straight front: the same gradient at every robot
    a = np.asarray(laws.A) @ g
    xs = [np.array([0.0, 1.0]), np.array([1.5, 1.0]), np.array([2.0, 1.0])]  # on the front, unevenly
    for shift in (np.zeros(2), np.array([50.0, 50.0])):
        p, i, q = (x + shift for x in xs)
        paper = laws.k4_follower(p, a, i, g, q, a, k5, "printed")
        default = laws.k4_follower(p, a, i, g, q, a, k5)
        assert paper == pytest.approx(default, rel=1e-12, abs=1e-12)
        assert default == pytest.approx(k5 * np.dot((p - i) + (q - i), laws.tangent(g)))
    # on a circle the printed law sees the origin: shift the three robots and it changes, the default does not
    field = analytic.RadialField(center=(0.0, 0.0))
    rho = field.front_radius(C0)
    pts = analytic.arc((0.0, 0.0), rho, 10.0, 50.0, 3) + np.array([[0.0, 0.0], [0.3, 0.0], [0.0, 0.0]])
    got = {}
    for shift in ((0.0, 0.0), (50.0, 50.0)):
        f = analytic.RadialField(center=shift)
        x = pts + np.asarray(shift)
        _, gs, _, _ = f.sample(x, 0.0)
        args = (x[0], np.asarray(laws.A) @ gs[0], x[1], gs[1], x[2], np.asarray(laws.A) @ gs[2], k5)
        got[shift] = (laws.k4_follower(*args, follower="printed"), laws.k4_follower(*args))
    default = got[(0.0, 0.0)][1]
    assert default < 0  # the middle robot is nearer robot i+1: it moves back along t
    assert got[(50.0, 50.0)][1] == pytest.approx(default, rel=1e-9)
    # printed: blind to the spacing on a circle about the origin (x^T A grad_c = 0 there), 8x it at (50, 50)
    assert abs(got[(0.0, 0.0)][0]) < 1e-12
    assert abs(got[(50.0, 50.0)][0]) > 5 * abs(default)


def test_body_velocity_inverts_the_kinematics():
    u = np.array([0.7, -1.3])
    for theta in (0.0, 1.0, -2.5, 7.0):
        tau = laws.body_velocity(u, theta)
        assert np.allclose(laws.rotate(tau, theta), u, rtol=0, atol=1e-15)  # (2) with (3) gives (4)


def test_heading_law():
    assert laws.heading_rate(np.array([0.0, 1.0]), 0.0, 4.0) == pytest.approx(4.0 * math.pi / 2)
    assert laws.heading_rate(np.array([-1.0, -1e-9]), math.pi - 0.1, 2.0) == pytest.approx(0.2, abs=1e-8)
    assert laws.heading_rate(np.array([1e-12, 0.0]), 1.0, 4.0) == 0.0
    assert laws.wrap(3 * math.pi) == pytest.approx(-math.pi)


def test_saturation_flag_is_set_exactly_when_exceeded():
    for speed in (0.5, 1.0, 1.0 + 1e-12, 3.0):
        u = speed * np.array([0.6, 0.8])
        u_sat, flag = laws.saturate(u, 1.0)
        assert flag == (np.linalg.norm(u) > 1.0)
        assert np.linalg.norm(u_sat) <= 1.0 + 1e-15
        assert np.allclose(np.asarray(u_sat) / np.linalg.norm(u_sat), u / np.linalg.norm(u))
    u = np.array([30.0, 40.0])
    assert laws.saturate(u, None) == ((30.0, 40.0), False)


def test_off_plume_modes_and_climb_speed():
    x, v = np.zeros(2), np.zeros(2)
    assert laws.mode(x, 0.0, 0.0, np.zeros(2), 0.0, v, 1e-3) == "hold"
    assert laws.mode(x, 0.0, 0.1, np.array([np.nan, 0.0]), 0.0, v, 1e-3) == "hold"
    assert laws.mode(x, np.inf, 0.1, np.array([1.0, 0.0]), 0.0, v, 1e-3) == "hold"
    assert laws.mode(x, 0.0, 0.1, np.array([1.0, 0.0]), math.nan, v, 1e-3) == "hold"
    assert laws.mode(x, 0.0, 1e-30, np.array([5e-324, 0.0]), 0.0, v, 1e-3) == "climb"
    assert laws.mode(x, 0.0, 0.1, np.array([1e-3, 0.0]), 0.0, v, 1e-3) == "track"
    for g in (np.array([5e-324, 0.0]), np.array([3e-4, -4e-4])):
        u = laws.climb(g, 1.5, None)
        assert np.all(np.isfinite(u))
        assert np.linalg.norm(u) == pytest.approx(1.5)
        assert np.array_equal(np.sign(u), np.sign(g))
        assert np.linalg.norm(laws.climb(g, 1.5, 0.5)) == pytest.approx(0.5)
