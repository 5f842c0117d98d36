"""The agent's step: its own sensors and its neighbours' messages in, a command and messages out.

The same `AgentModel` runs in the in-process reference and inside each robot process; it holds no bus code.
Step k is a pure function of the state after step k-1, `Sensors` of step k and the neighbours'
`NeighbourMsg` of step k-1 (a one-step delay, a Jacobi master: DESIGN.md, "Determinism").

Roles, from the chain order `ids` given to `set_topology`:
- one robot: Problem 1, observer (15) and control (16), patrolling at v_d = control.k4;
- ids[0] ("first", k4 = +control.k4) and ids[-1] ("last", k4 = -control.k4): boundary robots, (17), switching
  to (18) once t >= t_switch and |x_hat_1 - x_hat_n| <= l_dis (latched). (18) needs the partner's estimate,
  which Assumption 2 gives no channel for: the two boundary robots are linked to each other, carrying only
  that. They use nothing from the followers;
- the others: followers, (19) with k4 from robots i-1 and i+1 only; k4 = 0 while their messages are missing.

Off the plume (|grad_c| < grad_min) the robot climbs the gradient, with a non-finite reading or a zero
gradient it holds; in both x_hat follows the robot (see `services.agent.laws.mode`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from schemas.messages import Command, NeighbourMsg, Sensors, Vec
from schemas.scenario import Control
from services.agent import laws


def _vec(a: np.ndarray) -> Vec:
    return (float(a[0]), float(a[1]))


def _finite(a: np.ndarray) -> bool:
    return math.isfinite(a[0]) and math.isfinite(a[1])


def chain_neighbours(ids: Sequence[int], robot_id: int) -> tuple[int, ...]:
    """Who `robot_id` exchanges NeighbourMsg with in the chain `ids` (a symmetric relation).

    Follower ids[j]: (ids[j-1], ids[j+1]); ids[0]: (ids[1], ids[-1]); ids[-1]: (ids[-2], ids[0]);
    two robots: each other; one robot: nobody.
    """
    j = list(ids).index(robot_id)
    n = len(ids)
    if n == 1:
        return ()
    if n == 2:
        return (ids[1 - j],)
    if j == 0:
        return (ids[1], ids[-1])
    if j == n - 1:
        return (ids[-2], ids[0])
    return (ids[j - 1], ids[j + 1])


class AgentModel:
    """One robot's observer and control law (Sections III-IV), stepped by messages.

    Parameters
    ----------
    robot_id : int
    control : Control
        Law ("default" | "paper" for (18), (19c)) and gains. Remark 3's adaptive k3 is used when
        `control.adaptive_k3`, whatever the law; a fixed k3 is capped by `laws.k3_limit` too.
    dt : float
        Step (s) of the explicit Euler observer ``x_hat_{k+1} = x_hat_k + dt x_hat_dot_k``.
    k : float
        Diffusion coefficient of (1), known to the robot (the model-based part of the method).
    """

    def __init__(self, robot_id: int, control: Control, dt: float, k: float) -> None:
        if not dt > 0.0:
            raise ValueError(f"dt must be positive, got {dt}")
        self.robot_id = int(robot_id)
        self.control = control
        self.dt = float(dt)
        self.k = float(k)
        self._chains: list[tuple[int, tuple[int, ...]]] = []  # (from step, ids), steps increasing
        self._x_hat: np.ndarray | None = None
        self._last_step: int | None = None
        self._switched = False
        self._switch_role = ""  # the role the latch belongs to

    # -- topology ------------------------------------------------------------------------------------
    def set_topology(self, ids: Sequence[int], step: int) -> None:
        """Use the chain `ids` from `step` on (at start, and when the chain heals after a loss).

        It may be set ahead of time: steps before `step` keep the chain in force then. The messages of step
        k go to the neighbours of the chain in force at k, so at the first step of a new chain a robot
        expects only the neighbours it had at step - 1 as well (`expects`). Setting the chain that is
        already the latest is a no-op at any step (a repeated or late initial topology); another chain for
        a step already computed raises ValueError.
        """
        ids = tuple(int(i) for i in ids)
        if self._chains and ids == self._chains[-1][1]:
            return
        if len(set(ids)) != len(ids):
            raise ValueError(f"topology {list(ids)} repeats a robot")
        if self.robot_id not in ids:
            raise ValueError(f"robot {self.robot_id} is not in the topology {list(ids)}")
        if step < 0 or (self._last_step is not None and step <= self._last_step):
            raise ValueError(f"topology for step {step}: robot {self.robot_id} has computed {self._last_step}")
        self._chains = [(s0, c) for s0, c in self._chains if s0 < step] + [(int(step), ids)]

    def chain_at(self, step: int) -> tuple[int, ...]:
        """The chain in force at `step` (empty before the first one)."""
        ids: tuple[int, ...] = ()
        for s0, c in self._chains:
            if s0 <= step:
                ids = c
        return ids

    def neighbours_at(self, step: int) -> tuple[int, ...]:
        """Who this robot sends its NeighbourMsg of `step` to."""
        ids = self.chain_at(step)
        return chain_neighbours(ids, self.robot_id) if ids else ()

    @property
    def neighbours(self) -> tuple[int, ...]:
        """Ids this robot sends NeighbourMsg to, and expects them from, in the latest chain set."""
        return chain_neighbours(self._chains[-1][1], self.robot_id) if self._chains else ()

    def role_at(self, step: int) -> str:
        """"single" | "first" | "last" | "follower" ("" before the first chain)."""
        ids = self.chain_at(step)
        if not ids:
            return ""
        j, n = ids.index(self.robot_id), len(ids)
        return "single" if n == 1 else "first" if j == 0 else "last" if j == n - 1 else "follower"

    @property
    def x_hat(self) -> Vec | None:
        """The estimate after the last step (None before the first)."""
        return None if self._x_hat is None else _vec(self._x_hat)

    def expects(self, step: int) -> frozenset[int]:
        """Senders whose NeighbourMsg of step - 1 this robot needs before computing `step`.

        ``neighbours_at(step) & neighbours_at(step - 1)``: all its neighbours while the chain holds, none at
        step 0, and at the first step of a new chain only those that were neighbours already (the relation
        is symmetric, so they are exactly those who sent to it at step - 1).
        """
        if not self.chain_at(step):
            raise ValueError(f"robot {self.robot_id}: no topology for step {step}")
        return frozenset(self.neighbours_at(step)) & frozenset(self.neighbours_at(step - 1))

    # -- step ------------------------------------------------------------------------------------------
    def step(self, s: Sensors, inbox: Mapping[int, NeighbourMsg]) -> tuple[Command, list[NeighbourMsg]]:
        """Compute step `s.step` from `s` and the neighbours' messages of step `s.step - 1`.

        Messages from senders not in `expects(s.step)` are ignored. Raises ValueError when an expected
        sender is missing, a message is of another step or not addressed to this robot, or steps are
        skipped or repeated.
        """
        got = self._check(s, inbox)
        role, ids = self.role_at(s.step), self.chain_at(s.step)
        if role != self._switch_role:  # a new boundary robot starts its switch over
            self._switched, self._switch_role = False, role
        c = self.control
        x_r, g = np.array(s.x, dtype=float), np.array(s.grad_c, dtype=float)
        x_hat = x_r.copy() if self._x_hat is None else self._x_hat
        v = np.array(s.v, dtype=float)
        mode = laws.mode(x_r, s.theta, s.c, g, s.laplacian_c, v, c.grad_min)
        k4, switched = 0.0, self._switched
        if mode == "track":
            k4, switched = self._k4(role, ids, s.t, x_hat, g, got)
            innov = laws.innovation(x_r, s.c, g, x_hat, c.c0)
            k3 = (laws.k3_adaptive(innov, g, c.k2, self.dt) if c.adaptive_k3
                  else min(c.k3, laws.k3_limit(g, self.dt)))
            x_hat_dot, u = laws.track(x_r, s.c, g, s.laplacian_c, v, x_hat, k4, self.k, c.c0, k3, c.k6)
            x_hat_next = x_hat + self.dt * x_hat_dot
            if not (_finite(u) and _finite(x_hat_next)):  # overflow on absurd readings: never emit NaN
                mode, k4, switched = "hold", 0.0, self._switched
        if mode == "climb":
            u = laws.climb(g, c.climb_speed, c.v_max)
            x_hat_next = x_r + self.dt * u  # where the robot will be: tracking restarts from there
        elif mode == "hold":
            u = np.zeros(2)
            x_hat_next = x_r if _finite(x_r) else x_hat if _finite(x_hat) else np.zeros(2)
        u_sat, saturated = laws.saturate(u, c.v_max)
        if mode == "hold":
            tau, r = np.zeros(2), 0.0
        else:
            tau, r = laws.body_velocity(u_sat, s.theta), laws.heading_rate(u_sat, s.theta, c.k_theta)
        self._x_hat, self._last_step, self._switched = x_hat_next, s.step, switched
        cmd = Command(step=s.step, t=s.t, id=self.robot_id, tau=_vec(tau), r=float(r), u=_vec(u),
                      saturated=saturated, mode=mode, x_hat=_vec(x_hat_next), k4=float(k4), switched=switched)
        a_grad_c = laws.A @ g if _finite(g) else np.zeros(2)
        out = [NeighbourMsg(step=s.step, t=s.t, sender=self.robot_id, receiver=j, x_hat=_vec(x_hat_next),
                            a_grad_c=_vec(a_grad_c), boundary=role in ("first", "last"))
               for j in self.neighbours_at(s.step)]
        return cmd, out

    def _check(self, s: Sensors, inbox: Mapping[int, NeighbourMsg]) -> dict[int, NeighbourMsg]:
        if s.id != self.robot_id:
            raise ValueError(f"robot {self.robot_id} got the sensors of robot {s.id}")
        if self._last_step is not None and s.step != self._last_step + 1:
            raise ValueError(f"robot {self.robot_id}: step {s.step} after step {self._last_step}")
        need = self.expects(s.step)
        missing = sorted(need - inbox.keys())
        if missing:
            raise ValueError(f"robot {self.robot_id}, step {s.step}: no message from {missing}")
        for sender, m in inbox.items():
            if m.step != s.step - 1 or m.sender != sender or m.receiver != self.robot_id:
                raise ValueError(f"robot {self.robot_id}, step {s.step}: inbox[{sender}] is step {m.step} "
                                 f"from {m.sender} to {m.receiver}, expected step {s.step - 1}")
        return {j: inbox[j] for j in need}

    def _k4(self, role: str, ids: tuple[int, ...], t: float, x_hat: np.ndarray, g: np.ndarray,
            got: Mapping[int, NeighbourMsg]) -> tuple[float, bool]:
        """Tangential speed of this step and the boundary switch: v_d (16), k4_i of (17)/(18) or (19c)."""
        c = self.control
        if role == "single":
            return c.k4, False
        if role in ("first", "last"):
            first = role == "first"
            partner = got.get(ids[-1] if first else ids[0])
            switched = self._switched
            if not switched and partner is not None and t >= c.t_switch:
                d = x_hat - np.asarray(partner.x_hat)
                switched = math.hypot(d[0], d[1]) <= c.l_dis
            if not switched:
                return (c.k4 if first else -c.k4), False
            if partner is None:  # chain just healed, partner not heard yet: stay
                return 0.0, True
            return laws.k4_boundary(x_hat, np.asarray(partner.x_hat), g, c.k7, c.law), True
        j = ids.index(self.robot_id)
        prev, nxt = got.get(ids[j - 1]), got.get(ids[j + 1])
        if prev is None or nxt is None:
            return 0.0, False
        return laws.k4_follower(np.asarray(prev.x_hat), np.asarray(prev.a_grad_c), x_hat, g,
                                np.asarray(nxt.x_hat), np.asarray(nxt.a_grad_c), c.k5, c.law), False
