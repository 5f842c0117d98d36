"""`plume-up --robots N`: the whole co-simulation on this machine, one OS process per participant.

It opens the embedded Zenoh router (a session in router mode, listening on loopback), starts the recorder,
the coordinator, the environment and N robot processes as separate programs connected to it, shows a
progress bar from the clock's ticks, and prints a summary from the recording. Ctrl-C stops every child,
finishes the recording and exits 130; whatever happens, no child is left running.

With `--agents external` it starts all but the robots and prints what to run on the robots' hosts: each robot is
a `plume-agent --connect ENDPOINT --id I --config robot-I.json5` started elsewhere, the coordinator waits
`--join-timeout` seconds for them all.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

from schemas import messages as m
from schemas.keys import Keys
from schemas.scenario import Scenario
from services.cli_common import (
    EXIT_INTERRUPTED,
    Parser,
    UsageError,
    add_scenario_args,
    guarded,
    positive_float,
    positive_int,
    scenario_from_args,
)
from services.coordinator.faults import Injector, check_targets, parse_fault

CHILD_EXIT_WAIT_S = 20.0
EXIT_TERMINATED = 143
JOIN_WINDOW = 16  # processes started and not yet joined, at most (start_children)
JOIN_TIMEOUT_S = {"local": 120.0, "external": 300.0}  # the coordinator's wait for every participant
LIST_AGENTS_UP_TO = 6  # robots to run elsewhere: one line each up to this many, else a shell loop


class Terminated(KeyboardInterrupt):
    """SIGTERM: stop the run the way Ctrl-C does."""


def _terminate(signum: int, frame: object) -> None:
    raise Terminated


@dataclass
class Child:
    name: str
    proc: subprocess.Popen


@dataclass
class Run:
    """What plume-up saw of a run on its own (router) session."""

    last_step: int = -1
    stop: m.Stop | None = None
    diagnostics: list[m.Diagnostic] = field(default_factory=list)


class Joined:
    """The liveliness tokens plume-up's router session sees: who has joined the run (and who has left)."""

    def __init__(self, node, keys: Keys) -> None:
        self.keys = keys
        self.alive: set[str] = set()
        self.events: queue.SimpleQueue[tuple[str, bool]] = queue.SimpleQueue()
        node.watch_liveliness(keys.alive_all, self._on)

    def _on(self, key: str, alive: bool) -> None:  # on zenoh's thread: short
        (self.alive.add if alive else self.alive.discard)(key)
        self.events.put((key, alive))

    def has(self, name: str) -> bool:
        role, _, i = name.partition("-")
        return (self.keys.alive("robot", int(i)) if role == "robot" else self.keys.alive(name)) in self.alive

    def name_of(self, key: str) -> str:
        return key[len(self.keys.alive("")):].replace("/", "-")


def _spawn(name: str, module: str, args: list[str], log, env: dict) -> Child:
    proc = subprocess.Popen([sys.executable, "-m", module, *args], stdin=subprocess.DEVNULL, stdout=log,
                            stderr=subprocess.STDOUT, env=env, start_new_session=True)
    return Child(name, proc)


def start_children(sc: Scenario, endpoint: str, prefix: str, out: Path, log, extra: list[str] | None = None,
                   agents: bool = True, kids: list[Child] | None = None,
                   foxglove_port: int | None = None, joined: Joined | None = None) -> list[Child]:
    """Recorder, coordinator, environment, robots; all but the coordinator ask the coordinator for the scenario.

    Children are appended to `kids` as they start, so an interrupt half-way still lets the caller stop them all.
    With `foxglove_port`, the recorder (which sees every message) also serves the views live on that port.
    With `joined`, a robot starts only while fewer than JOIN_WINDOW started processes have still to join: 300
    started at once on 2 cores starved each other (and the router's handshakes) past zenoh's 10 s open timeout,
    and two thirds of them exited before joining.
    """
    kids = [] if kids is None else kids
    first = len(kids)
    from services import acl  # noqa: PLC0415

    def bus(name: str) -> list[str]:  # each process its own credentials (services.acl), or --insecure
        return ["--connect", endpoint, "--prefix", prefix, *acl.child_args(acl.credentials_dir(out), name)]

    env = {**os.environ, "PYTHONUNBUFFERED": "1", "PLUME_PARENT_PID": str(os.getpid())}
    sc_file = out.with_suffix(".scenario.json")
    sc_file.write_bytes(msgspec.json.encode(sc))
    live = [] if foxglove_port is None else ["--foxglove-port", str(foxglove_port)]
    kids.append(_spawn("recorder", "recordings", ["--out", str(out), *live, *bus("recorder")], log, env))
    kids.append(_spawn("coordinator", "services.coordinator",
                       ["--scenario-json", str(sc_file), *bus("coordinator"), *(extra or [])], log, env))
    kids.append(_spawn("env", "services.environment", bus("env"), log, env))
    coordinator = kids[first + 1]

    def joining() -> int:
        return sum(k.proc.poll() is None and not joined.has(k.name) for k in kids[first:])  # type: ignore[union-attr]

    for i in range(1, sc.robots.count + 1 if agents else 1):
        while joined is not None and coordinator.proc.poll() is None and joining() >= JOIN_WINDOW:
            time.sleep(0.02)
        kids.append(_spawn(f"robot-{i}", "services.agent", ["--id", str(i), *bus(f"robot-{i}")], log, env))
    return kids


