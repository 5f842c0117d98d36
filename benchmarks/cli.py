"""`plume-bench`: benchmarks (not tests), each measuring its baseline in the same run.

  plume-bench field                      one field step: ours (numba), ours (numpy, the reference), py-pde
  plume-bench bus --robots 10,30,100     full co-simulation steps/s vs our bare barrier and HELICS's, at each N
  plume-bench bus --robots 10,30 --acl   ... and the same run again with access control, side by side
  plume-bench memory --robots 30,100     PSS per process by role during a run
  plume-bench errors --robots 5,10,30    the paper's errors at the end of the run against N
  plume-bench versus --baseline DIR      plume-up and plume-sim wall times against another installation's, in turn
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from schemas.keys import robot_id
from services.cli import Parser, guarded, positive_int, robot_counts
from services.errors import UsageError
from services.tuning import BATCH, SCHEDULER_ENV


def pss_mib(pid: int) -> float | None:
    """Proportional set size of a process (MiB), from /proc/PID/smaps_rollup: shared pages (the Python, numpy and
    zenoh libraries every robot maps) are divided among the processes that share them, so it adds up."""
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


BASELINES_UP_TO = 300  # plume-bench bus: the empty barriers' largest N by default (--baselines-up-to)
LINEAR_BASE, LINEAR_AIM = 100, 1.5  # the largest N's CPU per robot-step against N = 100's: at most 1.5 (issue 29)


@dataclass
class FullRun:
    rate: float                 # steps per second over the steps after the first few
    wall: float                 # seconds from start to the end of the run
    cpu: dict[str, float]       # CPU ms per step by role (robots: all together)
    pss: dict[str, list[float]] = field(default_factory=dict)  # MiB by role, sampled half-way


def full_run_rate(n: int, steps: int, scenario: str, workdir: Path, secure: bool = False) -> FullRun:
    """Steps per second, wall seconds, CPU per step and PSS by role of the full co-simulation over `steps` steps.

    CPU per step is what each process used between two ticks (from /proc), divided by the steps between them; the
    router is this process. `secure`: with plume-up's credentials and access control."""
    from schemas import messages as m  # noqa: PLC0415
    from schemas.keys import Keys  # noqa: PLC0415
    from schemas.scenario import load, with_overrides  # noqa: PLC0415
    from services import acl  # noqa: PLC0415
    from services.bus import free_port, open_router  # noqa: PLC0415
    from services.node import serve_flush  # noqa: PLC0415
    from services.orchestrator.supervise import Joined, router_limits, start_children, stop_children  # noqa: PLC0415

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
        serve_flush(node, keys)
        node.subscribe(keys("tick"))
        node.subscribe(keys("stop"))
        kids = start_children(sc, endpoint, keys.prefix, out, log, joined=Joined(node, keys))  # paced: 300 robots join
        marks: dict[int, float] = {}
        first = min(10, steps // 4)
        cpu: dict[int, dict[str, float]] = {}
        pss: dict[str, list[float]] = {}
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
                k = m.decoder(m.Tick).decode(data).step
                marks[k] = time.perf_counter()
                if k in (first, steps):  # CPU of every process between these two ticks: the steps' own cost
                    cpu[k] = _cpu_by_role(kids)
                if k == steps // 2:
                    pss = {"router": [pss_mib(os.getpid()) or 0.0]}
                    for kid in kids:
                        role = "robot" if robot_id(kid.name) is not None else kid.name
                        if (v := pss_mib(kid.proc.pid)) is not None:
                            pss.setdefault(role, []).append(v)
        finally:
            stop_children(kids)
    rate = (steps - first) / (marks[steps] - marks[first])
    per_step = {role: 1e3 * (cpu[steps].get(role, 0.0) - v) / (steps - first) for role, v in cpu[first].items()}
    return FullRun(rate, time.monotonic() - t0, per_step, pss)


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (all its threads), from /proc/PID/stat."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


def _cpu_by_role(kids) -> dict[str, float]:
    """CPU seconds so far by role: each participant, the robots together, and this process (the router)."""
    out = {"router": _cpu_s(os.getpid())}
    for kid in kids:
        role = "robots" if robot_id(kid.name) is not None else kid.name
        out[role] = out.get(role, 0.0) + _cpu_s(kid.proc.pid)
    return out


def bare_barrier_rate(n: int, ticks: int) -> float:
    from benchmarks.barrier import measure  # noqa: PLC0415
    from schemas.keys import Keys  # noqa: PLC0415
    from services.bus import free_port, open_router  # noqa: PLC0415

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router([endpoint]) as node:
        return measure(node, Keys(f"barrier{n}"), endpoint, n, ticks)


def helics_rate(n: int, steps: int) -> float | None:
    """HELICS's empty star barrier with n + 1 federates (benchmarks.helics_barrier); None without helics."""
    from benchmarks.helics_barrier import helics_barrier_rate  # noqa: PLC0415

    try:
        return helics_barrier_rate(n, steps)
    except ImportError:
        return None


def _count(s: str) -> int:
    """A whole number, 0 or more (argparse's type for --baselines-up-to)."""
    if not s.isdigit():
        raise argparse.ArgumentTypeError(f"{s!r} is not a whole number, 0 or more")
    return int(s)


def _median(values: list[float]) -> float:
    import statistics  # noqa: PLC0415

    return statistics.median(values) if values else float("nan")


def bus(a: argparse.Namespace) -> int:
    """Each N: our bare barrier, HELICS's empty barrier and our full step, in turn, in the same run; then the full
    step's CPU per robot-step at the largest N against N = 100's (the first N's without 100): whether the cost
    grows linearly."""
    from schemas.scenario import load  # noqa: PLC0415

    dt = load(a.scenario).clock.dt
    print(f"plume-bench bus: scenario {a.scenario}, {a.steps} steps per run, dt = {dt:g} s; each N measures our "
          "bare barrier, HELICS's empty star barrier (1 + N federates, TCP core) and our full step in turn"
          f"{f' (the two barriers up to N = {a.baselines_up_to}, --baselines-up-to)' if a.baselines_up_to else ''}")
    acl_head = (f" | {'median steps/s: plain':>21} {'ACL':>6} {'ACL/plain':>9} | router CPU ms/step: plain, ACL"
                if a.acl else "")
    print(f"{'robots':>6} {'steps/s':>8} {'RTF':>5} {'x N':>7} {'CPU ms/robot-step':>17} {'vs first':>8} "
          f"{'barrier/s':>9} {'HELICS/s':>9} {'full/HELICS':>11} {'barrier/full':>12} {'wall s':>7}   "
          f"CPU ms per step: env, robots (all), coordinator, recorder, router{acl_head}")
    per_robot_at: dict[int, float] = {}  # N: CPU ms per robot-step
    helics_missing = False
    with tempfile.TemporaryDirectory(prefix="plume-bench-") as tmp:
        for n in a.robots:
            baselines = not a.baselines_up_to or n <= a.baselines_up_to
            barrier = bare_barrier_rate(n, a.steps) if baselines else None
            helics = None if a.no_helics or not baselines else helics_rate(n, a.steps)
            helics_missing |= baselines and not a.no_helics and helics is None
            run = full_run_rate(n, a.steps, a.scenario, Path(tmp))
            cpu = run.cpu
            where = ", ".join(f"{cpu.get(k, 0.0):.2f}" for k in ("env", "robots", "coordinator", "recorder",
                                                                   "router"))
            per_robot = sum(cpu.values()) / n  # every process's CPU, robots' and the rest's, per robot and step
            per_robot_at[n] = per_robot
            h = f"{helics:>9.1f} {run.rate / helics:>11.2f}" if helics else f"{'-':>9} {'-':>11}"
            b = f"{barrier:>9.1f}" if barrier else f"{'-':>9}"
            bf = f"{barrier / run.rate:>12.2f}" if barrier else f"{'-':>12}"
            with_acl = acl_columns(n, a, Path(tmp), run) if a.acl else ""
            print(f"{n:>6} {run.rate:>8.1f} {run.rate * dt:>5.2f} {run.rate * n:>7.0f} {per_robot:>17.3f} "
                  f"{per_robot / per_robot_at[a.robots[0]]:>8.2f} {b} {h} {bf} {run.wall:>7.1f}   {where}{with_acl}",
                  flush=True)
    if helics_missing:
        print("(HELICS is not installed: pip install 'plume-cosim[bench]')")
    base = LINEAR_BASE if LINEAR_BASE in per_robot_at else a.robots[0]
    if (top := max(per_robot_at)) > base:
        print(f"CPU per robot-step at N = {top} against N = {base}: {per_robot_at[top] / per_robot_at[base]:.2f} "
              f"(linear growth: 1.00; the aim: at most {LINEAR_AIM})")
    return 0


def memory(a: argparse.Namespace) -> int:
    """PSS per process by role, sampled half-way through a full run of each N (plume-up's processes)."""
    print(f"plume-bench memory: proportional set size (MiB, /proc/PID/smaps_rollup) half-way through a "
          f"{a.steps}-step run of {a.scenario}; shared libraries are counted once, divided among their users")
    print(f"{'robots':>6} {'robot (median)':>15} {'robots (all)':>13} {'env':>6} {'recorder':>9} "
          f"{'coordinator':>12} {'router':>7} {'total':>7}")
    with tempfile.TemporaryDirectory(prefix="plume-bench-") as tmp:
        for n in a.robots:
            pss = full_run_rate(n, a.steps, a.scenario, Path(tmp)).pss
            total = sum(sum(v) for v in pss.values())
            one = {k: _median(v) for k, v in pss.items()}
            print(f"{n:>6} {one.get('robot', float('nan')):>15.1f} {sum(pss.get('robot', [])):>13.0f} "
                  f"{one.get('env', float('nan')):>6.1f} {one.get('recorder', float('nan')):>9.1f} "
                  f"{one.get('coordinator', float('nan')):>12.1f} {one.get('router', float('nan')):>7.1f} "
                  f"{total:>7.0f}", flush=True)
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
    rp, ra = (statistics.median(r.rate for r in runs) for runs in (plain, secure))
    cp, ca = (statistics.median(r.cpu.get("router", 0.0) for r in runs) for runs in (plain, secure))
    return f" | {rp:>21.1f} {ra:>6.1f} {ra / rp:>9.2f} | {cp:.2f}, {ca:.2f}"


VERSUS_RUNS = {  # name: the issue's checks as it spells them (progress bars and all, into a file), --out added
    "sim": ["plume-sim", "--scenario", "paper-multi"],
    "up30": ["plume-up", "--robots", "30"],
    "up100": ["plume-up", "--robots", "100"],
    "cold30": ["plume-up", "--robots", "30"],  # an empty flow cache: the time to the first step
}


def _timed(argv: list[str], env: dict[str, str], cwd: Path) -> tuple[float, float | None]:
    """(wall seconds, seconds from start to the first step) of one run; a failed run is a usage error. The first
    step is when the coordinator's line "all N participants joined; running ..." reaches the .log beside the
    recording (plume-up writes every process's lines there as they come), watched while the run goes on."""
    import subprocess  # noqa: PLC0415

    out = cwd / f"run-{time.monotonic_ns()}.mcap"
    log = out.with_suffix(".log")
    t0 = time.monotonic()
    err_path = out.with_suffix(".err")
    with err_path.open("w") as err_file:  # a file, not a pipe: nobody reads a pipe while the run goes on
        p = subprocess.Popen([*argv, "--out", str(out)], env=env, cwd=cwd, stdout=subprocess.DEVNULL,
                             stderr=err_file)
    first, seen = None, 0
    while p.poll() is None:
        if first is None and log.exists():
            with log.open("rb") as f:
                f.seek(seen)
                chunk = f.read()
            if b"participants joined" in chunk:
                first = time.monotonic() - t0
            seen += chunk.rfind(b"\n") + 1
        time.sleep(0.02)
    wall = time.monotonic() - t0
    err = err_path.read_text(errors="replace")
    if p.returncode != 0:
        raise UsageError(f"{' '.join(argv)} exited {p.returncode}: {(err.strip().splitlines() or [''])[-1]}")
    for f in (out, log, err_path, out.with_suffix(".layout.json")):
        f.unlink(missing_ok=True)
    return wall, first


def versus(a: argparse.Namespace) -> int:
    """The issue's wall-time checks, this installation against `a.baseline` (another one's bin directory, e.g. a
    worktree of an older commit with its own venv), run in turn so that drift on a shared machine hits both alike;
    each with its own warm flow cache, but cold30, which starts from an empty one."""
    ours = Path(sys.executable).parent
    with contextlib.suppress(AttributeError, OSError):  # not on Linux: nothing to undo
        if os.sched_getscheduler(0) == os.SCHED_BATCH and os.environ.get(SCHEDULER_ENV, BATCH) == BATCH:
            # the commands start under a shell's policy, as the issue's check starts them, not under the
            # SCHED_BATCH this command put itself under (`batch_scheduling`)
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    for d in (a.baseline, ours):
        if not (d / "plume-up").exists():
            raise UsageError(f"{d} holds no plume-up: give --baseline the bin directory of an installation")
    print(f"plume-bench versus: ours {ours} against {a.baseline}; wall seconds, median of {a.repeat}; "
          "cold30: seconds from start to the first step with an empty flow cache")
    print(f"{'run':>6} {'baseline s':>11} {'ours s':>8} {'ours/baseline':>14}   command")
    with tempfile.TemporaryDirectory(prefix="plume-versus-") as tmp:
        root = Path(tmp)
        warm = {d: root / f"cache-{i}" for i, d in enumerate((a.baseline, ours))}
        for d, cache in warm.items():  # warm each cache (the flow) outside the timing
            _timed([str(d / "plume-sim"), "--scenario", "paper-multi", "--quiet", "--duration", "0.1"],
                   {**os.environ, "PLUME_CACHE_DIR": str(cache)}, root)
        for name in a.runs:
            argv = VERSUS_RUNS[name]
            times: dict[Path, list[float]] = {a.baseline: [], ours: []}
            starts: dict[Path, list[float]] = {a.baseline: [], ours: []}  # plume-up: start to the first step
            for _ in range(a.repeat):
                for d in (a.baseline, ours):
                    cache = root / f"cold-{time.monotonic_ns()}" if name == "cold30" else warm[d]
                    wall, first = _timed([str(d / argv[0]), *argv[1:]],
                                         {**os.environ, "PLUME_CACHE_DIR": str(cache)}, root)
                    if first is not None:
                        starts[d].append(first)
                    if name == "cold30" and first is None:  # its .log never said that the first step began
                        continue
                    times[d].append(first if name == "cold30" else wall)
            b, o = _median(times[a.baseline]), _median(times[ours])
            first_step = ""
            if name in ("up30", "up100") and starts[a.baseline] and starts[ours]:
                first_step = (f"   (first step after {_median(starts[a.baseline]):.1f} s and "
                              f"{_median(starts[ours]):.1f} s)")
            print(f"{name:>6} {b:>11.1f} {o:>8.1f} {o / b:>14.2f}   {' '.join(argv)}{first_step}", flush=True)
            if not (times[a.baseline] and times[ours]):
                print("       (nan: that installation's .log never said when its first step began)")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog="plume-bench", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    sub.add_parser("field", help="one field step: ours vs py-pde", add_help=False)
    b = sub.add_parser("bus", help="co-simulation step rate vs a bare barrier")
    b.add_argument("--robots", type=robot_counts, default=[10, 30, 100], help="comma-separated N (default 10,30,100)")
    b.add_argument("--steps", type=positive_int, default=200, help="steps per run (default 200)")
    b.add_argument("--scenario", default="paper-multi")
    b.add_argument("--acl", action="store_true",
                   help="also run each N with access control (plume-up's default) and show both rates")
    b.add_argument("--pairs", type=positive_int, default=3, help="with --acl: plain/ACL run pairs per N (default 3)")
    b.add_argument("--no-helics", action="store_true", help="leave HELICS's barrier out")
    b.add_argument("--baselines-up-to", type=_count, default=BASELINES_UP_TO, metavar="N",
                   help=f"measure the two empty barriers only for N up to this (default {BASELINES_UP_TO}; 0: "
                        "every N): their 1 + N processes each load zenoh or HELICS anew, minutes at N = 1000")
    mem = sub.add_parser("memory", help="PSS per process by role, half-way through a run")
    mem.add_argument("--robots", type=robot_counts, default=[30, 100], help="comma-separated N (default 30,100)")
    mem.add_argument("--steps", type=positive_int, default=200, help="steps per run (default 200)")
    mem.add_argument("--scenario", default="paper-multi")
    e = sub.add_parser("errors", help="the paper's indices at the end of the run against N (plume-sim)")
    e.add_argument("--robots", type=robot_counts, default=[5, 10, 20, 30, 50, 100],
                   help="comma-separated N (default 5,10,20,30,50,100)")
    e.add_argument("--scenario", default="paper-multi")
    e.add_argument("--plot", type=Path, default=None, metavar="FILE.png", help="also draw both errors against N")
    e.add_argument("--controller", action="append", default=[], metavar="NAME",
                   help="also run this controller beside the default paper one (repeatable), e.g. --controller arc")
    v = sub.add_parser("versus", help="plume-up and plume-sim wall times against another installation's")
    v.add_argument("--baseline", type=Path, required=True, metavar="BIN_DIR",
                   help="the bin directory of the installation to compare with (its plume-up, plume-sim)")
    v.add_argument("--runs", type=lambda s: s.split(","), default=list(VERSUS_RUNS),
                   help=f"comma-separated, of {','.join(VERSUS_RUNS)} (default all)")
    v.add_argument("--repeat", type=positive_int, default=1, help="runs of each, alternating (default 1)")
    args = sys.argv[1:] if argv is None else argv
    if args[:1] == ["field"]:
        from benchmarks.field import main as field  # noqa: PLC0415

        return field(args[1:])
    a = p.parse_args(args)

    def body() -> int:
        if a.what == "errors":
            from benchmarks.errors import run  # noqa: PLC0415

            run(a.robots, a.scenario, a.plot, controllers=a.controller)
            return 0
        if a.what == "memory":
            return memory(a)
        if a.what == "versus":
            if unknown := set(a.runs) - set(VERSUS_RUNS):
                raise UsageError(f"unknown run {', '.join(sorted(unknown))}: choose from {', '.join(VERSUS_RUNS)}")
            return versus(a)
        if a.what != "bus":
            raise UsageError(f"unknown benchmark {a.what}")
        return bus(a)

    return guarded(body)
