"""Starting and stopping a run's processes: one OS process per participant, none ever left behind.

`start_children` starts the recorder, the coordinator, the environment and the robots as separate programs
connected to the embedded router (robots in a window of `JOIN_WINDOW` joining at a time: 300 started at once on 2
cores starved each other past zenoh's open timeout); `stop_children` waits, then terminates, then kills. The
router's session and file limits are raised to fit the team. `external_instructions` is what `plume-up
--agents external` prints for the robots' hosts.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import msgspec

from schemas.keys import Keys, robot_name
from schemas.scenario import Scenario
from services.bus import CLIENT_RUNTIME
from services.errors import PROCESS_ENV, StartError
from services.orchestrator.launcher import Forked, Launcher

CHILD_EXIT_WAIT_S = 20.0  # how long the children of a run that ended may take to leave on their own, plus ...
CHILD_EXIT_WAIT_PER_PROCESS_S = 0.1  # ... this per process: 1000 robots leaving at once on 2 cores took 40 s
# Every participant computes on one thread: with a process per robot the cores are already shared, and BLAS threads
# (the flow solve, numpy) only contend for them (the steady solve took 1.5x the CPU with OpenBLAS's threads).
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
JOIN_WINDOW = 16  # processes started and not yet joined, at most (start_children)
LIST_AGENTS_UP_TO = 6  # robots to run elsewhere: one line each up to this many, else a shell loop
LAUNCHER = "launcher"  # the Child that forks the robots (launcher.py): a process of the run, not a participant


@dataclass
class Child:
    name: str
    proc: subprocess.Popen | Forked


class Joined:
    """The liveliness tokens plume-up's router session sees: who has joined the run (and who has left)."""

    def __init__(self, node, keys: Keys) -> None:
        self.keys = keys
        self.alive: set[str] = set()
        self.ever: set[str] = set()  # every token seen: who has joined, whether or not it has left since
        self.events: queue.SimpleQueue[tuple[str, bool]] = queue.SimpleQueue()
        node.watch_liveliness(keys.alive_all, self._on)

    def _on(self, key: str, alive: bool) -> None:  # on zenoh's thread: short
        (self.alive.add if alive else self.alive.discard)(key)
        if alive:
            self.ever.add(key)
        self.events.put((key, alive))

    def has(self, name: str) -> bool:
        return self.keys.token(name) in self.alive

    def has_joined(self, name: str) -> bool:
        """`name` has joined the run (it may have left since)."""
        return self.keys.token(name) in self.ever

    def name_of(self, key: str) -> str:
        return self.keys.participant_of(key)


class LeftEarly(Exception):  # noqa: N818 (it names the event)
    """A participant exited before it joined the run: the run cannot start (the message names it and says why)."""


def left_early(kids: list[Child], joined: Joined) -> Child | None:
    """The first participant that has exited without having joined the run (the robots' launcher is none)."""
    for k in kids:
        if k.name != LAUNCHER and k.proc.poll() is not None and not joined.has_joined(k.name):
            return k
    return None


def exit_status(code: int) -> str:
    """A child's exit status in words: `exit status 2`, `killed by SIGKILL`."""
    if code < 0:
        with contextlib.suppress(ValueError):
            return f"killed by {signal.Signals(-code).name}"
    return f"exit status {code}"


def last_words(log_path: Path, name: str, tail: int = 1 << 20) -> str:
    """The last error line process `name` wrote to the run's log ('' if none): a line of its own, `[name] ...`
    (`services.cli.guarded`, a traceback), or a record it logged at level error, `[name  1.23s] error: ...`."""
    try:
        with open(log_path, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - tail))
            lines = f.read().decode(errors="replace").splitlines()
    except OSError:
        return ""
    own, logged = f"[{name}] ", f"[{name} "
    for line in reversed(lines):
        if line.startswith(own) or (line.startswith(logged) and "] error: " in line):
            return line
    return ""


def _spawn(name: str, module: str, args: list[str], log, env: dict) -> Child:
    proc = subprocess.Popen([sys.executable, "-P", "-m", module, *args], stdin=subprocess.DEVNULL, stdout=log,
                            stderr=subprocess.STDOUT, env={**env, PROCESS_ENV: name}, start_new_session=True)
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

    env = {"ZENOH_RUNTIME": CLIENT_RUNTIME, **os.environ, **ONE_THREAD, "PYTHONUNBUFFERED": "1",
           "PLUME_PARENT_PID": str(os.getpid())}  # (a ZENOH_RUNTIME of the user's wins)
    sc_file = out.with_suffix(".scenario.json")
    sc_file.write_bytes(msgspec.json.encode(sc))
    live = [] if foxglove_port is None else ["--foxglove-port", str(foxglove_port)]
    kids.append(_spawn("recorder", "services.recorder", ["--out", str(out), "--force", *live, *bus("recorder")], log,
                       env))
    kids.append(_spawn("coordinator", "services.coordinator",
                       ["--scenario-json", str(sc_file), *bus("coordinator"), *(extra or [])], log, env))
    kids.append(_spawn("env", "services.environment", bus("env"), log, env))
    coordinator = kids[first + 1]

    pending = list(kids[first:])  # started and never joined: a few (the window), not the team

    def joining() -> int:  # (looked at every 20 ms: over the whole team it made starting 1000 robots N^2)
        pending[:] = [k for k in pending if not joined.has_joined(k.name)]  # type: ignore[union-attr]
        return sum(k.proc.poll() is None for k in pending)

    if not agents:
        return kids
    launcher = Launcher({**env, "SPT_NOENV": "1"}, log)  # the robots, forked from one process (launcher.py)
    kids.append(Child(LAUNCHER, launcher.proc))
    try:
        for i in sc.robots.ids:
            while joined is not None and coordinator.proc.poll() is None and joining() >= JOIN_WINDOW:
                if gone := left_early(pending, joined):
                    raise LeftEarly(gone.name)
                time.sleep(0.02)
            try:
                name = robot_name(i)
                kids.append(Child(name, launcher.spawn(name, ["--id", str(i), *bus(name)])))
                pending.append(kids[-1])
            except RuntimeError as e:
                raise StartError(f"cannot start {name}: {e}") from None
    finally:
        launcher.done()
    return kids


def router_limits(robots: int) -> tuple[tuple[str, str], ...]:
    """Zenoh's router admits 1000 sessions and 100 handshakes in progress by default; a run needs one session per
    process (and spare ones: a live viewer, a test's client), and external agents may all connect at once."""
    want = robots + 64
    return (("transport/unicast/max_sessions", str(max(1000, want))),
            ("transport/unicast/accept_pending", str(max(100, want))))


def raise_file_limit(robots: int) -> None:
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


def stop_children(kids: list[Child], grace: float | None = None, term_grace: float = 3.0) -> None:
    """Wait `grace` seconds (by default CHILD_EXIT_WAIT_S, and CHILD_EXIT_WAIT_PER_PROCESS_S more for each child)
    for children to leave on their own, then terminate them, wait `term_grace` seconds, then kill: none is left
    behind. Each one's last Stats, the recording's end, are sent in the grace: a grace that does not grow with the
    team terminated 23 robots of 1000, and the recorder, before their Stats were in."""
    if grace is None:
        grace = CHILD_EXIT_WAIT_S + CHILD_EXIT_WAIT_PER_PROCESS_S * len(kids)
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
        end = time.monotonic() + term_grace


