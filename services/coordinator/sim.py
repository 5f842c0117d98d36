"""`plume-sim`: the whole scenario in one process, no bus: the reference the distributed run must equal.

It runs the same `World` and `AgentModel` step functions as `plume-env` and `plume-agent`, in the order the
bus imposes (DESIGN.md, "Determinism"): at step k every robot computes from Sensors(k) and its neighbours'
messages of step k - 1, then the world applies all commands in robot order and advances. Every message is
encoded to the bytes that would cross the bus and decoded back before use, and written to the same MCAP
channels as a distributed run.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import msgspec

from recordings.mcap_io import RecordingWriter
from recordings.meta import run_metadata
from recordings.views import ViewBuilder
from schemas import messages as m
from schemas.keys import Keys
from schemas.scenario import Scenario
from services.agent.model import AgentModel
from services.cli_common import Parser, add_scenario_args, guarded, scenario_from_args
from services.environment.world import World


@dataclass(frozen=True)
class SimResult:
    path: Path
    steps: int
    messages: int
    wall_s: float


def default_out(sc: Scenario, producer: str) -> Path:
    """recordings/<scenario>-<n>robots-<law>-<producer>-<UTC time>.mcap"""
    stamp = datetime.now().astimezone().strftime("%Y%m%d-%H%M%S")
    return Path("recordings") / f"{sc.name}-{sc.robots.count}robots-{sc.robots.control.law}-{producer}-{stamp}.mcap"


def _through_bus(kind: type, msg: msgspec.Struct) -> tuple[bytes, msgspec.Struct]:
    data = m.encode(msg)
    return data, m.decoder(kind).decode(data)


def run(sc: Scenario, out: Path, command: list[str] | None = None, progress: bool = False) -> SimResult:
    t0 = time.perf_counter()
    keys = Keys()
    world = World(sc)
    agents = {i: AgentModel(i, sc.robots.control, sc.clock.dt, sc.plume.k) for i in world.ids}
    for a in agents.values():
        a.set_topology(world.ids, 0)
    steps = sc.clock.steps
    out.parent.mkdir(parents=True, exist_ok=True)
    views = ViewBuilder.for_scenario(sc, keys)  # the Foxglove views, as the recorder writes them
    with RecordingWriter(out) as w:
        for name, rec in run_metadata(sc, "plume-sim", command).items():
            w.add_metadata(name, rec)

        def put(key: str, kind: type, msg: msgspec.Struct) -> msgspec.Struct:
            data, back = _through_bus(kind, msg)
            w.add(key, kind, data, round(msg.t * 1e9))
            for v in views.feed(back):
                w.add_raw(*v)
            return back

        inbox: dict[int, dict[int, m.NeighbourMsg]] = {i: {} for i in world.ids}
        for k in range(steps + 1):
            truth, sensors = world.observe(k)
            put(keys.truth, m.Truth, truth)
            if world.field_due(k) or k == steps:
                put(keys.field, m.FieldSnapshot, world.snapshot(k))
            if k == steps:
                break
            nxt: dict[int, dict[int, m.NeighbourMsg]] = {i: {} for i in world.ids}
            cmds = []
            for reading in sensors:
                s = put(keys.sensors(reading.id), m.Sensors, reading)
                agent = agents[s.id]
                cmd, outs = agent.step(s, {j: inbox[s.id][j] for j in agent.expects(k)})
                cmds.append(put(keys.cmd(s.id), m.Command, cmd))
                for o in outs:
                    nxt[o.receiver][o.sender] = put(keys.to(o.sender, o.receiver), m.NeighbourMsg, o)
            world.apply(cmds)
            world.advance()
            inbox = nxt
            if progress and k % 100 == 0:
                print(f"\rt = {world.step_time(k):6.2f} s  step {k}/{steps}", end="", file=sys.stderr, flush=True)
        for v in views.finish():
            w.add_raw(*v)
        if progress:
            print(file=sys.stderr)
        n = sum(w.counts.values())
    return SimResult(out, steps, n, time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog="plume-sim", description="Run a scenario in one process (no bus) and record it to MCAP: "
                                             "the reference that the distributed run must reproduce exactly.")
    add_scenario_args(p, required=True)
    p.add_argument("--out", "-o", type=Path, default=None, help="output .mcap (default under recordings/)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress line")
    a = p.parse_args(argv)

    def body() -> int:
        sc = scenario_from_args(a)
        out = a.out or default_out(sc, "sim")
        r = run(sc, out, command=["plume-sim", *(argv if argv is not None else sys.argv[1:])],
                progress=not a.quiet)
        print(f"wrote {r.path}: {r.steps} steps, {r.messages} messages, {r.wall_s:.1f} s")
        return 0

    return guarded(body)
