"""One robot on the bus: its own sensors and its neighbours' messages in, its command and messages out.

Robot i subscribes only to robot/i/sensors, robot/*/to/i and the clock's topology and stop keys; it
publishes only robot/i/cmd and robot/i/to/j for its current neighbours j. Step k is computed from
Sensors(k) and exactly the neighbour messages of step k-1 the law expects, with the chain (Topology epoch)
the environment ran step k with. Anything else waits, or is refused, counted and logged: a message that
cannot be decoded, of the wrong type, with non-finite numbers or a position outside the domain, of a step
that cannot be the next, a duplicate, or from a robot that is not a neighbour.
"""

from __future__ import annotations

import queue

from schemas import messages as m
from schemas.keys import Keys
from schemas.scenario import Domain, Scenario
from schemas.validate import decode
from services.agent.model import AgentModel
from services.bus import PARENT_GONE, BusParams, Node
from services.runtime import Reporter

WAIT_LOG_S = 2.0
COORDINATOR_LOST = "@coordinator-lost"


class Mailbox:
    """Sensors and neighbour messages held by step until the step that uses them."""

    def __init__(self, domain: Domain) -> None:
        self.domain = domain
        self.sensors: dict[int, m.Sensors] = {}
        self.neigh: dict[int, dict[int, m.NeighbourMsg]] = {}

    def offer(self, msg: m.Sensors | m.NeighbourMsg, next_step: int, model: AgentModel) -> str | None:
        """Keep msg if it can be used; else say why not.

        Sensors of step k come only after this robot's command of step k - 1 (the environment needs it), so
        only the next step's sensors are acceptable; a neighbour's message can be of step k - 1 or k."""
        if isinstance(msg, m.Sensors):
            if msg.step != next_step:
                return f"sensors of step {msg.step} while at step {next_step}"
            if msg.step in self.sensors:
                return f"duplicate sensors of step {msg.step}"
            if not self.domain.contains(msg.x):
                return f"sensors at {list(msg.x)}, outside the domain"
            self.sensors[msg.step] = msg
            return None
        if msg.step not in (next_step - 1, next_step):
            return f"neighbour message of step {msg.step} while at step {next_step}"
        if msg.sender not in model.neighbours_at(msg.step):
            return f"message from robot {msg.sender}, which is not a neighbour at step {msg.step}"
        box = self.neigh.setdefault(msg.step, {})
        if msg.sender in box:
            return f"duplicate message from robot {msg.sender} for step {msg.step}"
        box[msg.sender] = msg
        return None

    def ready(self, k: int, model: AgentModel, epoch: int) -> bool:
        s = self.sensors.get(k)
        return s is not None and s.epoch <= epoch and model.expects(k) <= self.neigh.get(k - 1, {}).keys()

    def take(self, k: int, model: AgentModel) -> tuple[m.Sensors, dict[int, m.NeighbourMsg]]:
        box = self.neigh.pop(k - 1, {})
        return self.sensors.pop(k), {i: box[i] for i in model.expects(k)}

    def missing(self, k: int, model: AgentModel, epoch: int) -> list[str]:
        s = self.sensors.get(k)
        out = ["its sensors"] if s is None else [f"the chain of epoch {s.epoch}"] if s.epoch > epoch else []
        have = self.neigh.get(k - 1, {})
        out += [f"robot {i}'s message of step {k - 1}" for i in sorted(model.expects(k)) if i not in have]
        return out


def run(sc: Scenario, rid: int, params: BusParams, prefix: str = "plume") -> int:
    keys = Keys(prefix)
    model = AgentModel(rid, sc.robots.control, sc.clock.dt, sc.plume.k)
    model.set_topology(list(range(1, sc.robots.count + 1)), 0)
    steps = sc.clock.steps
    with Node(params) as node:
        rep = Reporter(node, keys, f"robot-{rid}")
        for k in (keys.sensors(rid), keys.inbox(rid), keys.topology, keys.stop):
            node.subscribe(k)
        node.watch_liveliness(keys.alive("coordinator"),
                              lambda _k, alive: None if alive else node.inbox.put((COORDINATOR_LOST, b"")))
        node.token(keys.alive("robot", rid))
        rep.ready()
        box, k, epoch = Mailbox(sc.domain), 0, 0
        while True:
            try:
                key, data = node.inbox.get(timeout=WAIT_LOG_S)
            except queue.Empty:
                if k < steps:
                    rep.log(f"step {k}: waiting for {', '.join(box.missing(k, model, epoch))}")
                continue
            if key == PARENT_GONE:
                break
            if key == COORDINATOR_LOST:
                rep.log("the coordinator is gone: stopping")
                break
            msg, why = decode(keys, key, data)
            if msg is None:
                rep.reject(k, 0.0, key, why)
                continue
            if isinstance(msg, m.Stop):
                break
            if isinstance(msg, m.Topology):
                if msg.epoch <= epoch:
                    continue
                if rid not in msg.ids:
                    rep.log(f"dropped from the chain at step {msg.step} (epoch {msg.epoch}): leaving")
                    break
                model.set_topology(msg.ids, msg.step)
                epoch = msg.epoch
            elif not isinstance(msg, m.Sensors | m.NeighbourMsg):
                rep.reject(k, 0.0, key, f"{type(msg).__name__} is not for a robot")
                continue
            elif why := box.offer(msg, k, model):
                rep.reject(k, msg.t, key, why)
                continue
            while box.ready(k, model, epoch):
                cmd, outs = model.step(*box.take(k, model))
                for out in outs:  # neighbours first: once the environment has our command, they have these
                    node.put(keys.to(rid, out.receiver), m.encode(out))
                node.put(keys.cmd(rid), m.encode(cmd))
                k += 1
        rep.publish_stats()
    return 0
