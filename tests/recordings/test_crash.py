"""Crash-safe recordings: chunks reach the file on time, kill -9 leaves a readable file, --recover mends it,
a full or unwritable disk stops the run with one clear line, the recorder's queue is bounded and says so."""

from __future__ import annotations

import errno
import io
import json
import os
import queue
import signal
import subprocess
import sys
import time

import pytest
from mcap.reader import SeekingReader
from mcap.writer import CompressionType

from recordings import recorder
from recordings.mcap_io import RecordingWriter, read_recording
from schemas import messages as m
from schemas.keys import Keys
from services.bus import Counts
from services.runtime import Reporter
from tests.conftest import kill_run, processes_started_by

K = Keys()
PY = sys.executable


class FakeNode:
    """What the recorder loop needs of a bus node: put (kept), its own inbox (for PARENT_GONE), counts."""

    def __init__(self) -> None:
        self.inbox: queue.Queue = queue.Queue()
        self.sent: list[tuple[str, bytes]] = []
        self.counts = Counts()

    def put(self, key: str, data: bytes) -> None:
        self.sent.append((key, data))

    def decoded(self, key: str, kind: type) -> list:
        return [m.decoder(kind).decode(d) for k, d in self.sent if k == key]


def _truth(step: int) -> bytes:
    return m.encode(m.Truth(step, 2 + step / 100, [1, 2, 3], [(1.0, 2.0), (3.0, 4.0), (5.0, 6.0)],
                            [0.0] * 3, [0.1] * 3, 0.1))


def _feed(inbox: recorder.Inbox, steps: int, source: str = "x") -> None:
    for k in range(steps):
        inbox.put((K.truth, _truth(k)))
    inbox.put((K.stop, m.encode(m.Stop(steps, 2 + steps / 100, "all steps done", True))))
    inbox.put((K.stats(source), m.encode(m.Stats(source, {}, {}))))


def _loop(inbox: recorder.Inbox, stream: io.BytesIO, chunk_size: int = 4096) -> tuple[int, FakeNode]:
    node = FakeNode()
    writer = RecordingWriter(stream, chunk_size=chunk_size, compression=CompressionType.NONE).start()
    rec = recorder.Recorder(writer, K, views=None)
    code = recorder._record(node, K, rec, inbox, Reporter(node, K, "recorder"), {"x"}, "test.mcap")
    return code, node


def test_inbox_never_blocks_and_counts_what_it_drops():
    box = recorder.Inbox(max_bytes=1000, max_messages=3)
    for _ in range(5):
        box.put(("k", b"x" * 100))  # returns at once even when full
    assert (box.messages, box.bytes, box.dropped, box.fill) == (3, 300, 2, 1.0)
    assert box.get(timeout=0.1) == ("k", b"x" * 100) and box.messages == 2
    with pytest.raises(queue.Empty):
        recorder.Inbox().get(timeout=0.01)


def test_chunks_reach_the_file_within_the_flush_time(tmp_path):
    p = tmp_path / "live.mcap"
    with p.open("wb") as f:
        w = RecordingWriter(f, chunk_size=1 << 20).start()
        w.flush()  # as the recorder does at start: the header is on disk before the run
        rec = recorder.Recorder(w, K, views=None, flush_every=0.05)
        for k in range(3):
            rec.record(K.truth, _truth(k))
        rec.flush_if_due(time.monotonic())
        assert read_recording(p).truth() == []  # far from a full chunk, not yet due
        time.sleep(0.06)
        rec.flush_if_due(time.monotonic())
        got = read_recording(p)  # what a kill -9 would leave now
        assert got.truncated and [t.step for t in got.truth()] == [0, 1, 2]


def test_queue_past_half_is_reported_and_a_full_one_stops_the_run():
    half = recorder.Inbox(max_bytes=1 << 20, max_messages=12)
    _feed(half, 8)  # 10 of 12 waiting
    code, node = _loop(half, io.BytesIO())
    assert code == 0
    (d,) = node.decoded(K.diagnostics, m.Diagnostic)
    assert d.event == "recorder falling behind" and d.level == "warning" and "12 messages" in d.detail
    full = recorder.Inbox(max_bytes=1 << 20, max_messages=5)
    _feed(full, 8)
    code, node = _loop(full, io.BytesIO())
    (stop,) = node.decoded(K.stop, m.Stop)
    assert code == recorder.EXIT_FAILED and not stop.ok and "5 messages not recorded" in stop.reason


