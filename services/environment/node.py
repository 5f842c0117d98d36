"""The field server on the bus: owns the World, answers each tick with truth and sensors, applies commands.

Per tick k: publish Truth(k) (and a FieldSnapshot when due) and Sensors(k) to each robot, wait until every
running robot's Command(k) is in, apply them together in robot order, advance the field, publish EnvDone(k).
"""

from __future__ import annotations

import queue

import msgspec

from schemas import messages as m
from schemas.keys import Keys
from schemas.scenario import Scenario
from schemas.validate import decode
from services.bus import PARENT_GONE, BusParams, Node
from services.environment.world import World
from services.runtime import Reporter

WAIT_LOG_S = 2.0
COORDINATOR_LOST = "@coordinator-lost"


def run(sc: Scenario, params: BusParams, prefix: str = "plume", world: World | None = None) -> int:
    keys = Keys(prefix)
    world = world or World(sc)  # the flow is solved (or loaded from the cache) before we join
    steps = sc.clock.steps
    with Node(params) as node:
        rep = Reporter(node, keys, "env")
        for k in (keys.tick, keys.stop, keys.topology, keys.all_cmds):
            node.subscribe(k)
        node.watch_liveliness(keys.alive("coordinator"),
                              lambda _k, alive: None if alive else node.inbox.put((COORDINATOR_LOST, b"")))
        status = {"step": None, "missing": []}
        node.serve(keys.env_status, lambda: msgspec.json.encode(status))
        node.token(keys.alive("env"))
        rep.ready()
        rep.log(f"ready: {len(world.ids)} robots, {steps} steps, grid {world.grid.nx}x{world.grid.ny}")
        next_step, collecting, cmds = 0, None, {}
        while True:
            try:
                key, data = node.inbox.get(timeout=WAIT_LOG_S)
            except queue.Empty:
                if collecting is not None:
                    missing = sorted(set(world.ids) - set(cmds))
                    rep.log(f"step {collecting}: waiting for the commands of robots {missing}")
                continue
            if key in (PARENT_GONE, COORDINATOR_LOST):
                rep.log(("plume-up" if key == PARENT_GONE else "the coordinator") + " is gone: stopping")
                break
            msg, why = decode(keys, key, data)
            t_now = world.step_time(next_step)
            if msg is None:
                rep.reject(next_step, t_now, key, why)
                continue
            if isinstance(msg, m.Stop):
                rep.log(f"stop at step {msg.step}: {msg.reason}")
                break
            if isinstance(msg, m.Topology):
                if msg.epoch <= world.epoch:
                    continue
                world.epoch = msg.epoch
                for rid in [i for i in world.ids if i not in msg.ids]:
                    world.remove(rid)
                    cmds.pop(rid, None)
                    rep.log(f"robot {rid} left the world (chain epoch {msg.epoch})")
            elif isinstance(msg, m.Tick):
                if msg.step != next_step or collecting is not None:
                    rep.reject(next_step, t_now, key, f"tick {msg.step} while at step {next_step}")
                    continue
                collecting, cmds = msg.step, {}
                _publish_step(node, keys, world, msg.step)
                if msg.step < steps:
                    world.advance()  # the field does not wait for the robots: advance it while they compute
            elif isinstance(msg, m.Command):
                why = _check_command(msg, collecting, cmds, world)
                if why:
                    rep.reject(next_step, t_now, key, why)
                    continue
                cmds[msg.id] = msg
            status["step"], status["missing"] = collecting, sorted(set(world.ids) - set(cmds))
            if collecting is not None and (collecting == steps or len(cmds) == len(world.ids)):
                if collecting < steps:
                    world.apply([cmds[i] for i in world.ids])
                node.put(keys.env_done, m.encode(m.EnvDone(step=collecting, t=world.step_time(collecting),
                                                           commands=len(cmds))))
                next_step, collecting = collecting + 1, None
        if world.clamped:
            rep.diag(next_step, world.step_time(next_step), "info", "commands capped", f"{world.clamped} at v_max")
        rep.publish_stats()
    return 0


def _publish_step(node: Node, keys: Keys, world: World, k: int) -> None:
    truth, sensors = world.observe(k)
    node.put(keys.truth, m.encode(truth))
    if world.field_due(k) or k == world.sc.clock.steps:
        node.put(keys.field, m.encode(world.snapshot(k)))
    if k < world.sc.clock.steps:
        for s in sensors:
            node.put(keys.sensors(s.id), m.encode(s))


def _check_command(c: m.Command, collecting: int | None, cmds: dict, world: World) -> str | None:
    if collecting is None or c.step != collecting:
        return f"command of step {c.step} while {'idle' if collecting is None else f'at step {collecting}'}"
    if c.id not in world.ids:
        return f"command from robot {c.id}, which is not running"
    if c.id in cmds:
        return f"duplicate command of robot {c.id} for step {c.step}"
    return None
