"""The recorder on the bus: every sample that crosses it, unchanged, into an MCAP file, plus the Foxglove views.

One channel per key expression, with the schema of the key's message type; the log time is the simulation
time of the message's step. A payload that does not decode as its key's type is still recorded, on the
`<prefix>/rejected` channel with the key and the reason, so the file keeps all traffic and every channel
still validates against its schema. After each sample come the views it completes (`recordings.views`), in the
file and, with a port, on a live Foxglove WebSocket (`recordings.live`). After Stop, the recorder waits until
every participant has sent its Stats (it sends them after all its other traffic), then finishes the file.

It never blocks the run: the zenoh callback only queues (`Inbox`, bounded: `QUEUE_BYTES` of payload or
`QUEUE_MESSAGES`, a warning Diagnostic past half, the run stopped when full, since a lost message is a bug);
writing happens on the recorder's thread. A kill -9 loses at most the chunk in progress: chunks close at
`CHUNK_SIZE` bytes or `FLUSH_EVERY_S` of wall time, whichever comes first, and then go to the OS (no fsync:
a crash of the process is covered, not one of the machine). A write that fails (disk full) stops the run at
once: a Stop with ok=False naming the error.
"""

from __future__ import annotations

import contextlib
import queue
import sys
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import IO

import msgspec

from recordings.live import LiveError, LiveViews
from recordings.mcap_io import RecordingWriter
from recordings.meta import run_metadata
from recordings.views import View, ViewBuilder
from schemas import messages as m
from schemas.keys import Keys
from schemas.scenario import Scenario
from schemas.validate import decode
from services.bus import PARENT_GONE, BusParams, Node
from services.cli_common import UsageError
from services.runtime import Reporter

STATS_WAIT_S = 10.0
COORDINATOR_LOST = "@coordinator-lost"
LOST_WAIT_S = 2.0  # after the coordinator is lost: how long the others' stats may take to arrive
CHUNK_SIZE = 256 * 1024               # bytes of messages (before compression) per chunk
FLUSH_EVERY_S = 0.5                   # wall time: the chunk in progress is closed and written at least this often
QUEUE_BYTES = 64 * 1024 * 1024        # payload bytes waiting to be written, at most (half a minute of a 30-robot run)
QUEUE_MESSAGES = 250_000
EXIT_FAILED = 3


class Rejected(msgspec.Struct, frozen=True):
    """A payload that arrived on `key` but is not a valid message of the key's type."""

    key: str
    reason: str
    payload: bytes


class Inbox:
    """What the zenoh callback hands the recorder's thread: `put` never blocks; past the bound it drops and counts."""

    def __init__(self, max_bytes: int = QUEUE_BYTES, max_messages: int = QUEUE_MESSAGES) -> None:
        self.max_bytes, self.max_messages = max_bytes, max_messages
        self._q: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self.bytes = self.messages = self.dropped = 0

    def put(self, item: tuple[str, bytes]) -> None:
        """Called on zenoh's thread."""
        with self._lock:
            if self.bytes + len(item[1]) > self.max_bytes or self.messages >= self.max_messages:
                self.dropped += 1
                return
            self.bytes += len(item[1])
            self.messages += 1
        self._q.put(item)

    def get(self, timeout: float) -> tuple[str, bytes]:
        """The oldest sample; `queue.Empty` after `timeout` seconds."""
        item = self._q.get(timeout=timeout)
        with self._lock:
            self.bytes -= len(item[1])
            self.messages -= 1
        return item

    @property
    def fill(self) -> float:
        """How full it is, 0..1, by whichever bound is nearer."""
        return max(self.bytes / self.max_bytes, self.messages / self.max_messages)


def _stderr(line: str) -> None:
    print(f"[recorder] {line}", file=sys.stderr, flush=True)