class SmallDisk(io.BytesIO):
    """A disk that fills up after `limit` bytes."""

    def __init__(self, limit: int) -> None:
        super().__init__()
        self.limit = limit

    def write(self, b) -> int:  # type: ignore[override]
        if self.tell() + len(b) > self.limit:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return super().write(b)


def test_disk_full_mid_run_stops_the_run_at_once():
    box = recorder.Inbox()
    _feed(box, 500)
    code, node = _loop(box, SmallDisk(20_000))
    (stop,) = node.decoded(K.stop, m.Stop)
    assert code == recorder.EXIT_FAILED and not stop.ok
    assert stop.reason == "recorder: cannot write the recording test.mcap: No space left on device"
    (d,) = node.decoded(K.diagnostics, m.Diagnostic)
    assert d.level == "error" and d.event == "recording failed"
    assert box.messages > 100, "it stopped at the first failed write, not at the end"


def _one_line_error(r: subprocess.CompletedProcess, says: str) -> None:
    assert r.returncode == 2, r.stderr
    assert says in r.stderr and r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr


@pytest.mark.parametrize(("cmd", "says"), [
    (["services.coordinator.up", "--robots", "1", "--out", "/proc/x.mcap"], "cannot write /proc/x.mcap"),
    (["recordings", "--scenario", "paper-single", "--out", "/proc/x.mcap"], "cannot write the recording /proc/x.mcap"),
    (["recordings", "--scenario", "paper-single", "--out", "/dev/full"], "No space left on device"),
    (["recordings", "--recover", __file__, "/tmp/never-written.mcap"], "not an MCAP file"),
])
def test_unwritable_output_or_bad_input_is_one_line_at_once(cmd, says):
    if cmd[0] == "services.coordinator.up":
        cmd = ["-c", "from services.coordinator.up import main; raise SystemExit(main())", *cmd[1:]]
    else:
        cmd = ["-m", *cmd]
    t0 = time.monotonic()
    r = subprocess.run([PY, *cmd], check=False, capture_output=True, text=True, timeout=30)
    _one_line_error(r, says)
    assert time.monotonic() - t0 < 10




def _recorder_pid(up_pid: int) -> int | None:
    for pid in processes_started_by(up_pid):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if f.read().split(b"\0")[1:3] == [b"-m", b"recordings"]:
                    return pid
        except OSError:
            continue
    return None


@pytest.mark.slow
def test_kill_9_of_the_recorder_leaves_a_readable_file_and_recover_mends_it(tmp_path):
    out, fixed = tmp_path / "up.mcap", tmp_path / "fixed.mcap"
    p = subprocess.Popen([PY, "-c", "from services.coordinator.up import main; raise SystemExit(main())",
                          "--robots", "2", "--duration", "30", "--out", str(out), "--no-progress"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        end, seen = time.monotonic() + 40, 0
        while time.monotonic() < end and seen < 150:  # steps on disk, in complete chunks, while it runs
            time.sleep(0.05)
            seen = len(read_recording(out).truth_raw()) if out.exists() and out.stat().st_size else 0
        pid = _recorder_pid(p.pid)
        assert pid is not None and seen >= 150, "the run did not get going"
        os.kill(pid, signal.SIGKILL)
        _, err = p.communicate(timeout=40)  # the coordinator sees the recorder gone and stops the run
        assert p.returncode != 0 and "recorder" in err and "Traceback" not in err
    finally:
        kill_run(p)
    assert processes_started_by(p.pid) == []
    a = subprocess.run([PY, "-m", "recordings.analyze_cli", str(out), "--json"], check=False,
                       capture_output=True, text=True, timeout=60)
    assert a.returncode == 0 and "recording truncated" in a.stderr, a.stderr
    steps = json.loads(a.stdout)["steps"]
    assert steps >= seen
    r = subprocess.run([PY, "-m", "recordings", "--recover", str(out), str(fixed)], check=False,
                       capture_output=True, text=True, timeout=60)
    broken = read_recording(out)
    assert r.returncode == 0 and r.stdout.startswith(f"recovered {len(broken.messages)} messages"), r.stderr
    with fixed.open("rb") as f:  # complete: the seeking reader opens it, the summary counts every message
        reader = SeekingReader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(broken.messages)
        schemas = {s.name: s.data for s in summary.schemas.values()}
        assert schemas["plume.Truth"] == m.json_schema(m.Truth) and "foxglove.SceneUpdate" in schemas
        assert {md.name for md in reader.iter_metadata()} == {"run", "scenario", "versions"}
    again = read_recording(fixed)
    assert not again.truncated and again.messages == broken.messages
    assert len(again.truth()) == steps