def router_limits(robots: int) -> tuple[tuple[str, str], ...]:
    """Zenoh's router admits 1000 sessions and 100 handshakes in progress by default; a run needs one session per
    process (and spare ones: a live viewer, a test's client), and external agents may all connect at once."""
    want = robots + 64
    return (("transport/unicast/max_sessions", str(max(1000, want))),
            ("transport/unicast/accept_pending", str(max(100, want))))


def _raise_file_limit(robots: int) -> None:
    """The router holds a socket per process: lift the soft limit on open files (often 1024) as far as needed."""
    import resource  # noqa: PLC0415

    need = 2 * robots + 256
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= need:
        return
    new = need if hard == resource.RLIM_INFINITY else min(need, hard)
    resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
    if new < need:
        print(f"warning: open files are limited to {new} (ulimit -Hn); {robots} robots need about {need}",
              file=sys.stderr, flush=True)


def external_instructions(endpoint: str, robots: int, creds: Path, prefix: str, secure: bool,
                          join_timeout: float) -> str:
    """What to run on the robots' hosts, for `--agents external` (printed on stderr)."""
    import ipaddress  # noqa: PLC0415

    host = endpoint.split("/", 1)[1].rsplit(":", 1)[0].strip("[]")
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        ip = None
    connect, out = endpoint, [f"waiting up to {join_timeout:g} s for {robots} robot(s) to join (--join-timeout); "
                              "on the robots' host(s), with this project installed:"]
    if host == "localhost" or (ip is not None and ip.is_loopback):
        out.append(f"  NOTE: the router listens on {endpoint}, loopback only: another host cannot reach it; "
                   "run plume-up with --listen tcp/<an address of this host>:PORT")
    elif ip is not None and ip.is_unspecified:
        connect = endpoint.replace(host, "<an address of this host>", 1)
    tail = ("" if prefix == "plume" else f" --prefix {prefix}") + ("" if secure else " --insecure")
    if secure:
        out.append(f"  copy there the credentials of each robot it runs (secret; removed here when the run ends), "
                   f"e.g. scp {creds}/robot-{{1..{robots}}}.json5 HOST:")
        tail += " --config robot-{i}.json5"
    cmd = f"plume-agent --connect {connect} --id {{i}}{tail}"
    if robots <= LIST_AGENTS_UP_TO:
        out += [f"    {cmd.format(i=i)}" for i in range(1, robots + 1)]
    else:
        out.append(f"    for I in $(seq 1 {robots}); do {cmd.format(i='$I')} & done; wait")
    return "\n".join(out)


def stop_children(kids: list[Child], grace: float = CHILD_EXIT_WAIT_S) -> None:
    """Wait for children to leave on their own, then terminate, then kill: none is left behind."""
    end = time.monotonic() + grace
    for sig in (None, signal.SIGTERM, signal.SIGKILL):
        for k in kids:
            if k.proc.poll() is None and sig is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(k.proc.pid, sig)
        for k in kids:
            with contextlib.suppress(subprocess.TimeoutExpired):
                k.proc.wait(timeout=max(0.1, end - time.monotonic()))
        if all(k.proc.poll() is not None for k in kids):
            return
        end = time.monotonic() + 3.0


