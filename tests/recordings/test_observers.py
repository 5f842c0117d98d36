"""The MCAP writer run in a child process (plume-sim's) writes what it writes in the run's own process."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from recordings.mcap_io import read_recording
from recordings.observers import InChildProcess, McapObserver
from schemas import scenario as scn
from services.coordinator.sim import simulate


def _short():
    sc = scn.load("paper-multi")
    return scn.with_overrides(sc, robots=5, t_end=sc.clock.t_deploy + 0.5)


def _contents(path):
    rec = read_recording(path)
    meta = {k: v for k, v in rec.metadata().items() if k != "run"}  # "run" holds the wall-clock start
    return rec.messages, meta, sorted(rec.attachments)


def test_the_child_writes_the_same_recording(tmp_path):
    sc = _short()
    here, there = tmp_path / "here.mcap", tmp_path / "there.mcap"
    simulate(sc, observers=[McapObserver(here, producer="plume-sim")], collect=False)
    run = simulate(sc, observers=[InChildProcess(McapObserver(there, producer="plume-sim"))], collect=False)
    assert run.ok
    a, b = _contents(here), _contents(there)
    assert len(a[0]) > run.messages > 1000, "every bus message, and the views"
    assert a == b


class _FailsAfter(McapObserver):
    """Writes what comes before robot 3's first command, then fails as a full disk would."""

    def handle_batch(self, items):
        for n, (key, *_) in enumerate(items):
            if key.endswith("cmd/3"):
                super().handle_batch(items[:n])
                raise OSError(28, "No space left on device")
        super().handle_batch(items)


def test_a_failing_child_is_an_error_in_the_run_and_what_it_wrote_stays(tmp_path):
    out = tmp_path / "full.mcap"
    with pytest.raises(OSError, match="No space left on device"):
        simulate(_short(), observers=[InChildProcess(_FailsAfter(out, producer="plume-sim", chunk_size=1024))],
                 collect=False)
    assert read_recording(out).truth_raw(), "the chunks written before the error are readable"


def test_the_child_finishes_the_file_when_the_run_dies(tmp_path):
    out = tmp_path / "orphan.mcap"
    pid = os.fork()
    if pid == 0:  # the run: starts, hands over a few messages, dies without finishing
        try:
            w = InChildProcess(McapObserver(out, producer="plume-sim"))
            sc = _short()
            w.start(sc, [])
            w._send(("batch", []))
        finally:
            os.kill(os.getpid(), signal.SIGKILL)
    os.waitpid(pid, 0)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:  # the writer finishes the file on its own once it sees the pipe close
        rec = read_recording(out) if out.exists() and out.stat().st_size else None
        if rec is not None and not rec.truncated:
            break
        time.sleep(0.1)
    assert rec is not None and not rec.truncated and rec.metadata().get("run"), "the file was finished"


def test_ctrl_c_in_plume_sim_finishes_the_recording(tmp_path):
    """SIGINT while the run hands batches to the writer: exit 130, and the file is complete (its footer written)
    with every step up to the interruption."""
    import subprocess
    import sys

    out = tmp_path / "cut.mcap"
    p = subprocess.Popen([sys.executable, "-m", "services.coordinator.sim", "--scenario", "paper-multi", "--quiet",
                          "--out", str(out)], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60.0
    while not (out.exists() and out.stat().st_size > 2_000_000) and time.monotonic() < deadline:
        time.sleep(0.05)  # well into the run: a few hundred steps written
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "Traceback" not in err, err
    rec = read_recording(out)
    assert not rec.truncated, "the file was finished"
    steps = [t.step for t, _ in rec.truth_raw()]
    assert 0 < steps[-1] < 1000 and steps == list(range(steps[-1] + 1))


def test_a_ctrl_c_during_a_send_neither_cuts_nor_repeats_the_batch(tmp_path):
    """SIGINT arrives when a batch has gone to the child and is not yet cleared: it waits until it is cleared, so
    the `finish` after it sends nothing twice (each Truth once) and the file is complete."""
    from services.coordinator.sim import simulate

    out = tmp_path / "once.mcap"
    w = InChildProcess(McapObserver(out, producer="plume-sim"))
    send, fired = w._conn.send_bytes, []

    def interrupted_send(data):
        send(data)
        if not fired and len(data) > 10_000:  # the first big batch, sent and not yet cleared: Ctrl-C now
            fired.append(True)
            os.kill(os.getpid(), signal.SIGINT)

    w._conn.send_bytes = interrupted_send
    with pytest.raises(KeyboardInterrupt):
        simulate(_short(), observers=[w], collect=False)
    w.finish("interrupted", False)
    assert fired
    rec = read_recording(out)
    steps = [t.step for t, _ in rec.truth_raw()]
    assert not rec.truncated and steps == list(range(len(steps))) and len(steps) > 1


def test_the_writer_child_runs_at_the_lowest_priority(tmp_path):
    """The run's own threads come first; the writer takes what they leave of the CPUs: niceness 19 and, on Linux,
    SCHED_IDLE, so that a thread of the run that wakes takes the CPU from it at once."""
    from recordings.observers import NICE

    w = InChildProcess(McapObserver(tmp_path / "nice.mcap", producer="plume-sim"))
    stat = Path(f"/proc/{w._proc.pid}/stat")
    deadline = time.monotonic() + 10
    while (nice := int(stat.read_text().rsplit(")", 1)[1].split()[16])) != NICE and time.monotonic() < deadline:
        time.sleep(0.01)
    policy = os.sched_getscheduler(w._proc.pid) if hasattr(os, "SCHED_IDLE") else None
    w.start(_short())
    w.finish("done", True)
    assert nice == NICE and os.nice(0) != NICE  # the run's own process keeps its priority
    if policy is not None:
        assert policy == os.SCHED_IDLE and os.sched_getscheduler(0) != os.SCHED_IDLE
    assert not read_recording(tmp_path / "nice.mcap").truncated  # and it still finishes the file


def test_the_pipe_to_the_writer_holds_many_batches(tmp_path):
    """The run hands batches over without waiting for the writer to read each (it reads when a CPU is idle): the
    socket holds `BUFFER` bytes, or as much as the system allows, against the default of about one batch."""
    import socket

    cap = Path("/proc/sys/net/core/wmem_max")
    if not cap.exists():
        pytest.skip("the socket buffer limits are Linux's")
    want = min(InChildProcess.BUFFER, int(cap.read_text()))
    w = InChildProcess(McapObserver(tmp_path / "roomy.mcap", producer="plume-sim"))
    try:
        sock = socket.socket(fileno=os.dup(w._conn.fileno()))
        got = sock.getsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF)
        sock.close()
    finally:
        w.start(_short())
        w.finish("done", True)
    assert got >= want > 512 * 300  # Linux reports twice what was asked; a batch is about 512 x 300 bytes
