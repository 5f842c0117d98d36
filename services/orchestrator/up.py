"""`plume-up --robots N`: the whole co-simulation on this machine, one OS process per participant.

It opens the embedded Zenoh router (a session in router mode, listening on loopback), starts the recorder, the
coordinator, the environment and N robot processes as separate programs connected to it
(`services.orchestrator.supervise`), shows a progress bar from the clock's ticks, and prints a summary from the
recording (`services.orchestrator.summary`). Ctrl-C stops every child, finishes the recording and exits 130;
whatever happens, no child is left running.

With `--agents external` it starts all but the robots and prints what to run on the robots' hosts: each robot is
a `plume-agent --connect ENDPOINT --id I --config robot-I.json5` started elsewhere (or a program of the user's
that speaks the wire protocol); the coordinator waits `--join-timeout` seconds for them all.

Before it starts anything it loads the scenario and builds every robot's controller with its parameters, as
plume-sim does (`services.agent.robot.make_robots`): a mistake there is plume-sim's line, exit 2. A participant
that exits before it has joined ends the run at once, naming it (`supervise.left_early`). From Python::

    from services.orchestrator.up import UpOptions, up
    r = up(UpOptions(robots=3, scenario="paper-multi", duration=2.0, out="up.mcap"))
    r.ok, r.recording, r.summary["published"], r.summary["analysis"]["tracking_error"]

`main` is `UpOptions.from_args`, `up` and `report` (what plume-up prints at the end).
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from schemas import messages as m
from schemas.keys import Keys, robot_id
from schemas.scenario import Scenario, with_overrides
from services.cli import (
    Parser,
    add_scenario_args,
    default_out,
    guarded,
    positive_float,
    positive_int,
    scenario_from_args,
    unwritable,
)
from services.coordinator import HEAL, POLICIES
from services.errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_LOST, EXIT_TERMINATED, EXIT_USAGE, UsageError
from services.node import serve_flush
from services.orchestrator.faults import Fault, Injector, check_targets, parse_fault
from services.orchestrator.logs import LogDigest
from services.orchestrator.options import AGENTS, JOIN_TIMEOUT_PER_ROBOT_S, JOIN_TIMEOUT_S, UpOptions, UpResult
from services.orchestrator.supervise import (
    Child,
    Joined,
    LeftEarly,
    exit_status,
    external_instructions,
    last_words,
    raise_file_limit,
    router_limits,
    start_children,
    stop_children,
)
from services.orchestrator.watch import Watched, watch
from services.recorder.live import DEFAULT_PORT as FOXGLOVE_PORT

LEFT_EARLY_GRACE_S = 1.0  # a participant left before the run started: the others' time to leave, then after SIGTERM


class Terminated(KeyboardInterrupt):
    """SIGTERM: stop the run the way Ctrl-C does."""


def _terminate(signum: int, frame: object) -> None:
    raise Terminated


def parser() -> Parser:
    p = Parser(prog="plume-up", description="Run the co-simulation on this machine: embedded Zenoh router, "
                                            "coordinator, environment, one process per robot, recorder.")
    p.add_argument("--robots", "-n", type=positive_int, required=True, metavar="N")
    p.add_argument("--agents", choices=AGENTS, default="local",
                   help="local: start the N robot processes here (default); external: start the rest, print what "
                        "to run on the robots' hosts and wait for N robots to join")
    p.add_argument("--join-timeout", type=positive_float, default=None, metavar="S",
                   help=f"seconds the coordinator waits for every participant (default {JOIN_TIMEOUT_S['local']:g}, "
                        f"with --agents external {JOIN_TIMEOUT_S['external']:g}; at least "
                        f"{JOIN_TIMEOUT_PER_ROBOT_S:g} s per robot)")
    add_scenario_args(p, robots=False)
    p.add_argument("--real-time", type=positive_float, default=None, metavar="FACTOR",
                   help="pace the clock to wall time: FACTOR simulated seconds per second (1.0: real time), for "
                        "hardware in the loop; a step that cannot keep pace is a diagnostic")
    p.add_argument("--out", "-o", type=Path, default=None, metavar="PATH.mcap",
                   help="recording (default recordings/<scenario>-<N>robots-<controller>-up-<time>.mcap)")
    p.add_argument("--force", "-f", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="router endpoint (default tcp/127.0.0.1:<a free port>); another host's agents connect here")
    p.add_argument("--prefix", default="plume", help="key-expression prefix (default plume)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    g = p.add_argument_group("access control and TLS (see docs/faults.md)")
    g.add_argument("--insecure", action="store_true",
                   help="no credentials, no access control: for debugging (said on stderr and in the recording)")
    g.add_argument("--tls", action="store_true",
                   help="the router listens on TLS (default tls/127.0.0.1:<a free port>); needs the three files below")
    g.add_argument("--tls-cert", type=Path, default=None, metavar="PEM",
                   help="the router's certificate (chain); its names must include the --listen host")
    g.add_argument("--tls-key", type=Path, default=None, metavar="PEM", help="the router's private key")
    g.add_argument("--tls-ca", type=Path, default=None, metavar="PEM",
                   help="the CA that signed the router's certificate; every process is given it to check the router")
    p.add_argument("--on-robot-loss", choices=POLICIES, default=HEAL,
                   help="heal: the chain closes over a lost robot and the run goes on (default); abort: it stops")
    p.add_argument("--fault", action="append", type=parse_fault, default=[], metavar="SPEC",
                   help="rehearse a fault: kill:robot-7@t=5, stop:robot-3@t=6,for=2, kill:env@t=4 (repeatable)")
    p.add_argument("--foxglove", action="store_true",
                   help=f"serve the Foxglove views live while the run goes on (ws://127.0.0.1:{FOXGLOVE_PORT})")
    p.add_argument("--foxglove-port", type=positive_int, default=None, metavar="P",
                   help=f"port of the live Foxglove view (default {FOXGLOVE_PORT}; implies --foxglove)")
    return p


def main(argv: list[str] | None = None) -> int:
    p = parser()
    options = UpOptions.from_args(p.parse_args(argv))
    if options.out is not None and (why := unwritable(Path(options.out), options.force)):  # every recorder's rule
        print(f"error: {why}", file=sys.stderr)
        return EXIT_USAGE
    try:
        options.check()
    except UsageError as e:
        p.error(str(e))
    return guarded(lambda: up(options, show=True).status)


@contextlib.contextmanager
def _router(endpoint: str, inserts: tuple[tuple[str, str], ...]):
    """The embedded router. A link to a host that vanished (a cut cable) makes zenoh's close time out after about
    10 s: the run is over by then, so say so and go on to the summary rather than lose it."""
    from services.bus import open_router  # noqa: PLC0415

    node = open_router([endpoint], inserts)  # its Node initialises zenoh's logging (RUST_LOG)
    try:
        yield node
    finally:
        try:
            node.close()
        except Exception as e:  # zenoh.ZError (only services.bus imports zenoh)
            print(f"warning: closing the router: {e}", file=sys.stderr, flush=True)


def _endpoint(listen: str | None) -> str:
    """The router's endpoint: --listen as given (zenoh parses it when the router opens), else a free port."""
    from services.bus import free_port, port_free  # noqa: PLC0415

    if listen is None:
        return f"tcp/127.0.0.1:{free_port()}"
    proto, slash, rest = listen.partition("/")
    if not slash or not proto or not rest:
        raise UsageError(f"--listen {listen!r} is not an endpoint like tcp/127.0.0.1:7447")
    if proto == "tcp" and ":" in rest:
        host, port = rest.split("?", 1)[0].rsplit(":", 1)
        if port.isdigit() and 0 < int(port) < 65536 and not port_free(host.strip("[]"), int(port)):
            raise UsageError(f"--listen {listen}: port {port} is in use")
    return listen