class Recorder:
    """Writes each sample as it came, then the views it completes, to the file (and the live server)."""

    def __init__(self, writer: RecordingWriter, keys: Keys, views: ViewBuilder | None = None,
                 live: LiveViews | None = None, flush_every: float = FLUSH_EVERY_S,
                 log: Callable[[str], None] = _stderr) -> None:
        self.writer, self.keys, self.views, self.live, self.log = writer, keys, views, live, log
        self.flush_every = flush_every
        self.step, self.t, self._t_ns = 0, 0.0, 0
        self._unflushed, self._flushed_at = False, time.monotonic()
        self.broken = self.closed = False  # broken: a write failed, nothing more goes to the file

    def record(self, key: str, data: bytes) -> msgspec.Struct | None:
        """Write one sample (OSError if the file cannot take it); its decoded message, None if rejected."""
        msg, reason = decode(self.keys, key, data)
        self._unflushed = True
        if msg is None:
            self.writer.add(self.keys.rejected, Rejected, m.encode(Rejected(key, reason or "", data)), self._t_ns)
            return None
        kind = type(msg)
        t = getattr(msg, "t", None)
        if t is not None and t >= self.t:  # the log time never runs backwards (a Stop sent without a time)
            self.t, self._t_ns = t, max(0, round(t * 1e9))
            self.step = getattr(msg, "step", self.step)
        self.writer.add(key, kind, data, self._t_ns)
        if self.views is not None:
            self._write_views(lambda: self.views.feed(msg))  # type: ignore[union-attr]
        return msg

    def _write_views(self, make) -> None:
        try:
            views: list[View] = make()
        except Exception:  # a bug in a view must not cost the run its recording: say so, go on without views
            self.log("error: the Foxglove views failed and are off from here on:\n" + traceback.format_exc())
            self.views = None
            return
        for v in views:
            self.writer.add_raw(*v)
            if self.live is not None:
                self.live.publish(v)

    def next_flush_in(self, now: float) -> float:
        return max(0.0, self._flushed_at + self.flush_every - now) if self._unflushed else self.flush_every

    def flush_if_due(self, now: float) -> None:
        """Close the chunk in progress and hand it to the OS when it is `flush_every` old."""
        if self._unflushed and now - self._flushed_at >= self.flush_every:
            self.writer.flush()
            self._unflushed, self._flushed_at = False, now

    def close(self) -> None:
        """The views still pending, then the summary and footer."""
        self.closed = True
        if self.views is not None:
            self._write_views(self.views.finish)
        self.writer.finish()


def open_output(out: Path) -> IO[bytes]:
    """The recording file, open for writing; UsageError (one line) if it cannot be created."""
    try:
        return open(out, "wb")  # closed by run's finally
    except OSError as e:
        raise UsageError(f"cannot write the recording {out}: {e.strerror or e}") from None


def run(sc: Scenario, out: Path, params: BusParams, prefix: str = "plume", command: list[str] | None = None,
        live_port: int | None = None, live_host: str = "127.0.0.1", views: bool = True) -> int:
    """Record a run to `out`; 0, or EXIT_FAILED if the recording failed (and stopped the run)."""
    keys = Keys(prefix)
    stream = open_output(out)
    live: LiveViews | None = None
    rec: Recorder | None = None
    try:
        writer = RecordingWriter(stream, chunk_size=CHUNK_SIZE)
        try:  # header and metadata to disk now: a full disk fails here, before the run, not in the middle
            writer.start()
            for name, data in run_metadata(sc, "plume-record", command).items():
                writer.add_metadata(name, data)
            writer.flush()
        except OSError as e:
            raise UsageError(f"cannot write the recording {out}: {e.strerror or e}") from None
        vb = ViewBuilder.for_scenario(sc, keys) if views else None
        if live_port is not None:
            try:
                live = LiveViews(vb.channels() if vb else [], port=live_port, host=live_host)
            except LiveError as e:
                raise UsageError(str(e)) from None
        rec = Recorder(writer, keys, vb, live)
        expected = {"env", "coordinator"} | {f"robot-{i}" for i in range(1, sc.robots.count + 1)}
        inbox = Inbox()
        with Node(params) as node:
            rep = Reporter(node, keys, "recorder")
            rec.log = rep.log
            node.subscribe(keys.everything, to=inbox)  # type: ignore[arg-type]  (queue-like: put is all it needs)
            node.watch_liveliness(keys.alive("coordinator"),
                                  lambda _k, alive: None if alive else node.inbox.put((COORDINATOR_LOST, b"")))
            node.token(keys.alive("recorder"))
            rep.log(f"recording to {out}" + (f"; Foxglove live view on {live.url}" if live else ""))
            code = _record(node, keys, rec, inbox, rep, expected, str(out))
            if not rec.broken:
                try:
                    rec.close()
                except OSError as e:
                    rec.broken = True
                    code = _fail(node, keys, rep, rec, f"cannot write the recording {out}: {e.strerror or e}")
        return code
    finally:
        if rec is not None and not rec.broken and not rec.closed:  # left by an exception: still a complete file
            with contextlib.suppress(OSError):
                rec.close()
        if live is not None:
            live.close()
        with contextlib.suppress(OSError):  # a dead disk has already said what it had to say
            stream.close()


