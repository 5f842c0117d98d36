"""One robot on the bus: its own sensors and its neighbours' messages in, its command and messages out.

Robot i subscribes only to robot/i/sensors, robot/*/to/i and the clock's topology and stop keys; it
publishes only robot/i/cmd and robot/i/to/j for its current neighbours j. Step k is computed from
Sensors(k) and exactly the neighbour messages of step k-1 the law expects; anything else waits or is refused.
"""

from __future__ import annotations

import queue

from schemas import messages as m
from schemas.keys import Keys
from schemas.scenario import Scenario
from schemas.validate import decode
from services.agent.model import AgentModel
from services.bus import PARENT_GONE, BusParams, Node
from services.runtime import Reporter

WAIT_LOG_S = 2.0


class Mailbox:
    """Sensors and neighbour messages held by step until the step that uses them."""

    def __init__(self) -> None:
        self.sensors: dict[int, m.Sensors] = {}
        self.neigh: dict[int, dict[int, m.NeighbourMsg]] = {}

    def offer(self, msg: m.Sensors | m.NeighbourMsg, next_step: int, model: AgentModel) -> str | None:
        """Keep msg if it can still be used; else say why not."""
        if isinstance(msg, m.Sensors):
            if msg.step < next_step:
                return f"sensors of past step {msg.step}"
            if msg.step in self.sensors:
                return f"duplicate sensors of step {msg.step}"
            self.sensors[msg.step] = msg
            return None
        if msg.step < next_step - 1:
            return f"neighbour message of past step {msg.step}"
        if msg.sender not in model.neighbours:
            return f"message from robot {msg.sender}, which is not a neighbour"
        box = self.neigh.setdefault(msg.step, {})
        if msg.sender in box:
            return f"duplicate message from robot {msg.sender} for step {msg.step}"
        box[msg.sender] = msg
        return None

    def ready(self, k: int, model: AgentModel) -> bool:
        return k in self.sensors and model.expects(k) <= self.neigh.get(k - 1, {}).keys()

    def take(self, k: int, model: AgentModel) -> tuple[m.Sensors, dict[int, m.NeighbourMsg]]:
        box = self.neigh.pop(k - 1, {})
        return self.sensors.pop(k), {i: box[i] for i in model.expects(k)}

    def missing(self, k: int, model: AgentModel) -> list[str]:
        out = [] if k in self.sensors else ["its sensors"]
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
        node.token(keys.alive("robot", rid))
        rep.ready()
        box, k = Mailbox(), 0
        while True:
            try:
                key, data = node.inbox.get(timeout=WAIT_LOG_S)
            except queue.Empty:
                if k < steps:
                    rep.log(f"step {k}: waiting for {', '.join(box.missing(k, model))}")
                continue
            if key == PARENT_GONE:
                break
            msg, why = decode(keys, key, data)
            if msg is None:
                rep.reject(k, 0.0, key, why)
                continue
            if isinstance(msg, m.Stop):
                break
            if isinstance(msg, m.Topology):
                _retopologise(node, keys, model, msg, rid)
                continue
            if not isinstance(msg, m.Sensors | m.NeighbourMsg):
                rep.reject(k, 0.0, key, f"{type(msg).__name__} is not for a robot")
                continue
            why = box.offer(msg, k, model)
            if why:
                rep.reject(k, msg.t, key, why)
                continue
            while box.ready(k, model):
                cmd, outs = model.step(*box.take(k, model))
                node.put(keys.cmd(rid), m.encode(cmd))
                for out in outs:
                    node.put(keys.to(rid, out.receiver), m.encode(out))
                k += 1
        rep.publish_stats()
    return 0


def _retopologise(node: Node, keys: Keys, model: AgentModel, msg: m.Topology, rid: int) -> None:
    """The chain healed: from now on publish only to the new neighbours."""
    if rid not in msg.ids:
        return
    old = set(model.neighbours)
    model.set_topology(msg.ids, msg.step)
    for j in old - set(model.neighbours):
        node.drop_publisher(keys.to(rid, j))
