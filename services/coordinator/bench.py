"""`plume-bench`: benchmarks (not tests), each measuring its baseline in the same run.

  plume-bench field                      one field step, ours vs py-pde on the same grid, as a ratio
  plume-bench bus --robots 10,30,100     full co-simulation steps/s vs a bare barrier at each N
  plume-bench errors --robots 3,10,30    the paper's errors at the end of the run against N
  plume-bench bus --robots 10,30 --acl   ... and the same run again with access control, side by side
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from services.cli import Parser, guarded, positive_int
from services.errors import UsageError


def _robot_list(s: str) -> list[int]:
    try:
        out = [int(x) for x in s.split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not a comma-separated list of robot counts") from None
    if not out or min(out) < 1:
        raise argparse.ArgumentTypeError("robot counts must be at least 1")
    return out


def full_run_rate(n: int, steps: int, scenario: str, workdir: Path,
                  secure: bool = False) -> tuple[float, float, dict[str, float]]:
    """(steps per second, wall seconds, CPU ms per step by role) of the full co-simulation over `steps` steps.

    CPU per step is what each process used after joining the run (its Stats), divided by the steps; the
    router is this process (its CPU during the steps). `secure`: with plume-up's credentials and access control."""
    from schemas import messages as m  # noqa: PLC0415
    from schemas.keys import Keys  # noqa: PLC0415
    from schemas.scenario import load, with_overrides  # noqa: PLC0415
    from services import acl  # noqa: PLC0415
    from services.bus import free_port, open_router  # noqa: PLC0415
    from services.coordinator.supervise import Joined, router_limits, start_children, stop_children  # noqa: PLC0415

    base = load(scenario)
    sc = with_overrides(base, robots=n, t_end=base.clock.t_deploy + steps * base.clock.dt)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = Keys(f"bench{n}")
    out = workdir / f"bench-{n}{'-acl' if secure else ''}.mcap"
    t0 = time.monotonic()
    with (acl.run_access(acl.credentials_dir(out), keys.prefix, list(range(1, n + 1)), secure=secure) as access,
          open_router([endpoint], access.router + router_limits(n)) as node,
          open(out.with_suffix(".log"), "ab") as log):
        node.listen(keys.inbox("up"), keys.wake("up"))
        node.subscribe(keys("tick"))
        node.subscribe(keys("stop"))
        kids = start_children(sc, endpoint, keys.prefix, out, log, joined=Joined(node, keys))  # paced: 300 robots join
        marks: dict[int, float] = {}
        cpu0 = None
        try:
            while True:
                ev = node.recv(300)
                if ev is None:
                    raise RuntimeError(f"bench run with {n} robots stalled; see {out.with_suffix('.log')}")
                key, data = ev
                if key == keys("stop"):
                    if not m.decoder(m.Stop).decode(data).ok:
                        raise RuntimeError(f"bench run with {n} robots failed; see {out.with_suffix('.log')}")
                    break
                if key != keys("tick"):
                    continue
                marks[m.decoder(m.Tick).decode(data).step] = time.perf_counter()
                if cpu0 is None:
                    cpu0 = time.process_time()
            router_cpu = time.process_time() - cpu0
        finally:
            stop_children(kids)
    first = min(10, steps // 4)
    rate = (steps - first) / (marks[steps] - marks[first])
    return rate, time.monotonic() - t0, cpu_per_step(out, keys, steps, router_cpu)


def cpu_per_step(out: Path, keys, steps: int, router_cpu: float) -> dict[str, float]:
    from recordings.mcap_io import read_recording  # noqa: PLC0415
    from schemas import messages as m  # noqa: PLC0415

    rec = read_recording(out)
    per: dict[str, float] = {"router": router_cpu}
    for st in rec.decoded("stats", m.Stats):
        role = "robots" if st.source.startswith("robot-") else st.source
        per[role] = per.get(role, 0.0) + st.cpu_s - st.cpu_ready_s
    return {k: 1e3 * v / steps for k, v in per.items()}


def bare_barrier_rate(n: int, ticks: int) -> float:
    from schemas.keys import Keys  # noqa: PLC0415
    from services.bus import free_port, open_router  # noqa: PLC0415
    from services.coordinator.barrier import measure  # noqa: PLC0415

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router([endpoint]) as node:
        return measure(node, Keys(f"barrier{n}"), endpoint, n, ticks)


def bus(a: argparse.Namespace) -> int:
    from schemas.scenario import load  # noqa: PLC0415

    dt = load(a.scenario).clock.dt
    print(f"plume-bench bus: scenario {a.scenario}, {a.steps} steps per run, dt = {dt:g} s")
    acl_head = (f" | {'median steps/s: plain':>21} {'ACL':>6} {'ACL/plain':>9} | router CPU ms/step: plain, ACL"
                if a.acl else "")
    print(f"{'robots':>6} {'steps/s':>9} {'RTF':>6} {'barrier ticks/s':>16} {'step/barrier':>13} {'wall s':>7}"
          f"   CPU ms per step: env, robots (all), coordinator, router{acl_head}")
    with tempfile.TemporaryDirectory(prefix="plume-bench-") as tmp:
        for n in a.robots:
            barrier = bare_barrier_rate(n, a.steps)
            rate, wall, cpu = full_run_rate(n, a.steps, a.scenario, Path(tmp))
            where = ", ".join(f"{cpu.get(k, 0.0):.2f}" for k in ("env", "robots", "coordinator", "router"))
            with_acl = acl_columns(n, a, Path(tmp), (rate, wall, cpu)) if a.acl else ""
            print(f"{n:>6} {rate:>9.1f} {rate * dt:>6.2f} {barrier:>16.1f} {barrier / rate:>13.2f} {wall:>7.1f}"
                  f"   {where}{with_acl}", flush=True)
    return 0


def acl_columns(n: int, a: argparse.Namespace, workdir: Path, first: tuple) -> str:
    """The same run with plume-up's credentials and access control (services.acl), `a.pairs` times, interleaved
    with plain runs (the first is `first`) so that drift on a shared machine hits both alike; medians."""
    import statistics  # noqa: PLC0415

    plain, secure = [first], []
    for i in range(a.pairs):
        secure.append(full_run_rate(n, a.steps, a.scenario, workdir, secure=True))
        if i + 1 < a.pairs:
            plain.append(full_run_rate(n, a.steps, a.scenario, workdir))
    rp, ra = (statistics.median(r[0] for r in runs) for runs in (plain, secure))
    cp, ca = (statistics.median(r[2].get("router", 0.0) for r in runs) for runs in (plain, secure))
    return f" | {rp:>21.1f} {ra:>6.1f} {ra / rp:>9.2f} | {cp:.2f}, {ca:.2f}"


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog="plume-bench", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    sub.add_parser("field", help="one field step: ours vs py-pde", add_help=False)
    b = sub.add_parser("bus", help="co-simulation step rate vs a bare barrier")
    b.add_argument("--robots", type=_robot_list, default=[10, 30, 100], help="comma-separated N (default 10,30,100)")
    b.add_argument("--steps", type=positive_int, default=200, help="steps per run (default 200)")
    b.add_argument("--scenario", default="paper-multi")
    b.add_argument("--acl", action="store_true",
                   help="also run each N with access control (plume-up's default) and show both rates")
    b.add_argument("--pairs", type=positive_int, default=3, help="with --acl: plain/ACL run pairs per N (default 3)")
    e = sub.add_parser("errors", help="the paper's indices at the end of the run against N (plume-sim)")
    e.add_argument("--robots", type=_robot_list, default=[5, 10, 20, 30, 50, 100],
                   help="comma-separated N (default 5,10,20,30,50,100)")
    e.add_argument("--scenario", default="paper-multi")
    e.add_argument("--plot", type=Path, default=None, metavar="FILE.png", help="also draw both errors against N")
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["field"]:
        from services.environment.bench_field import main as field  # noqa: PLC0415

        return field(args[1:])
    a = p.parse_args(args)

    def body() -> int:
        if a.what == "errors":
            from services.coordinator.scaling import run  # noqa: PLC0415

            run(a.robots, a.scenario, a.plot)
            return 0
        if a.what != "bus":
            raise UsageError(f"unknown benchmark {a.what}")
        return bus(a)

    return guarded(body)
