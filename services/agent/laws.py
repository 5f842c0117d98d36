"""Observer, tracking control and formation laws of Sections III-IV, as pure functions.

Every vector is a world-frame pair `Vec` = (x, y) of floats (a numpy array of shape (2,) works too); every
function is `f(inputs, params) -> outputs` and knows nothing of messages, processes or the bus (the paper's
controller, `services.agent.paper`, wires them together). Plain floats, not numpy: on 2-vectors numpy's
per-call overhead was most of a robot's step (a follower's step took 173 us with numpy arrays, 14 us with floats).

Names follow the paper: `x_r` robot position, `x_hat` observer estimate of the reference point, `c0` front
threshold, `grad_c`, `laplacian_c`, `v` (flow) measured at the robot (Assumption 1), `k` diffusion
coefficient, `v_d` / `k4` tangential speed, `k3` observer gain, `k6` tracking gain, `k5`, `k7` formation gains.

Sign of the advection term. Differentiating c(x(t), t) = c0 (5)-(6) and using (1) gives
``x_dot^T grad_c = v^T grad_c - k laplacian_c``; the paper prints (7) with ``-v^T grad_c`` and carries that
sign into (9), (12) and (14)-(19). Only the derived sign makes a front carried by the flow stay still in
the observer (a pure advection c(x - v t) has x_dot = v); it is the one used here by default, and the printed
one is kept by name (`advection="printed"`) so that a test can show the difference.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

Vec = tuple[float, float]
V = Sequence[float]  # what the functions accept: a Vec, a list, a numpy array of shape (2,)

A = ((0.0, -1.0), (1.0, 0.0))
"""Rotation by +90 degrees: A grad_c (`rot90`) is tangent to the level curve of c (8)."""

TINY_U = 1e-9
"""Below this speed (m/s) the heading law holds the heading: atan2 of a null vector means nothing."""

Advection = Literal["derived", "printed"]
Boundary = Literal["attract", "printed"]
Follower = Literal["distance", "projection", "printed"]


def dot(a: V, b: V) -> float:
    return a[0] * b[0] + a[1] * b[1]


def rot90(a: V) -> Vec:
    """A a: the vector turned by +90 degrees."""
    return (-a[1], a[0])


def norm(a: V) -> float:
    return math.hypot(a[0], a[1])


def tangent(grad_c: V) -> Vec:
    """Unit tangent t = A grad_c / |A grad_c| of the level curve through x_r (|A grad_c| = |grad_c|)."""
    n = math.hypot(grad_c[0], grad_c[1])
    return (-grad_c[1] / n, grad_c[0] / n)


def front_velocity(grad_c: V, laplacian_c: float, v: V, v_d: float, k: float,
                   advection: Advection = "derived") -> Vec:
    """Velocity of the reference point on the front, state equation (9) evaluated at x_r as in (15).

    ``x_dot = (v^T grad_c - k laplacian_c) grad_c / |grad_c|^2 + v_d A grad_c / |grad_c|``

    The normal part keeps c(x, t) = c0 along the motion, (7); the tangential part patrols at v_d, (8).
    `advection="printed"` uses ``-(v^T grad_c + k laplacian_c)`` as (9) is printed (see the module note).
    Requires |grad_c| > 0 (callers check `mode` first).

    Returns
    -------
    x_dot : Vec
    """
    g2 = dot(grad_c, grad_c)
    v_n = dot(v, grad_c)
    if advection == "printed":
        v_n = -v_n
    a, b = (v_n - k * laplacian_c) / g2, v_d / math.sqrt(g2)
    return (a * grad_c[0] - b * grad_c[1], a * grad_c[1] + b * grad_c[0])


def innovation(x_r: V, c_r: float, grad_c: V, x_hat: V, c0: float) -> float:
    """Output error of the observer: measurement (11) at x_hat minus its true value c0.

    ``y(x_hat) - c0 = grad_c^T (x_hat - x_r) + c_r - c0``
    """
    return grad_c[0] * (x_hat[0] - x_r[0]) + grad_c[1] * (x_hat[1] - x_r[1]) + c_r - c0


def k3_limit(grad_c: V, dt: float) -> float:
    """Largest observer gain the explicit Euler step of (15) can take without overshooting.

    In the linear region (10) one step changes the innovation by the factor ``1 - dt k3 |grad_c|^2``;
    ``k3 = 1 / (dt |grad_c|^2)`` zeroes it in one step (deadbeat), a larger k3 overshoots and beyond twice
    that diverges.
    """
    return 1.0 / (dt * dot(grad_c, grad_c))


def k3_adaptive(innov: float, grad_c: V, k2: float, dt: float, cap: bool = True) -> float:
    """Adaptive observer gain of Remark 3, guarded: ``k3 = min(k2 / |innov grad_c|, 1 / (dt |grad_c|^2))``.

    Unguarded (`cap=False`, as printed), the correction term ``-k3 grad_c innov`` of (15) has constant length
    k2 (x_hat moves towards the front at speed k2) and k3 is infinite on the front, where innov = 0 (there
    the term vanishes whatever k3, so 0 is returned). The cap `k3_limit` (ours) takes over once
    ``|innov| < dt k2 |grad_c|``: there the step is deadbeat instead of chattering across the front.
    """
    denom = abs(innov) * math.hypot(grad_c[0], grad_c[1])
    if not cap:
        return k2 / denom if denom > 0.0 else 0.0
    limit = k3_limit(grad_c, dt)
    return limit if k2 >= limit * denom else k2 / denom


def observer(x_r: V, c_r: float, grad_c: V, laplacian_c: float, v: V, x_hat: V, v_d: float, k: float, c0: float,
             k3: float, advection: Advection = "derived") -> Vec:
    """Observer (15) (and (17b), (19b) with v_d = k4_i): the rate of the estimate x_hat.

    ``x_hat_dot = front_velocity(grad_c, laplacian_c, v, v_d, k) - k3 grad_c (grad_c^T (x_hat - x_r) + c_r - c0)``

    Returns
    -------
    x_hat_dot : Vec
    """
    innov = innovation(x_r, c_r, grad_c, x_hat, c0)
    f = front_velocity(grad_c, laplacian_c, v, v_d, k, advection)
    s = k3 * innov
    return (f[0] - s * grad_c[0], f[1] - s * grad_c[1])


def control(x_r: V, x_hat: V, x_hat_dot: V, k6: float) -> Vec:
    """Tracking control (16) (and (17a), (19a)): ``u = x_hat_dot - k6 (x_r - x_hat)`` (Remark 4)."""
    return (x_hat_dot[0] - k6 * (x_r[0] - x_hat[0]), x_hat_dot[1] - k6 * (x_r[1] - x_hat[1]))


def track(x_r: V, c_r: float, grad_c: V, laplacian_c: float, v: V, x_hat: V, v_d: float, k: float, c0: float,
          k3: float, k6: float, advection: Advection = "derived") -> tuple[Vec, Vec]:
    """Observer (15) and control (16) of one robot.

    Returns
    -------
    x_hat_dot : Vec
    u : Vec
        World-frame velocity command of the single integrator (4).
    """
    x_hat_dot = observer(x_r, c_r, grad_c, laplacian_c, v, x_hat, v_d, k, c0, k3, advection)
    return x_hat_dot, control(x_r, x_hat, x_hat_dot, k6)


def k4_boundary(x_hat_i: V, x_hat_other: V, grad_c: V, k7: float, boundary: Boundary = "attract") -> float:
    """Tangential speed of a boundary robot after the switch, (18).

    ``printed``: ``k4_i = k7 |d| sign(d^T A grad_c)``, d = x_hat_i - x_hat_other, as printed: moving along
    +A grad_c when the partner is behind, it pushes the two boundary robots apart.
    ``attract``: the opposite sign, ``k4_i = -k7 |d| sign(d^T A grad_c)``: the pair closes at 2 k7 |d| and
    stays together, as the text around (18) describes ("stop patrolling and stay together").
    The paper evaluates grad_c at x_hat_i, which the robot cannot measure; as in (15) it is taken at x_r.
    """
    d = (x_hat_i[0] - x_hat_other[0], x_hat_i[1] - x_hat_other[1])
    along = dot(d, rot90(grad_c))
    k4 = k7 * math.hypot(d[0], d[1]) * (1.0 if along > 0.0 else -1.0 if along < 0.0 else 0.0)
    return k4 if boundary == "printed" else -k4


def k4_follower(x_hat_prev: V, a_grad_c_prev: V | None, x_hat_i: V, grad_c: V, x_hat_next: V,
                a_grad_c_next: V | None, k5: float, follower: Follower = "distance") -> float:
    """Tangential speed of follower i from its chain neighbours i-1 and i+1, (19c).

    ``printed``:  ``k5 (x_hat_{i-1}^T A grad_c_{i-1} + x_hat_{i+1}^T A grad_c_{i+1} - 2 x_hat_i^T A grad_c_i)
    / |A grad_c_i|`` as printed. It projects absolute positions, so it depends on where the origin is.
    ``projection``: ``k5 (d_prev + d_next)^T t_i``, the neighbours' relative displacements on the unit tangent.
    ``distance``: ``k5 (sgn(d_prev^T t_i) |d_prev| + sgn(d_next^T t_i) |d_next|)``, d = x_hat_neighbour - x_hat_i,
    t_i = A grad_c_i / |A grad_c_i|: the robot moves along its tangent towards the farther neighbour, by the
    difference of the two distances. It does not see the origin (`a_grad_c_*` are then unused), and on a
    straight front it equals the neighbours' relative displacements projected on the tangent,
    ``k5 (d_prev + d_next)^T t_i``. On a curved front the projection shortens a chord by its angle to the
    tangent, which leaves neighbour distances unequal by about L^3 (kappa_1^2 - kappa_2^2) / 8 where the
    curvature kappa changes (L the spacing: 0.6 m for 10 robots here); the distances themselves settle
    where the paper's formation error is zero.
    """
    if follower == "printed":
        if a_grad_c_prev is None or a_grad_c_next is None:
            raise ValueError("(19c) as printed needs both neighbours' A grad c")
        a_i = rot90(grad_c)
        s = dot(x_hat_prev, a_grad_c_prev) + dot(x_hat_next, a_grad_c_next) - 2.0 * dot(x_hat_i, a_i)
        return k5 * s / math.hypot(a_i[0], a_i[1])
    t = tangent(grad_c)
    d_prev = (x_hat_prev[0] - x_hat_i[0], x_hat_prev[1] - x_hat_i[1])
    d_next = (x_hat_next[0] - x_hat_i[0], x_hat_next[1] - x_hat_i[1])
    if follower == "projection":
        return k5 * dot((d_prev[0] + d_next[0], d_prev[1] + d_next[1]), t)
    return k5 * (math.copysign(math.hypot(*d_prev), dot(d_prev, t))
                 + math.copysign(math.hypot(*d_next), dot(d_next, t)))


def rotate(tau: V, theta: float) -> Vec:
    """R(theta) tau of the kinematics (2): a body-frame vector in the world frame."""
    c, s = math.cos(theta), math.sin(theta)
    return (c * tau[0] - s * tau[1], s * tau[0] + c * tau[1])


def body_velocity(u: V, theta: float) -> Vec:
    """Surge and sway (3): ``tau = R(theta)^T u``, so that (2) gives x_r_dot = u whatever theta (4)."""
    c, s = math.cos(theta), math.sin(theta)
    return (c * u[0] + s * u[1], -s * u[0] + c * u[1])


def wrap(angle: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def heading_rate(u: V, theta: float, k_theta: float) -> float:
    """Heading law (ours; the paper leaves theta free): ``r = k_theta wrap(atan2(u_2, u_1) - theta)``.

    Turns the surge axis towards the commanded velocity; r = 0 when |u| <= TINY_U. Tracking does not depend
    on it: R(theta) R(theta)^T = I in (2)-(3).
    """
    if math.hypot(u[0], u[1]) <= TINY_U:
        return 0.0
    return k_theta * wrap(math.atan2(u[1], u[0]) - theta)


def saturate(u: V, v_max: float | None) -> tuple[Vec, bool]:
    """Scale u down to length v_max when it is longer; the flag says whether it was."""
    speed = math.hypot(u[0], u[1])
    if v_max is None or speed <= v_max:
        return (u[0], u[1]), False
    f = v_max / speed
    return (u[0] * f, u[1] * f), True


def mode(x_r: V, theta: float, c_r: float, grad_c: V, laplacian_c: float, v: V, grad_min: float) -> str:
    """Which law applies: ``"track"`` (15)-(19), ``"climb"`` (off the plume) or ``"hold"``.

    - ``"hold"``: a reading is not finite, or grad_c is exactly zero (no direction to go): u = 0;
    - ``"climb"``: 0 < |grad_c| < grad_min: c and its gradient vanish away from the plume, the divisions by
      |grad_c| in (9) would blow up: go up the gradient instead (`climb`);
    - ``"track"``: otherwise.
    """
    readings = (x_r[0], x_r[1], theta, c_r, grad_c[0], grad_c[1], laplacian_c, v[0], v[1])
    if not all(math.isfinite(r) for r in readings):
        return "hold"
    g = math.hypot(grad_c[0], grad_c[1])
    if g == 0.0:
        return "hold"
    return "climb" if g < grad_min else "track"


def climb(grad_c: V, climb_speed: float, v_max: float | None) -> Vec:
    """Off-plume motion: up the gradient at climb_speed (capped by v_max). Requires grad_c != 0."""
    speed = climb_speed if v_max is None else min(climb_speed, v_max)
    n = math.hypot(grad_c[0], grad_c[1])
    return (speed * (grad_c[0] / n), speed * (grad_c[1] / n))  # this order: no overflow for subnormal grad_c
