"""The lock-step clock: waits for every participant, ticks step by step, names the late, ends the run.

Tick k goes out only after EnvDone(k). Each step has a wall-clock deadline (`clock.deadline`): when it passes,
the coordinator asks the environment whose command is missing and names them; a robot still silent after a
further `clock.grace` seconds (a frozen process), or whose liveliness token disappears (a dead one, noticed
within milliseconds), is lost. Then the policy decides:
  heal  - the chain closes over the gap: Topology(step = k + 1, ids without the lost robot) goes to everyone,
          robot i - 1 and robot i + 1 become neighbours, an end robot's neighbour becomes a boundary robot;
  abort - the run stops with a message naming the robot, the step and the time.
Losing the environment ends the run at once.
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass

import msgspec

from schemas import messages as m
from schemas.keys import Keys
from schemas.scenario import Scenario
from schemas.validate import decode
from services.bus import PARENT_GONE, BusParams, Node
from services.cli_common import scenario_to_json
from services.runtime import Reporter

EXIT_FAILED = 3
ALIVE = "@alive"
POLICIES = ("heal", "abort")


@dataclass(frozen=True)
class Outcome:
    ok: bool
    steps_done: int
    reason: str


class RunFailedError(Exception):
    """The run cannot go on; the message names who and when."""


def participants(keys: Keys, ids: list[int], recorder: bool = True) -> set[str]:
    want = {keys.alive("env")} | {keys.alive("robot", i) for i in ids}
    return want | ({keys.alive("recorder")} if recorder else set())


def run(sc: Scenario, params: BusParams, prefix: str = "plume", startup_timeout: float = 120.0,
        recorder: bool = True, on_robot_loss: str = "heal") -> int:
    keys = Keys(prefix)
    with Node(params) as node:
        rep = Reporter(node, keys, "coordinator")
        scenario_json = scenario_to_json(sc)
        node.serve(keys.scenario, lambda: scenario_json)
        node.subscribe(keys.env_done)
        node.subscribe(keys.stop)
        node.watch_liveliness(keys.alive_all, lambda k, alive: node.inbox.put((ALIVE, (k, alive))))
        node.token(keys.alive("coordinator"))
        clock = Clock(node, keys, rep, sc, recorder, on_robot_loss)
        out = clock.run(startup_timeout)
        node.put(keys.stop, m.encode(m.Stop(step=out.steps_done, t=clock.t(out.steps_done), reason=out.reason,
                                            ok=out.ok)))
        rep.log(("finished: " if out.ok else "run stopped: ") + out.reason)
        rep.publish_stats()
    return 0 if out.ok else EXIT_FAILED


class Clock:
    def __init__(self, node: Node, keys: Keys, rep: Reporter, sc: Scenario, recorder: bool,
                 on_robot_loss: str = "heal") -> None:
        if on_robot_loss not in POLICIES:
            raise ValueError(f"on_robot_loss must be one of {POLICIES}")
        self.node, self.keys, self.rep, self.sc = node, keys, rep, sc
        self.policy = on_robot_loss
        self.ids = list(range(1, sc.robots.count + 1))
        self.want = participants(keys, self.ids, recorder)
        self.alive: set[str] = set()
        self.epoch = 0

    def t(self, k: int) -> float:
        return self.sc.clock.t_deploy + k * self.sc.clock.dt

    def run(self, startup_timeout: float) -> Outcome:
        missing = self.wait_for_all(startup_timeout)
        if missing:
            return Outcome(False, 0, f"participants did not join within {startup_timeout:.0f} s: {missing}")
        self.rep.log(f"all {len(self.want)} participants joined; running {self.sc.clock.steps} steps")
        self.rep.ready()
        k = 0
        try:
            for k in range(self.sc.clock.steps + 1):
                self.node.put(self.keys.tick, m.encode(m.Tick(step=k, t=self.t(k))))
                self.wait_step(k)
        except RunFailedError as e:
            self.rep.diag(k, self.t(k), "error", "run stopped", str(e))
            return Outcome(False, k, str(e))
        return Outcome(True, self.sc.clock.steps, "all steps done")

    def _short(self, key: str) -> str:
        return key[len(self.keys.alive("")):].strip("/").replace("/", "-")

    def wait_for_all(self, timeout: float) -> str:
        end = time.monotonic() + timeout
        while not self.want <= self.alive:
            try:
                key, data = self.node.inbox.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                return ", ".join(sorted(self._short(k) for k in self.want - self.alive))
            if key == PARENT_GONE:
                return "plume-up is gone"
            if key == ALIVE:
                k, alive = data
                (self.alive.add if alive else self.alive.discard)(k)
        return ""

    def wait_step(self, k: int) -> None:
        """Return when EnvDone(k) arrives, healing over lost robots on the way; RunFailedError if it cannot go on."""
        deadline = time.monotonic() + self.sc.clock.deadline
        named = False
        while True:
            try:
                key, data = self.node.inbox.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                late = self.late(k)
                if not named:  # first the deadline: name who is late; then, after the grace, they are lost
                    self.rep.diag(k, self.t(k), "warning", "step deadline passed", late.reason)
                    named, deadline = True, time.monotonic() + self.sc.clock.grace
                    continue
                if not late.robots:
                    raise RunFailedError(late.reason) from None
                self.lose(k, late.robots, f"silent for {self.sc.clock.deadline + self.sc.clock.grace:g} s")
                named, deadline = False, time.monotonic() + self.sc.clock.deadline
                continue
            if key == PARENT_GONE:
                raise RunFailedError("plume-up is gone")
            if key == ALIVE:
                self.on_liveliness(k, *data)
                continue
            msg, why = decode(self.keys, key, data)
            if msg is None:
                self.rep.reject(k, self.t(k), key, why)
            elif isinstance(msg, m.EnvDone) and msg.step == k:
                return
            elif isinstance(msg, m.Stop):
                raise RunFailedError(f"stopped by another participant: {msg.reason}")

    def on_liveliness(self, k: int, key: str, alive: bool) -> None:
        if alive:
            self.alive.add(key)
            return
        self.alive.discard(key)
        if key == self.keys.alive("env"):
            raise RunFailedError(f"the environment was lost at step {k} (t = {self.t(k):.2f} s)")
        if key == self.keys.alive("recorder"):
            raise RunFailedError(f"the recorder was lost at step {k} (t = {self.t(k):.2f} s)")
        rid = self._robot_of(key)
        if rid is not None and rid in self.ids:
            self.lose(k, [rid], "its process died (liveliness token gone)")

    def _robot_of(self, key: str) -> int | None:
        prefix = self.keys.alive("robot") + "/"
        tail = key[len(prefix):] if key.startswith(prefix) else ""
        return int(tail) if tail.isdigit() else None

    def lose(self, k: int, robots: list[int], why: str) -> None:
        names = ", ".join(f"robot {r}" for r in robots)
        what = f"{names} lost at step {k} (t = {self.t(k):.2f} s): {why}"
        if self.policy == "abort":
            raise RunFailedError(what)
        self.ids = [i for i in self.ids if i not in robots]
        self.want -= {self.keys.alive("robot", r) for r in robots}
        if not self.ids:
            raise RunFailedError(what + "; no robot is left")
        self.epoch += 1
        self.rep.diag(k, self.t(k), "warning", "robot lost", f"{what}; the chain heals to {len(self.ids)} robots")
        self.node.put(self.keys.topology, m.encode(m.Topology(step=k + 1, t=self.t(k + 1), ids=list(self.ids),
                                                              epoch=self.epoch, lost=list(robots))))

    @dataclass(frozen=True)
    class Late:
        reason: str
        robots: list[int]

    def late(self, k: int) -> Late:
        """Who is late: the environment says which robots' commands it still waits for."""
        data = self.node.query(self.keys.env_status, timeout=1.0)
        status = msgspec.json.decode(data) if data else None
        head = f"step {k} (t = {self.t(k):.2f} s) missed its {self.sc.clock.deadline:g} s deadline: "
        if status is None:
            return self.Late(head + "the environment does not answer", [])
        if status["step"] == k and status["missing"]:
            missing = [i for i in status["missing"] if i in self.ids]
            return self.Late(head + f"robots {missing} have not sent their command of step {k}", missing)
        return self.Late(head + f"the environment has not finished step {k} (it is at step {status['step']})", [])