def watch(node, keys: Keys, run: Run, kids: list[Child], sc: Scenario, progress: bool,
          injector: Injector | None = None, joined: Joined | None = None) -> None:
    """Follow the run until the coordinator exits; update the progress bar from the ticks."""
    from tqdm import tqdm  # noqa: PLC0415

    steps = sc.clock.steps
    coord = next(k for k in kids if k.name == "coordinator")
    bar = tqdm(total=steps, unit="step", disable=not progress, dynamic_ncols=True, file=sys.stderr,
               bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}]{postfix}")
    t_start, robots_in = None, 0
    try:
        while coord.proc.poll() is None or not node.inbox.empty():
            if injector is not None:
                injector.poll()
            while joined is not None and not joined.events.empty():  # external robots: who joins (or leaves early)
                key, alive = joined.events.get()
                if key.startswith(keys.alive("robot") + "/"):
                    robots_in += 1 if alive else -1
                    if alive or t_start is None:
                        bar.write(f"{joined.name_of(key)} {'joined' if alive else 'left'} "
                                  f"({robots_in} of {sc.robots.count})", file=sys.stderr)
            try:
                key, data = node.inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            kind = keys.kind_of(key)
            try:
                msg = m.decoder(kind).decode(data) if kind else None
            except msgspec.MsgspecError:
                continue
            if isinstance(msg, m.Tick):
                if injector is not None:
                    injector.on_time(msg.t)
                    for line in injector.log:
                        bar.write(f"fault: {line}", file=sys.stderr)
                    injector.log.clear()
                if t_start is None:
                    t_start = time.monotonic()
                    bar.set_description("running")
                run.last_step = msg.step
                bar.update(msg.step - bar.n)
                wall = time.monotonic() - t_start
                if wall > 0 and msg.step:
                    sps = msg.step / wall
                    bar.set_postfix_str(f"t={msg.t:.2f}s {sps:.0f} steps/s RTF {sps * sc.clock.dt:.2f}")
            elif isinstance(msg, m.Stop):
                run.stop = msg
            elif isinstance(msg, m.Diagnostic):
                run.diagnostics.append(msg)
                if msg.level == "error":
                    bar.write(f"{msg.source}: {msg.event}: {msg.detail}", file=sys.stderr)
    finally:
        bar.close()


def bus_counts(stats: list[m.Stats], recorded: dict[str, int], keys: Keys) -> tuple[int, int, list[str]]:
    """(published, recorded, keys that differ) over every key a participant published, except the Stats
    themselves (they carry the counts). Views the recorder derives are not bus traffic and are not counted."""
    stats_prefix = keys.stats("")
    published: dict[str, int] = {}
    for st in stats:
        for k, n in st.published.items():
            if not k.startswith(stats_prefix):
                published[k] = published.get(k, 0) + n
    differ = sorted(k for k, n in published.items() if recorded.get(k, 0) != n)
    return sum(published.values()), sum(recorded.get(k, 0) for k in published), differ


def summarise(out: Path, keys: Keys, wall_s: float) -> tuple[dict, str]:
    """(summary as data, the analysis table) from the recording alone: what each participant says it
    published (its Stats, the last message it sends; the recorder waits for all of them) against what the
    recorder wrote."""
    from recordings.analyze import analyze, table, to_dict  # noqa: PLC0415
    from recordings.mcap_io import read_recording  # noqa: PLC0415

    rec = read_recording(out)
    stats = [m.decoder(m.Stats).decode(data) for t in rec.topics if t.startswith(keys.stats(""))
             for _, data in rec.raw(t)]
    published, recorded, differ = bus_counts(stats, rec.topics, keys)
    lost = {i for t in rec.topics if t == keys.topology for _, data in rec.raw(t)
            for i in m.decoder(m.Topology).decode(data).lost}
    reporting = {st.source for st in stats}
    silent_lost = len({f"robot-{i}" for i in lost} - reporting)
    a = analyze(rec)
    d = to_dict(a)
    for e in ("tracking_error", "formation_error"):
        if d[e] is not None:
            d[e].pop("series", None)
    d.pop("metadata", None)
    return ({"recording": str(out), "published": published, "recorded": recorded, "differ": differ,
             "participants_reporting": len(stats), "robots_lost": silent_lost, "wall_s": round(wall_s, 2),
             "analysis": d}, table(a))


def print_summary(s: dict, text: str) -> None:
    same = "equal" if s["published"] == s["recorded"] else f"MISMATCH on {', '.join(s['differ'][:5])}"
    print(text)
    print(f"messages    published {s['published']}, recorded {s['recorded']} ({same})")
    print(f"wall time   {s['wall_s']:.1f} s")


FOXGLOVE_PORT = 8765  # Foxglove's default


def _unwritable(out: Path) -> str:
    """Why the recording (and the .log beside it) cannot be created in out's folder; '' if it can."""
    import tempfile  # noqa: PLC0415

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out.parent, prefix=".plume-up-"):
            return ""
    except OSError as e:
        return e.strerror or str(e)


