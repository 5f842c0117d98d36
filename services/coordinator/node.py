"""The lock-step clock: waits for every participant, ticks step by step, names the late, ends the run.

Tick k goes out only after EnvDone(k - 1); each step has a wall-clock deadline (`clock.deadline`). When it
passes, the coordinator names who is late (the environment, or the robots whose command of step k is missing)
and stops the run. Liveliness tokens tell it at once when a process dies.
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


@dataclass(frozen=True)
class Outcome:
    ok: bool
    steps_done: int
    reason: str


def participants(keys: Keys, ids: list[int], recorder: bool = True) -> set[str]:
    want = {keys.alive("env")} | {keys.alive("robot", i) for i in ids}
    return want | ({keys.alive("recorder")} if recorder else set())


def run(sc: Scenario, params: BusParams, prefix: str = "plume", startup_timeout: float = 120.0,
        recorder: bool = True) -> int:
    keys = Keys(prefix)
    with Node(params) as node:
        rep = Reporter(node, keys, "coordinator")
        scenario_json = scenario_to_json(sc)
        node.serve(keys.scenario, lambda: scenario_json)
        node.subscribe(keys.env_done)
        node.subscribe(keys.stop)
        node.watch_liveliness(keys.alive_all, lambda k, alive: node.inbox.put((ALIVE, (k, alive))))
        out = Clock(node, keys, rep, sc, recorder).run(startup_timeout)
        node.put(keys.stop, m.encode(m.Stop(step=out.steps_done, t=sc.clock.t_deploy + out.steps_done * sc.clock.dt,
                                            reason=out.reason, ok=out.ok)))
        rep.log(("finished: " if out.ok else "run stopped: ") + out.reason)
        rep.publish_stats()
    return 0 if out.ok else EXIT_FAILED


class Clock:
    def __init__(self, node: Node, keys: Keys, rep: Reporter, sc: Scenario, recorder: bool) -> None:
        self.node, self.keys, self.rep, self.sc = node, keys, rep, sc
        self.ids = list(range(1, sc.robots.count + 1))
        self.want = participants(keys, self.ids, recorder)
        self.alive: set[str] = set()

    def t(self, k: int) -> float:
        return self.sc.clock.t_deploy + k * self.sc.clock.dt

    def run(self, startup_timeout: float) -> Outcome:
        missing = self.wait_for_all(startup_timeout)
        if missing:
            return Outcome(False, 0, f"participants did not join within {startup_timeout:.0f} s: {missing}")
        self.rep.log(f"all {len(self.want)} participants joined; running {self.sc.clock.steps} steps")
        self.rep.ready()
        for k in range(self.sc.clock.steps + 1):
            self.node.put(self.keys.tick, m.encode(m.Tick(step=k, t=self.t(k))))
            failure = self.wait_step(k)
            if failure:
                self.rep.diag(k, self.t(k), "error", "run stopped", failure)
                return Outcome(False, k, failure)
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

    def wait_step(self, k: int) -> str:
        """'' when EnvDone(k) arrives; otherwise why the step failed."""
        deadline = time.monotonic() + self.sc.clock.deadline
        while True:
            try:
                key, data = self.node.inbox.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                return self.late(k)
            if key == PARENT_GONE:
                return "plume-up is gone"
            if key == ALIVE:
                lost = self.on_liveliness(*data)
                if lost:
                    return f"{lost} lost at step {k} (t = {self.t(k):.2f} s)"
                continue
            msg, why = decode(self.keys, key, data)
            if msg is None:
                self.rep.reject(k, self.t(k), key, why)
            elif isinstance(msg, m.EnvDone) and msg.step == k:
                return ""
            elif isinstance(msg, m.Stop):
                return f"stopped by another participant: {msg.reason}"

    def on_liveliness(self, key: str, alive: bool) -> str:
        if alive:
            self.alive.add(key)
            return ""
        self.alive.discard(key)
        return self._short(key) if key in self.want else ""

    def late(self, k: int) -> str:
        """Name who is late: the environment says which robots' commands it still waits for."""
        data = self.node.query(self.keys.env_status, timeout=1.0)
        status = msgspec.json.decode(data) if data else None
        if status is None:
            who = "the environment does not answer"
        elif status["step"] == k and status["missing"]:
            who = f"robots {status['missing']} have not sent their command of step {k}"
        else:
            who = f"the environment has not finished step {k} (it is at step {status['step']})"
        return f"step {k} (t = {self.t(k):.2f} s) missed its {self.sc.clock.deadline:g} s deadline: {who}"
