"""The robot launcher: one process that imports the robot's code once and forks every robot of a run from itself.

A robot started as a new program spends its first CPU time importing Python, msgspec, zenoh and this package
(compiled from source each time where PYTHONDONTWRITEBYTECODE is set), and a team of them pays it N times over
on a few cores before anything runs (docs/performance.md has the figure and its command). Forked from a process
that has imported all that once, a robot is running its own `plume-agent` main in a few milliseconds. Each robot
is still its own OS process with its own zenoh session and credentials; nothing is shared once forked (the
launcher holds no session, no thread and no open bus state, so the fork copies nothing that could be half-held).

`plume-up` talks to it over its stdin and stdout, one JSON object per line:

    -> {"name": "robot-7", "args": ["--id", "7", "--connect", ...], "log": "run.log"}
    <- {"name": "robot-7", "pid": 4242}            once forked
    <- {"pid": 4242, "exit": 0}                     when that robot exits (the launcher is its parent, reaps it)

The launcher leaves when plume-up has closed its stdin and every robot it forked has exited, or at once when
plume-up dies (PR_SET_PDEATHSIG); its robots then see their parent go (services.node) and leave too.
`Launcher` is plume-up's side: `spawn(name, args)` gives a `Forked`, which answers `poll`, `wait` and
`returncode` the way `subprocess.Popen` does.
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import json
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
import traceback

from services.errors import PROCESS_ENV

MODULE = "services.orchestrator.launcher"


# -- the launcher process ----------------------------------------------------------------------------------
def _title(args: list[str]) -> None:
    """What ps and top show for a forked robot, `plume-agent --id 7`, not the launcher's command line. SPT_NOENV
    (set by plume-up) keeps setproctitle inside the launcher's argv, so /proc/PID/environ still reads."""
    import setproctitle  # noqa: PLC0415

    ident = args[:2] if args[:1] in (["--id"], ["-i"]) else []
    setproctitle.setproctitle(" ".join(["plume-agent", *ident]))


def cpu_of(robot: int, cpus: list[int]) -> int:
    """The CPU robot `robot` (1-based) runs on: the team dealt round the CPUs it may use, in order."""
    return cpus[(robot - 1) % len(cpus)]


def _pin(name: str) -> None:
    """Keep a robot, every thread of it, on one CPU (`cpu_of`), unless PLUME_AFFINITY=inherit.

    A robot's step is a handful of hand-offs between its own threads (zenoh's RX thread, its Python thread,
    zenoh's TX thread): on one CPU each is a wake-up on a warm cache; spread by the kernel over both CPUs of
    this machine, each was a cross-CPU wake-up on a cold one, and robots moved between CPUs (docs/performance.md,
    "How the processes are scheduled", has the figure and its command). The other processes are left to the
    kernel, which balances them around the robots."""
    from schemas.keys import robot_id  # noqa: PLC0415 (both imported already, with the robot's code)
    from services.tuning import AFFINITY_ENV, SPREAD  # noqa: PLC0415

    # the command that started the launcher has checked the value (`services.cli.guarded`)
    if os.environ.get(AFFINITY_ENV, SPREAD) != SPREAD or not hasattr(os, "sched_setaffinity"):
        return
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) > 1 and (rid := robot_id(name)) is not None:
        os.sched_setaffinity(0, {cpu_of(rid, cpus)})


def _child(req: dict, keep_out: list[int]) -> None:
    """In the forked process: become robot `req["name"]` (never returns)."""
    code = 1
    try:
        os.setsid()  # its own process group, as a program started by plume-up would be (killpg, ^C)
        for fd in keep_out:
            os.close(fd)
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        log = os.open(req["log"], os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.dup2(log, 1)
        os.dup2(log, 2)
        os.close(null)
        os.close(log)
        os.environ["PLUME_PARENT_PID"] = str(os.getppid())  # its parent is this launcher (services.node watches it)
        os.environ[PROCESS_ENV] = req["name"]  # its error lines say whose they are (services.cli.guarded)
        _title(req["args"])
        _pin(req["name"])
        from services.agent.cli import main  # noqa: PLC0415 (imported already: a dict lookup)

        code = main(req["args"])
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    except BaseException:  # a bug: its traceback in the run's log, each line saying whose it is
        sys.stderr.write("".join(f"[{req['name']}] {line}\n" for line in traceback.format_exc().splitlines()))
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def preload() -> None:
    """Import everything a robot imports on its way to its first step, once, before any fork.

    A module a forked robot imports itself costs every robot its CPU: numpy, which the estimator (array sensing)
    imports, was imported in each child, and took 200 ms of CPU a robot (a 1000-robot run spent 200 CPU-seconds
    joining). `tests/orchestrator/test_launcher.py` checks that a robot's start-up imports nothing after this."""
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):  # numpy's BLAS starts no thread
        os.environ[var] = "1"  # (plume-up gives every participant one): the launcher stays single-threaded
    import setproctitle  # noqa: F401, PLC0415

    import services.agent.arc  # noqa: PLC0415 (the built-in controllers and everything a robot imports)
    import services.agent.cli  # noqa: PLC0415
    import services.agent.estimator  # noqa: PLC0415 (numpy: every robot builds its estimator, array sensing or not)
    import services.agent.node  # noqa: PLC0415
    import services.agent.paper  # noqa: F401, PLC0415