def main(argv: list[str] | None = None) -> int:
    p = Parser(prog="plume-up", description="Run the co-simulation on this machine: embedded Zenoh router, "
                                            "coordinator, environment, one process per robot, recorder.")
    p.add_argument("--robots", "-n", type=positive_int, required=True, metavar="N")
    p.add_argument("--agents", choices=["local", "external"], default="local",
                   help="local: start the N robot processes here (default); external: start the rest, print what "
                        "to run on the robots' hosts and wait for N plume-agent processes to join")
    p.add_argument("--join-timeout", type=positive_float, default=None, metavar="S",
                   help=f"seconds the coordinator waits for every participant (default {JOIN_TIMEOUT_S['local']:g}, "
                        f"with --agents external {JOIN_TIMEOUT_S['external']:g})")
    add_scenario_args(p, robots=False)
    p.add_argument("--out", "-o", type=Path, default=None, metavar="PATH.mcap",
                   help="recording (default recordings/<scenario>-<N>robots-<law>-up-<time>.mcap)")
    p.add_argument("--listen", default=None, metavar="ENDPOINT",
                   help="router endpoint (default tcp/127.0.0.1:<a free port>); another host's agents connect here")
    p.add_argument("--prefix", default="plume", help="key-expression prefix (default plume)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    g = p.add_argument_group("access control and TLS (see README, 'Access control')")
    g.add_argument("--insecure", action="store_true",
                   help="no credentials, no access control: for debugging (said on stderr and in the recording)")
    g.add_argument("--tls", action="store_true",
                   help="the router listens on TLS (default tls/127.0.0.1:<a free port>); needs the three files below")
    g.add_argument("--tls-cert", type=Path, default=None, metavar="PEM",
                   help="the router's certificate (chain); its names must include the --listen host")
    g.add_argument("--tls-key", type=Path, default=None, metavar="PEM", help="the router's private key")
    g.add_argument("--tls-ca", type=Path, default=None, metavar="PEM",
                   help="the CA that signed the router's certificate; every process is given it to check the router")
    p.add_argument("--on-robot-loss", choices=["heal", "abort"], default="heal",
                   help="heal: the chain closes over a lost robot and the run goes on (default); abort: it stops")
    p.add_argument("--fault", action="append", type=parse_fault, default=[], metavar="SPEC",
                   help="rehearse a fault: kill:robot-7@t=5, stop:robot-3@t=6,for=2, kill:env@t=4 (repeatable)")
    p.add_argument("--foxglove", action="store_true",
                   help=f"serve the Foxglove views live while the run goes on (ws://127.0.0.1:{FOXGLOVE_PORT})")
    p.add_argument("--foxglove-port", type=positive_int, default=None, metavar="P",
                   help=f"port of the live Foxglove view (default {FOXGLOVE_PORT}; implies --foxglove)")
    a = p.parse_args(argv)
    a.robots_count = a.robots
    a.tls_files = None
    if a.tls or a.tls_cert or a.tls_key or a.tls_ca:
        from services.acl import Tls  # noqa: PLC0415
        from services.bus import free_port  # noqa: PLC0415

        files = {"--tls-cert": a.tls_cert, "--tls-key": a.tls_key, "--tls-ca": a.tls_ca}
        if bad := [flag for flag, f in files.items() if f is None or not f.is_file()]:
            p.error(f"argument --tls: needs the files {', '.join(bad)}")
        if a.listen is not None and not a.listen.startswith("tls/"):
            p.error(f"argument --listen: with --tls the router listens on tls/HOST:PORT, not {a.listen}")
        a.listen = a.listen or f"tls/127.0.0.1:{free_port()}"
        a.tls_files = Tls(a.tls_cert, a.tls_key, a.tls_ca)
    elif a.listen is not None and a.listen.startswith("tls/"):
        p.error("argument --listen: a tls/ endpoint needs --tls --tls-cert PEM --tls-key PEM --tls-ca PEM")
    if a.insecure:
        from services.acl import INSECURE_WARNING  # noqa: PLC0415

        print(INSECURE_WARNING, file=sys.stderr, flush=True)
    if a.out is not None and (why := _unwritable(a.out)):
        p.error(f"argument --out/-o: cannot write {a.out}: {why}")
    if a.foxglove or a.foxglove_port is not None:
        from services.bus import port_free  # noqa: PLC0415

        a.foxglove_port = FOXGLOVE_PORT if a.foxglove_port is None else a.foxglove_port
        if a.foxglove_port > 65535 or not port_free("127.0.0.1", a.foxglove_port):
            p.error(f"argument --foxglove-port: port {a.foxglove_port} is in use or not a port")
    return guarded(lambda: up(a))


@contextlib.contextmanager
def _router(endpoint: str, inserts: tuple[tuple[str, str], ...]):
    """The embedded router. A link to a host that vanished (a cut cable) makes zenoh's close time out after about
    10 s (zenoh.ZError): the run is over by then, so say so and go on to the summary rather than lose it."""
    from services.bus import open_router  # noqa: PLC0415

    node = open_router([endpoint], inserts)
    try:
        yield node
    finally:
        try:
            node.close()
        except Exception as e:  # zenoh.ZError (only services.bus imports zenoh)
            print(f"warning: closing the router: {e}", file=sys.stderr, flush=True)


def up(a) -> int:
    from services.bus import check_endpoint, free_port, port_free  # noqa: PLC0415
    from services.coordinator.sim import default_out  # noqa: PLC0415

    name = a.scenario or ("paper-single" if a.robots_count == 1 else "paper-multi")
    a.robots = a.robots_count
    sc = scenario_from_args(a, name)
    if why := check_targets(a.fault, sc.robots.count):
        raise UsageError(why)
    external = a.agents == "external"
    if external and (far := [f for f in a.fault if f.target.startswith("robot-")]):
        raise UsageError(f"--fault {far[0]}: with --agents external the robots run elsewhere (plume-up can strike "
                         "env, coordinator or recorder)")
    join_timeout = a.join_timeout or JOIN_TIMEOUT_S[a.agents]
    _raise_file_limit(sc.robots.count)
    if a.listen is None:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
    else:
        try:
            endpoint = check_endpoint(a.listen)
        except Exception as e:
            raise UsageError(str(e)) from None
        host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
        busy = endpoint.startswith("tcp/") and not port_free(host.strip("[]"), int(port))
        if busy:
            raise UsageError(f"--listen {endpoint}: port {port} is in use")
    out = a.out or default_out(sc, "up")
    out.parent.mkdir(parents=True, exist_ok=True)
    keys = Keys(a.prefix)
    run = Run()
    t0 = time.monotonic()
    log_path = out.with_suffix(".log")
    interrupted = 0
    kids: list[Child] = []
    injector: Injector | None = None
    signal.signal(signal.SIGTERM, _terminate)
    from services import acl  # noqa: PLC0415

    with (acl.run_access(acl.credentials_dir(out), a.prefix, list(range(1, sc.robots.count + 1)),
                         secure=not a.insecure, tls=a.tls_files) as access,
          _router(endpoint, access.router + router_limits(sc.robots.count)) as node,
          open(log_path, "ab") as log):
        for k in (keys.tick, keys.stop, keys.diagnostics):
            node.subscribe(k)
        joined = Joined(node, keys)
        try:
            start_children(sc, endpoint, a.prefix, out, log, kids=kids, foxglove_port=a.foxglove_port,
                           extra=["--on-robot-loss", a.on_robot_loss, "--startup-timeout", f"{join_timeout:g}"],
                           agents=not external, joined=joined)
            if external:
                print(external_instructions(endpoint, sc.robots.count, access.directory, a.prefix, access.secure,
                                            join_timeout), file=sys.stderr, flush=True)
            injector = Injector(a.fault, {k.name: k.proc.pid for k in kids})
            watch(node, keys, run, kids, sc, progress=not a.no_progress, injector=injector,
                  joined=joined if external else None)
        except KeyboardInterrupt as e:
            interrupted = EXIT_TERMINATED if isinstance(e, Terminated) else EXIT_INTERRUPTED
            node.put(keys.stop, m.encode(m.Stop(step=max(run.last_step, 0), t=0.0, reason="interrupted", ok=False)))
        finally:
            if injector is not None:
                injector.resume_all()
            stop_children(kids)
        wall = time.monotonic() - t0
    out.with_suffix(".scenario.json").unlink(missing_ok=True)
    if interrupted:
        print(f"interrupted: recording finished in {out}; logs in {log_path}", file=sys.stderr)
        return interrupted
    ok = run.stop is not None and run.stop.ok
    if not ok:
        reason = run.stop.reason if run.stop else "the coordinator exited without stopping the run"
        print(f"run failed: {reason}; recording in {out}, logs in {log_path}", file=sys.stderr)
        return 3
    s, text = summarise(out, keys, wall)
    expected = sc.robots.count + 2 - s["robots_lost"]  # robots still running, environment, coordinator
    if s["participants_reporting"] < expected:
        s["differ"].append(f"{expected - s['participants_reporting']} participants sent no counts")
        s["recorded"] = -1
    if a.json:
        print(msgspec.json.encode(s).decode())
    else:
        print_summary(s, text)
    return 0 if s["published"] == s["recorded"] and not s["differ"] else 4
