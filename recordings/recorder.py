"""The recorder on the bus: every sample that crosses it, unchanged, into an MCAP file.

One channel per key expression, with the schema of the key's message type; the log time is the simulation
time of the message's step. A payload that does not decode as its key's type is still recorded, on the
`<prefix>/rejected` channel with the key and the reason, so the file keeps all traffic and every channel
still validates against its schema. After Stop, the recorder waits until every participant has sent its
Stats (it sends them after all its other traffic), then finishes the file.
"""

from __future__ import annotations

import queue
import time
from pathlib import Path

import msgspec

from recordings.mcap_io import RecordingWriter
from recordings.meta import run_metadata
from schemas import messages as m
from schemas.keys import Keys
from schemas.scenario import Scenario
from services.bus import PARENT_GONE, BusParams, Node
from services.runtime import Reporter

STATS_WAIT_S = 10.0


class Rejected(msgspec.Struct, frozen=True):
    """A payload that arrived on `key` but is not a valid message of the key's type."""

    key: str
    reason: str
    payload: bytes


def run(sc: Scenario, out: Path, params: BusParams, prefix: str = "plume",
        command: list[str] | None = None) -> int:
    keys = Keys(prefix)
    writer = RecordingWriter(out)
    writer.start()
    for name, rec in run_metadata(sc, "plume-record", command).items():
        writer.add_metadata(name, rec)
    expected = {"env", "coordinator"} | {f"robot-{i}" for i in range(1, sc.robots.count + 1)}
    try:
        with Node(params) as node:
            rep = Reporter(node, keys, "recorder")
            node.subscribe(keys.everything)
            node.token(keys.alive("recorder"))
            rep.log(f"recording to {out}")
            _record(node, keys, writer, expected)
    finally:
        writer.finish()
    return 0


def _record(node: Node, keys: Keys, writer: RecordingWriter, expected: set[str]) -> None:
    t_ns, stopped_at, got_stats = 0, None, set()
    while True:
        timeout = None if stopped_at is None else max(0.0, stopped_at + STATS_WAIT_S - time.monotonic())
        try:
            key, data = node.inbox.get(timeout=timeout)
        except queue.Empty:
            break  # some participant died without its stats; the file still holds all that arrived
        if key == PARENT_GONE:
            break
        kind = keys.kind_of(key)
        msg = _decode(kind, data)
        if msg is None:
            writer.add(keys.prefix + "/rejected", Rejected,
                       m.encode(Rejected(key, f"not a valid {getattr(kind, '__name__', 'message')}", data)), t_ns)
            continue
        t = getattr(msg, "t", None)
        if t is not None:
            t_ns = max(0, round(t * 1e9))
        writer.add(key, kind, data, t_ns)
        if kind is m.Stop:
            stopped_at = time.monotonic()
        elif kind is m.Stats:
            got_stats.add(msg.source)
            if stopped_at is not None and expected <= got_stats:
                break


def _decode(kind: type | None, data: bytes) -> msgspec.Struct | None:
    if kind is None:
        return None
    try:
        return m.decoder(kind).decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError):
        return None
