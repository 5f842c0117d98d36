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

    def __init__(self, domain: Domain, robots: int) -> None:
        self.domain, self.robots = domain, robots
        self.sensors: dict[int, m.Sensors] = {}
        self.neigh: dict[int, dict[int, m.NeighbourMsg]] = {}

    def offer(self, msg: m.Sensors | m.NeighbourMsg, next_step: int, model: AgentModel) -> str | None:
        """Keep msg if it can be used; else say why not.

        Sensors of step k come only after this robot's command of step k - 1 (the environment needs it), so
        only the next step's sensors are acceptable; a neighbour's message can be of step k - 1 or k. Whether
        its sender is a neighbour is decided when the step that uses it is taken (`take`), with the chain in
        force then: a new neighbour's message may arrive before the Topology that makes it one."""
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
        if not 1 <= msg.sender <= self.robots or msg.sender == model.robot_id:
            return f"message from robot {msg.sender}, which is not a robot of this run"
        box = self.neigh.setdefault(msg.step, {})
        if msg.sender in box:
            return f"duplicate message from robot {msg.sender} for step {msg.step}"
        box[msg.sender] = msg
        return None

    def ready(self, k: int, model: AgentModel, epoch: int) -> bool:
        s = self.sensors.get(k)
        return s is not None and s.epoch <= epoch and model.expects(k) <= self.neigh.get(k - 1, {}).keys()

    def take(self, k: int, model: AgentModel) -> tuple[m.Sensors, dict[int, m.NeighbourMsg], list[m.NeighbourMsg]]:
        """Step k's inputs, and the messages of step k - 1 from robots that are not neighbours (to refuse)."""
        box = self.neigh.pop(k - 1, {})
        want = model.expects(k)
        strangers = [msg for i, msg in box.items() if i not in want and i not in model.neighbours_at(k - 1)]
        return self.sensors.pop(k), {i: box[i] for i in want}, strangers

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
        box, k, epoch = Mailbox(sc.domain, sc.robots.count), 0, 0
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
            t_k = sc.clock.t_deploy + k * sc.clock.dt
            if msg is None:
                rep.reject(k, t_k, key, why)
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
                rep.reject(k, t_k, key, f"{type(msg).__name__} is not for a robot")
                continue
            elif why := box.offer(msg, k, model):
                rep.reject(k, msg.t, key, why)
                continue
            while box.ready(k, model, epoch):
                sensors, inbox, strangers = box.take(k, model)
                for s in strangers:
                    rep.reject(k, t_k, keys.to(s.sender, rid), f"message from robot {s.sender}, which is not a "
                                                               f"neighbour at step {s.step}")
                cmd, outs = model.step(sensors, inbox)
                for out in outs:  # neighbours first: once the environment has our command, they have these
                    node.put(keys.to(rid, out.receiver), m.encode(out))
                node.put(keys.cmd(rid), m.encode(cmd))
                k += 1
        rep.publish_stats()
    return 0
