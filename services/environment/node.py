"""The field server on the bus: owns the World, answers each tick with truth and sensors, applies commands.

It reads its inbox `env/in/**` (the coordinator's Tick, every robot's Command) and the clock's topology and stop
keys. Per tick k: publish Truth(k) (and a FieldSnapshot when due) and Sensors(k) to each robot, advance the field
while the robots compute (the field does not depend on them), wait until every running robot's Command(k) is in,
apply them together in robot order, publish EnvDone(k).
"""

from __future__ import annotations

import threading

import msgspec

from schemas import messages as m
from schemas.keys import Keys
from schemas.scenario import Scenario
from services.bus import BusParams, Node
from services.environment.world import World
from services.node import JOIN_WAIT_S, WAIT_LOG_S, Reporter, handle_signals, join, serve_forever, watch_coordinator


class EnvNode:
    def __init__(self, world: World, node: Node, keys: Keys, rep: Reporter) -> None:
        self.world, self.node, self.keys, self.rep = world, node, keys, rep
        self.steps = world.sc.clock.steps
        self.next_step, self.collecting, self.cmds = 0, None, {}
        self.waiting: set[int] = set()  # the running robots whose command of step `collecting` is still to come
        self._lock = threading.Lock()  # `waiting` is read by the status queryable, on zenoh's thread
        schema = m.schema_name
        self.truth = node.publisher(keys("truth"), schema(m.Truth))
        self.field = node.publisher(keys("field"), schema(m.FieldSnapshot))
        self.flow = node.publisher(keys("flow"), schema(m.FlowSnapshot))
        self.done = node.publisher(keys("done"), schema(m.EnvDone))
        self.links = node.publisher(keys("links"), schema(m.Links)) if world.sea is not None else None
        self.sensors = {i: node.publisher(keys("sensors", i=i), schema(m.Sensors)) for i in world.ids}

    def step_time(self) -> tuple[int, float]:
        return self.next_step, self.world.step_time(self.next_step)

    def timeout(self) -> float:
        return WAIT_LOG_S

    def idle(self) -> None:
        if self.collecting is not None:
            self.rep.log.info("step %d: waiting for the commands of robots %s", self.collecting,
                              self.status().missing)

    def status(self) -> m.EnvStatus:
        """The step being collected and whose commands it waits for: the coordinator asks when a step is late.
        Made when asked, not kept up to date with every command (a sorted list of the team each time made a
        step's commands cost N^2)."""
        with self._lock:
            return m.EnvStatus(self.collecting, sorted(self.waiting))

    def on(self, key: str, msg: msgspec.Struct) -> bool:
        w = self.world
        if isinstance(msg, m.Topology):
            if msg.epoch <= w.epoch:
                return True
            w.epoch = msg.epoch
            for rid in [i for i in w.ids if i not in msg.ids]:
                w.remove(rid)
                self.cmds.pop(rid, None)
                with self._lock:
                    self.waiting.discard(rid)
                self.rep.log.info("robot %d left the world (chain epoch %d)", rid, msg.epoch)
        elif isinstance(msg, m.Tick):
            if msg.step != self.next_step or self.collecting is not None:
                self.rep.reject(*self.step_time(), key, f"tick {msg.step} while at step {self.next_step}")
                return True
            with self._lock:
                self.collecting, self.cmds, self.waiting = msg.step, {}, set(w.ids)
            self._publish_step(msg.step)
            if msg.step < self.steps:
                w.advance()  # the field does not wait for the robots: advance it while they compute
        elif isinstance(msg, m.Command):
            if why := self._check_command(msg):
                self.rep.reject(*self.step_time(), key, why)
                return True
            self.cmds[msg.id] = msg
            with self._lock:
                self.waiting.discard(msg.id)
        else:
            self.rep.reject(*self.step_time(), key, f"{type(msg).__name__} is not for the environment")
            return True
        if self.collecting is not None and (self.collecting == self.steps or len(self.cmds) == len(w.ids)):
            if self.collecting < self.steps:
                w.apply([self.cmds[i] for i in w.ids])
                if self.links is not None and w.links is not None:
                    self.links.put(m.encode(w.links))
            self.done.put(m.encode(m.EnvDone(step=self.collecting, t=w.step_time(self.collecting),
                                             commands=len(self.cmds))))
            with self._lock:
                self.next_step, self.collecting = self.collecting + 1, None
        return True

    def _publish_step(self, k: int) -> None:
        w = self.world
        truth, sensors = w.observe(k)
        self.truth.put(m.encode(truth))
        if w.field_due(k) or k == self.steps:
            self.field.put(m.encode(w.snapshot(k)))
        if w.flow_due(k):
            self.flow.put(m.encode(w.flow_snapshot(k)))
        if k < self.steps:
            for s in sensors:
                self.sensors[s.id].put(m.encode(s))

    def _check_command(self, c: m.Command) -> str | None:
        if self.collecting is None or c.step != self.collecting:
            return f"command of step {c.step} while {'idle' if self.collecting is None else f'at {self.collecting}'}"
        if c.id in self.cmds:
            return f"duplicate command of robot {c.id} for step {c.step}"
        if c.id not in self.waiting:  # (a set: the team's list, searched for every command, made a step N^2)
            return f"command from robot {c.id}, which is not running"
        return None


def run(sc: Scenario | None, params: BusParams, prefix: str = "plume", wait: float = JOIN_WAIT_S, resolve=None) -> int:
    keys = Keys(prefix)
    with Node(params) as node:
        handle_signals(node)
        welcome = join(node, keys, m.Hello(protocol=m.PROTOCOL, name="env"), wait)
        sc = resolve(welcome) if resolve is not None else sc
        world = World(sc)  # the flow is solved (or loaded from the cache) before we say we are ready
        rep = Reporter(node, keys, "env")
        part = EnvNode(world, node, keys, rep)
        node.listen(keys.inbox("env"), keys.wake("env"))
        for k in ("topology", "stop"):
            node.subscribe(keys(k))
        watch_coordinator(node, keys)
        node.serve(keys("status"), lambda _q: m.encode(part.status()))
        node.token(keys.alive("env"))
        rep.ready()
        rep.log.info("ready: %d robots, %d steps, grid %dx%d", len(world.ids), part.steps, world.grid.nx,
                     world.grid.ny)
        serve_forever(node, keys, rep, part)
        if world.clamped:
            rep.diag(*part.step_time(), "info", "commands capped", f"{world.clamped} at v_max")
        if world.held:
            rep.diag(*part.step_time(), "info", "robots held at the domain's edge", f"{world.held} robot steps")
        rep.publish_stats()
    return 0
