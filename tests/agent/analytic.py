"""Analytic concentration fields with known c, grad c, Laplacian and flow, and a tiny closed loop.

Each field satisfies the advection-diffusion equation (1), ``dc/dt + v^T grad c = k laplacian c``, exactly,
so the front dynamics (9) the observer relies on holds without discretisation error. `sample` takes
positions of shape (n, 2) and returns c (n,), grad_c (n, 2), laplacian_c (n,), v (n, 2).

`simulate` closes the loop the way the real system does: every robot is a `services.agent.robot.Robot`
around a controller (the same code as in the robot processes; the paper's by default), messages of step k-1
are delivered at step k (the bus's one-step delay), and the world integrates the kinematics (2) with the
body-frame command: ``x_{k+1} = x_k + dt R(theta_k) tau_k``, ``theta_{k+1} = theta_k + dt r_k``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from schemas.messages import NeighbourMsg, Sensors, Vec2
from schemas.scenario import Control, Robots
from services.agent.controller import load
from services.agent.robot import Robot

Sample = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


class Field(Protocol):
    def sample(self, x: np.ndarray, t: float) -> Sample: ...


@dataclass(frozen=True)
class RadialField:
    """Stationary ``c = a exp(-|x - center|^2 / (2 s))`` held by the radial flow ``v = k lap(c) grad c / |grad c|^2``.

    That flow makes v^T grad c = k laplacian c, so dc/dt = 0 in (1): the front is the fixed circle of
    radius `front_radius(c0)` and (9) gives it zero normal velocity.
    """

    center: tuple[float, float] = (0.0, 0.0)
    s: float = 4.0
    a: float = 1.0
    k: float = 0.5

    def front_radius(self, c0: float) -> float:
        return math.sqrt(2.0 * self.s * math.log(self.a / c0))

    def sample(self, x: np.ndarray, t: float) -> Sample:
        r = np.asarray(x, dtype=float) - self.center
        rho2 = np.sum(r * r, axis=-1)
        with np.errstate(under="ignore"):
            c = self.a * np.exp(-rho2 / (2.0 * self.s))
            grad = -(c / self.s)[..., None] * r
            lap = c * (rho2 / self.s**2 - 2.0 / self.s)
            g2 = np.sum(grad * grad, axis=-1)
        scale = np.divide(self.k * lap, g2, out=np.zeros_like(g2), where=g2 > 0.0)
        return c, grad, lap, scale[..., None] * grad


@dataclass(frozen=True)
class StraightFront:
    """``c = a exp(-lam (n^T x - offset - speed t))`` in the uniform flow `v`: a straight front.

    (1) holds when ``speed = v^T n + k lam``: the flow carries the front and diffusion adds k lam.
    The front c = c0 is the line ``n^T x = offset + speed t + ln(a / c0) / lam``.
    """

    n: tuple[float, float] = (1.0, 0.0)
    v: tuple[float, float] = (0.0, 0.0)
    a: float = 1.0
    lam: float = 1.0
    k: float = 0.5
    offset: float = 0.0

    @property
    def speed(self) -> float:
        return float(np.dot(self.v, self.n)) + self.k * self.lam

    def front_position(self, c0: float, t: float) -> float:
        """n^T x of the front at time t."""
        return self.offset + self.speed * t + math.log(self.a / c0) / self.lam

    def sample(self, x: np.ndarray, t: float) -> Sample:
        x = np.asarray(x, dtype=float)
        n = np.asarray(self.n)
        c = self.a * np.exp(-self.lam * (x @ n - self.offset - self.speed * t))
        grad = -self.lam * c[..., None] * n
        return c, grad, self.lam**2 * c, np.broadcast_to(np.asarray(self.v, dtype=float), x.shape).copy()


@dataclass(frozen=True)
class Puff:
    """Gaussian puff in uniform flow: ``c = a s0/(s0 + 2kt) exp(-|x - x0 - v t|^2 / (2 (s0 + 2kt)))``."""

    x0: tuple[float, float] = (6.0, 4.0)
    s0: float = 4.0
    a: float = 1.0
    v: tuple[float, float] = (0.5, 0.2)
    k: float = 0.5

    def centre(self, t: float) -> np.ndarray:
        return np.asarray(self.x0) + t * np.asarray(self.v)

    def front_radius(self, c0: float, t: float) -> float:
        """Radius of the circle c = c0 about `centre(t)` (0 once the puff has diluted below c0)."""
        s2 = self.s0 + 2.0 * self.k * t
        q = self.a * self.s0 / (s2 * c0)
        return math.sqrt(2.0 * s2 * math.log(q)) if q > 1.0 else 0.0

    def sample(self, x: np.ndarray, t: float) -> Sample:
        x = np.asarray(x, dtype=float)
        s2 = self.s0 + 2.0 * self.k * t
        r = x - self.centre(t)
        rho2 = np.sum(r * r, axis=-1)
        with np.errstate(under="ignore"):  # far from the puff c is 0: a robot gone astray sees no plume
            c = (self.a * self.s0 / s2) * np.exp(-rho2 / (2.0 * s2))
            grad = -(c / s2)[..., None] * r
            lap = c * (rho2 / s2**2 - 2.0 / s2)
        return c, grad, lap, np.broadcast_to(np.asarray(self.v, dtype=float), x.shape).copy()


@dataclass(frozen=True)
class Run:
    """A closed-loop run of n robots over K steps, robots in chain order.

    t, x, theta, c: the states 0..K (shapes (K+1,), (K+1, n, 2), (K+1, n), (K+1, n)), c the true
    concentration at the robots; x_hat[k] the estimate the robots held at state k, x_hat[0] = x[0].
    Per step 0..K-1: tau (K, n, 2), k4 (K, n), mode (K, n) str, saturated, switched (K, n) bool.
    """

    t: np.ndarray
    x: np.ndarray
    theta: np.ndarray
    c: np.ndarray
    x_hat: np.ndarray
    tau: np.ndarray
    k4: np.ndarray
    mode: np.ndarray
    saturated: np.ndarray
    switched: np.ndarray


def simulate(field: Field, control: Control, *, dt: float, k: float, x0: np.ndarray, steps: int,
             theta0: Sequence[float] | None = None, t0: float = 0.0, controller: str = "paper",
             params: dict | None = None) -> Run:
    """Run `steps` steps of len(x0) robots running `controller` in one chain (ids 1..n in the order of x0)."""
    x = np.array(x0, dtype=float).reshape(-1, 2)
    n = len(x)
    theta = np.zeros(n) if theta0 is None else np.array(theta0, dtype=float)
    ids = list(range(1, n + 1))
    spec = load(controller)
    robots = Robots(count=n, control=control, params=params or {})
    agents = [Robot(i, spec, spec.make(i, robots, k, dt)) for i in ids]
    for a in agents:
        a.set_topology(ids, 0)
    xs, thetas, cs, x_hats = [x], [theta], [], [x]
    per_step: dict[str, list] = {f: [] for f in ("tau", "k4", "mode", "saturated", "switched")}
    outbox: list[NeighbourMsg] = []
    for step in range(steps):
        t = t0 + step * dt
        c, g, lap, v = field.sample(x, t)
        cs.append(c)
        inbox: dict[int, dict[int, NeighbourMsg]] = {i: {} for i in ids}
        for m in outbox:
            inbox[m.receiver][m.sender] = m
        outbox = []
        cmds = []
        for j, a in enumerate(agents):
            i = ids[j]
            s = Sensors(step=step, t=t, id=i, x=Vec2(float(x[j, 0]), float(x[j, 1])), theta=float(theta[j]),
                        c=float(c[j]), grad_c=Vec2(float(g[j, 0]), float(g[j, 1])), laplacian_c=float(lap[j]),
                        v=Vec2(float(v[j, 0]), float(v[j, 1])))
            cmd, msgs = a.step(s, {q: inbox[i][q] for q in a.expects(step)})
            cmds.append(cmd)
            outbox.extend(msgs)
        tau = np.array([(cm.tau.x, cm.tau.y) for cm in cmds])
        r = np.array([cm.r for cm in cmds])
        cth, sth = np.cos(theta), np.sin(theta)
        x = x + dt * np.stack([cth * tau[:, 0] - sth * tau[:, 1], sth * tau[:, 0] + cth * tau[:, 1]], axis=1)
        theta = theta + dt * r
        xs.append(x)
        thetas.append(theta)
        x_hats.append(np.array([_xy(cm.telemetry.get("x_hat"), x[j]) for j, cm in enumerate(cmds)]))
        for f, values in per_step.items():
            values.append([(cm.tau.x, cm.tau.y) if f == "tau" else cm.telemetry.get(f) for cm in cmds])
    cs.append(field.sample(x, t0 + steps * dt)[0])
    return Run(t=t0 + dt * np.arange(steps + 1), x=np.array(xs), theta=np.array(thetas), c=np.array(cs),
               x_hat=np.array(x_hats), **{f: np.array(vals) for f, vals in per_step.items()})


def _xy(v: dict | None, default):
    return default if v is None else (v["x"], v["y"])


def formation_error(x: np.ndarray) -> float:
    """The paper's formation error (Section V.C) of positions (n, 2) in chain order, n >= 3.

    ``sqrt(sum_{i=2}^{n-1} (|x_i - x_{i+1}| - |x_i - x_{i-1}|)^2 / (n - 2))``
    """
    gaps = np.linalg.norm(np.diff(x, axis=0), axis=1)
    return float(np.sqrt(np.mean((gaps[1:] - gaps[:-1]) ** 2)))


def mean_spacing(x: np.ndarray) -> float:
    """Mean distance between chain neighbours, positions (n, 2)."""
    return float(np.mean(np.linalg.norm(np.diff(x, axis=0), axis=1)))


def arc(center: Sequence[float], radius: float, start_deg: float, stop_deg: float, n: int) -> np.ndarray:
    """n points evenly on an arc (angles in degrees), shape (n, 2)."""
    phi = np.radians(np.linspace(start_deg, stop_deg, n))
    return np.asarray(center, dtype=float) + radius * np.stack([np.cos(phi), np.sin(phi)], axis=1)