@dataclass(frozen=True)
class _Plan:
    """What `up` derives from its options before it starts anything."""

    sc: Scenario
    faults: list[Fault]
    endpoint: str
    tls: Any
    out: Path
    join_timeout: float

    @property
    def log(self) -> Path:
        return self.out.with_suffix(".log")


def up(options: UpOptions, *, show: bool = False) -> UpResult:
    """Run the distributed co-simulation `plume-up` runs, with its options; what it printed last (the summary,
    or why the run failed) is printed only with `show`. UsageError (ScenarioError, ControllerError) for a
    mistake found before anything starts: the scenario, the options, a controller that cannot be built with its
    parameters (as plume-sim builds them, `services.agent.robot.make_robots`)."""
    options.check()
    if options.insecure:
        from services.acl import INSECURE_WARNING  # noqa: PLC0415

        print(INSECURE_WARNING, file=sys.stderr, flush=True)
    plan = _plan(options)
    run, wall, interrupted = _run(options, plan)
    result = _result(plan, run, wall, interrupted)
    if show:
        report(result, options.json)
    return result


def _plan(o: UpOptions) -> _Plan:
    """The scenario with the options applied, every robot's controller built once with its parameters (then
    dropped: the robots build their own), the faults checked, the router's endpoint, the recording's path."""
    from services.agent.controller import name_of  # noqa: PLC0415
    from services.agent.robot import make_robots  # noqa: PLC0415
    from services.environment.ocean_file import check as check_ocean  # noqa: PLC0415

    name = o.scenario or ("paper-single" if o.robots == 1 else "paper-multi")
    if o.controller is not None:
        o = dataclasses.replace(o, controller=name_of(o.controller))
    sc = scenario_from_args(o, name if isinstance(name, Scenario) else str(name))  # type: ignore[arg-type]
    sc = with_overrides(sc, robots=o.robots, settings={"clock.real_time": o.real_time} if o.real_time else None)
    check_ocean(sc)  # the current file and the land, as plume-sim checks them
    make_robots(sc, sc.robots.ids)
    faults = o.faults()
    if why := check_targets(faults, sc.robots.count):
        raise UsageError(why)
    if o.agents == "external" and (far := [f for f in faults if robot_id(f.target) is not None]):
        raise UsageError(f"--fault {far[0]}: with --agents external the robots run elsewhere (plume-up can strike "
                         "env, coordinator or recorder)")
    tls = None
    listen = o.listen
    if o.tls or o.tls_cert or o.tls_key or o.tls_ca:
        from services.acl import Tls  # noqa: PLC0415
        from services.bus import free_port  # noqa: PLC0415

        listen = listen or f"tls/127.0.0.1:{free_port()}"
        tls = Tls(Path(o.tls_cert), Path(o.tls_key), Path(o.tls_ca))  # type: ignore[arg-type]
    join_timeout = o.join_timeout or max(JOIN_TIMEOUT_S[o.agents], JOIN_TIMEOUT_PER_ROBOT_S * sc.robots.count)
    raise_file_limit(sc.robots.count)
    endpoint = _endpoint(listen)
    out = Path(o.out) if o.out is not None else default_out(sc, "up")
    out.parent.mkdir(parents=True, exist_ok=True)
    return _Plan(sc, faults, endpoint, tls, out, join_timeout)