def serve() -> int:
    """The launcher's main loop: fork on request, report exits; single-threaded, so forking is safe."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG: plume-up gone
    preload()
    gc.collect()
    gc.freeze()  # what the launcher holds is never collected in a robot: its garbage collector does not write
    # to (and so copy) every page of the launcher's objects it inherited

    out = sys.stdout.fileno()
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # only to wake the selector
    sel = selectors.EpollSelector()
    sel.register(sys.stdin.fileno(), selectors.EVENT_READ, "stdin")
    sel.register(r, selectors.EVENT_READ, "child")
    buf, live, reading = b"", set(), True

    def say(obj: dict) -> None:
        os.write(out, (json.dumps(obj) + "\n").encode())

    def reap() -> None:
        while live:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            live.discard(pid)
            say({"pid": pid, "exit": os.waitstatus_to_exitcode(status)})

    while reading or live:
        for key, _ in sel.select(1.0):
            if key.data == "child":
                with contextlib.suppress(BlockingIOError):
                    os.read(r, 4096)
                continue
            chunk = os.read(sys.stdin.fileno(), 65536)
            if not chunk:
                reading = False
                sel.unregister(sys.stdin.fileno())
                continue
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                req = json.loads(line)
                pid = os.fork()
                if pid == 0:
                    _child(req, [r, w, sel.fileno()])  # (stdin and stdout: replaced in the child)
                live.add(pid)
                say({"name": req["name"], "pid": pid})
        reap()
    return 0


# -- plume-up's side ---------------------------------------------------------------------------------------
class Forked:
    """A robot forked by the launcher, seen the way `subprocess.Popen` shows a child: pid, poll, wait,
    returncode (reported by the launcher, which is its parent)."""

    def __init__(self, pid: int, launcher: Launcher) -> None:
        self.pid, self._l = pid, launcher

    @property
    def returncode(self) -> int | None:
        return self._l.exit_of(self.pid)

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        code = self._l.wait_exit(self.pid, timeout)
        if code is None:
            raise subprocess.TimeoutExpired(f"robot pid {self.pid}", timeout or 0.0)
        return code


class Launcher:
    """Starts the launcher process (stdout of the robots and of the launcher go to `log`)."""

    def __init__(self, env: dict[str, str], log) -> None:
        self.proc = subprocess.Popen([sys.executable, "-P", "-m", MODULE], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=log, env=env, start_new_session=True)
        self.log_path = log.name
        self._exits: dict[int, int] = {}
        self._pids: list[int] = []
        self._cond = threading.Condition()
        self._gone = False
        threading.Thread(target=self._read, daemon=True, name="plume-launcher").start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        try:
            for line in self.proc.stdout:
                msg = json.loads(line)
                with self._cond:
                    if "exit" in msg:
                        self._exits[msg["pid"]] = msg["exit"]
                    else:
                        self._pids.append(msg["pid"])
                    self._cond.notify_all()
        except (ValueError, KeyError, OSError):  # not the launcher's protocol: treat it as gone (its log says why)
            pass
        finally:
            with self._cond:
                self._gone = True
                self._cond.notify_all()

    def spawn(self, name: str, args: list[str], timeout: float = 30.0) -> Forked:
        with self._cond:
            have = len(self._pids)
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write((json.dumps({"name": name, "args": args, "log": self.log_path}) + "\n").encode())
            self.proc.stdin.flush()
        except OSError:  # the launcher is gone
            raise RuntimeError(f"the robot launcher is gone (exit {self.proc.poll()}); see the log") from None
        end = time.monotonic() + timeout
        with self._cond:
            while len(self._pids) == have:
                if self._gone or not self._cond.wait(max(0.0, end - time.monotonic())):
                    raise RuntimeError(f"the robot launcher did not start {name} (see the log)")
            return Forked(self._pids[have], self)

    def done(self) -> None:
        """No more robots: the launcher leaves once the last one has exited."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()

    def exit_of(self, pid: int) -> int | None:
        with self._cond:
            code = self._exits.get(pid)
            if code is None and self._gone:  # the launcher died first: its robots are gone or going
                code = self._exits[pid] = 255 if not _alive(pid) else None  # type: ignore[assignment]
            return code

    def wait_exit(self, pid: int, timeout: float | None) -> int | None:
        end = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                code = self._exits.get(pid)
                if code is not None:
                    return code
                if self._gone and not _alive(pid):
                    self._exits[pid] = 255
                    return 255
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cond.wait(0.5 if left is None else min(0.5, left))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


if __name__ == "__main__":
    raise SystemExit(serve())