def _record(node: Node, keys: Keys, rec: Recorder, inbox: Inbox, rep: Reporter, expected: set[str],
            where: str) -> int:
    """Write what arrives until every participant has sent its Stats after Stop; 0, or EXIT_FAILED."""
    stopped_at, got_stats, behind = None, set(), False
    while True:
        now = time.monotonic()
        timeout = rec.next_flush_in(now)
        if stopped_at is not None:
            left = stopped_at + STATS_WAIT_S - now
            if left <= 0:  # some participant died without its stats; the file still holds all that arrived
                rep.log(f"no stats from {sorted(expected - got_stats)} within {STATS_WAIT_S:g} s of the stop")
                return 0
            timeout = min(timeout, left)
        event = _control_event(node)
        if event == PARENT_GONE:
            return 0
        if event == COORDINATOR_LOST and stopped_at is None:
            rep.log("the coordinator is gone: finishing the recording")
            stopped_at = time.monotonic() - STATS_WAIT_S + LOST_WAIT_S
        try:
            key, data = inbox.get(timeout=timeout)
        except queue.Empty:
            key, data = None, b""
        try:
            msg = rec.record(key, data) if key is not None else None
            rec.flush_if_due(time.monotonic())
        except OSError as e:
            rec.broken = True  # the file ends with a partial write: no summary after it
            return _fail(node, keys, rep, rec, f"cannot write the recording {where}: {e.strerror or e}")
        if inbox.dropped:
            return _fail(node, keys, rep, rec, f"{inbox.dropped} messages not recorded: the queue to the disk was "
                                               f"full ({inbox.max_bytes >> 20} MiB / {inbox.max_messages} messages); "
                                               f"the disk is too slow for this run")
        if inbox.fill > 0.5 and not behind:
            rep.diag(rec.step, rec.t, "warning", "recorder falling behind",
                     f"{inbox.messages} messages ({inbox.bytes >> 10} KiB) wait for the disk, over half the bound "
                     f"({inbox.max_bytes >> 20} MiB / {inbox.max_messages} messages); when full, the run stops")
        behind = inbox.fill > 0.25 if behind else inbox.fill > 0.5
        if isinstance(msg, m.Topology):
            expected -= {f"robot-{i}" for i in msg.lost}  # a lost robot sends no stats
        if isinstance(msg, m.Stop):
            stopped_at = time.monotonic()
        elif isinstance(msg, m.Stats):
            got_stats.add(msg.source)
            if stopped_at is not None and expected <= got_stats:
                return 0


def _control_event(node: Node) -> str | None:
    """PARENT_GONE (the plume-up that started us died) or COORDINATOR_LOST, posted on the node's own inbox."""
    event = None
    while not node.inbox.empty():
        key = node.inbox.get_nowait()[0]
        if key == PARENT_GONE:
            return key
        event = key if key == COORDINATOR_LOST else event
    return event


def _fail(node: Node, keys: Keys, rep: Reporter, rec: Recorder, reason: str) -> int:
    """The recording cannot go on: say why (log line, Diagnostic) and stop the run."""
    with contextlib.suppress(Exception):
        rep.diag(rec.step, rec.t, "error", "recording failed", reason)
    node.put(keys.stop, m.encode(m.Stop(step=rec.step, t=rec.t, reason=f"recorder: {reason}", ok=False)))
    return EXIT_FAILED