def _run(o: UpOptions, plan: _Plan) -> tuple[Watched, float, int]:
    """Start the run's processes, follow it, stop them all: (what plume-up saw, wall seconds, the exit status of
    an interrupt or 0). `Watched.first_tick_at` and `stop_at` are made relative to the start here."""
    from services import acl  # noqa: PLC0415

    sc, out, keys = plan.sc, plan.out, Keys(o.prefix)
    external = o.agents == "external"
    run, t0, interrupted = Watched(), time.monotonic(), 0
    kids: list[Child] = []
    injector: Injector | None = None
    before = _on_sigterm(_terminate)
    try:
        with (acl.run_access(acl.credentials_dir(out), o.prefix, list(sc.robots.ids),
                             secure=not o.insecure, tls=plan.tls) as access,
              _router(plan.endpoint, access.router + router_limits(sc.robots.count)) as node,
              open(plan.log, "ab") as log):
            digest = LogDigest(plan.log)  # the terminal's view of the .log (services.orchestrator.logs)
            node.listen(keys.inbox("up"), keys.wake("up"))
            serve_flush(node, keys)  # every participant's last round trip: answered here, by the last to go
            for k in ("tick", "stop", "diagnostics"):
                node.subscribe(keys(k))
            joined = Joined(node, keys)
            try:
                extra = ["--on-robot-loss", o.on_robot_loss, "--startup-timeout", f"{plan.join_timeout:g}"]
                start_children(sc, plan.endpoint, o.prefix, out, log, kids=kids, foxglove_port=o.live_port,
                               extra=extra, agents=not external, joined=joined)
                if external:
                    print(external_instructions(plan.endpoint, sc.robots.count, access.directory, o.prefix,
                                                access.secure, plan.join_timeout), file=sys.stderr, flush=True)
                injector = Injector(plan.faults, {k.name: k.proc.pid for k in kids})
                watch(node, keys, run, kids, sc, progress=not o.no_progress, injector=injector, joined=joined,
                      external=external)
            except LeftEarly as e:
                run.left_early = str(e)
            except KeyboardInterrupt as e:
                interrupted = EXIT_TERMINATED if isinstance(e, Terminated) else EXIT_INTERRUPTED
                node.put(keys("stop"), m.encode(m.Stop(step=max(run.last_step, 0), t=0.0, reason="interrupted",
                                                       ok=False)))
            finally:
                _stop(node, keys, run, kids, injector, plan.log)
                digest.finish()
            wall = time.monotonic() - t0
            run.first_tick_at = None if run.first_tick_at is None else run.first_tick_at - t0
            run.stop_at = None if run.stop_at is None else run.stop_at - t0
    finally:
        _on_sigterm(before)
    out.with_suffix(".scenario.json").unlink(missing_ok=True)
    return run, wall, interrupted


def _stop(node, keys: Keys, run: Watched, kids: list[Child], injector: Injector | None, log: Path) -> None:
    """Stop every child. A run that never started (a participant left before it joined) stops the others at
    once: a Stop that says why, SIGTERM a second later, SIGKILL a second after that (not the 20 s of a run)."""
    if injector is not None:
        injector.resume_all()
    if not run.left_early:
        stop_children(kids)
        return
    run.left_early = _left_early_line(run.left_early, kids, log)
    node.put(keys("stop"), m.encode(m.Stop(step=0, t=0.0, reason=run.left_early, ok=False)))
    stop_children(kids, grace=LEFT_EARLY_GRACE_S, term_grace=LEFT_EARLY_GRACE_S)


def _left_early_line(name: str, kids: list[Child], log: Path) -> str:
    """`robot-2 exited before it joined the run (exit status 2): [robot-2] error: ...` (its last error line in
    the run's log, if it wrote one)."""
    kid = next(k for k in kids if k.name == name)
    code = kid.proc.poll()
    words = last_words(log, name)
    return (f"{name} exited before it joined the run ({exit_status(code) if code is not None else 'gone'})"
            + (f": {words}" if words else ""))


def _on_sigterm(handler):
    """SIGTERM stops the run as Ctrl-C does (in the main thread; elsewhere signals are not ours to take)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, handler) if handler is not None else None


def _result(plan: _Plan, run: Watched, wall: float, interrupted: int) -> UpResult:
    from services.orchestrator.summary import complete, expected_participants, phases, read, summarise  # noqa: PLC0415

    out, log = plan.out, plan.log
    if interrupted:
        return UpResult(out, log, None, interrupted, "interrupted")
    if run.left_early:
        return UpResult(out, log, None, EXIT_FAILED, run.left_early)
    if run.stop is None or not run.stop.ok:
        reason = run.stop.reason if run.stop else "the coordinator exited without stopping the run"
        return UpResult(out, log, None, EXIT_FAILED, reason)
    t0 = time.monotonic()
    s, text = summarise(read(out), expected_participants(plan.sc.robots.ids), wall)
    s["phases_s"] = phases(wall, run.first_tick_at, run.stop_at, time.monotonic() - t0)
    return UpResult(out, log, s, 0 if complete(s) else EXIT_LOST, "" if complete(s) else "messages missing", text)


def report(r: UpResult, as_json: bool = False) -> None:
    """What plume-up prints at the end: the summary (as JSON with `as_json`), or why the run failed (stderr)."""
    from services.orchestrator.summary import print_summary, to_json  # noqa: PLC0415

    if r.summary is None:
        if r.reason == "interrupted":
            print(f"interrupted: recording finished in {r.recording}; logs in {r.log}", file=sys.stderr)
        else:
            print(f"run failed: {r.reason}; recording in {r.recording}, logs in {r.log}", file=sys.stderr)
    elif as_json:
        print(to_json(r.summary))
    else:
        print_summary(r.summary, r.table)


if __name__ == "__main__":
    sys.exit(main())
