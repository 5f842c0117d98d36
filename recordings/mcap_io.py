"""MCAP writing and reading: the bytes that crossed the bus, one channel per key expression.

Writing: `RecordingWriter` (start -> channels registered lazily per topic -> add -> finish).
Reading: `read_recording` gives a `Recording`; it reads a file cut short by a crash (no footer) as
far as its last complete chunk and says so. Nothing here imports zenoh (DESIGN.md, "Recording and Foxglove").
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np
from mcap.reader import SeekingReader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from schemas.messages import Command, Diagnostic, FieldSnapshot, Truth, decoder, json_schema, schema_name

MAGIC = b"\x89MCAP0\r\n"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"
DEFAULT_CHUNK_SIZE = 256 * 1024


def time_ns(t: float) -> int:
    """Simulation time (s) as MCAP log time (ns), so Foxglove's timeline is simulation time."""
    return round(t * 1e9)


def _best_compression() -> CompressionType:
    if importlib.util.find_spec("zstandard") is not None:
        return CompressionType.ZSTD
    if importlib.util.find_spec("lz4") is not None:
        return CompressionType.LZ4
    return CompressionType.NONE


class RecordingWriter:
    """Writes bus messages to an MCAP file, JSON-encoded, one channel per key expression.

    Chunks are small (`chunk_size` bytes before compression) so that a crash loses little:
    every complete chunk stays readable without the footer.
    """

    def __init__(self, output: str | os.PathLike[str] | IO[bytes], *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 compression: CompressionType | None = None) -> None:
        self._own = not hasattr(output, "write")
        self._stream: IO[bytes] = open(output, "wb") if self._own else output  # type: ignore[arg-type]  # noqa: SIM115
        self._writer = Writer(self._stream, chunk_size=chunk_size,
                              compression=_best_compression() if compression is None else compression)
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._kinds: dict[type, bytes] = {}  # message type -> its JSON Schema
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, schema name)
        self._counts: dict[str, int] = {}
        self._state = "new"

    def start(self, profile: str = "") -> RecordingWriter:
        if self._state != "new":
            raise RuntimeError(f"RecordingWriter.start: already {self._state}")
        self._writer.start(profile=profile, library="plume-cosim")
        self._state = "started"
        return self

    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        key = (name, encoding, data)
        sid = self._schemas.get(key)
        if sid is None:
            sid = self._schemas[key] = self._writer.register_schema(name, encoding, data)
        return sid

    def _check(self, what: str) -> None:
        if self._state != "started":
            raise RuntimeError(f"RecordingWriter: cannot add {what}, the writer is {self._state}")

    def _channel(self, topic: str, name: str, encoding: str, data: bytes) -> int:
        self._check("a message")
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != name:
                raise ValueError(f"topic {topic!r} already carries {known[1]}, not {name}")
            return known[0]
        sid = self._schema_id(name, encoding, data)
        cid = self._writer.register_channel(topic, MESSAGE_ENCODING, sid)
        self._channels[topic] = (cid, name)
        return cid

    def _write(self, topic: str, cid: int, data: bytes, log_time_ns: int,
               publish_time_ns: int | None) -> None:
        self._check("a message")
        seq = self._counts.get(topic, 0)
        self._writer.add_message(cid, log_time_ns, data,
                                 log_time_ns if publish_time_ns is None else publish_time_ns, sequence=seq)
        self._counts[topic] = seq + 1

    def add(self, topic: str, kind: type, data: bytes, log_time_ns: int,
            publish_time_ns: int | None = None) -> None:
        """Record `data` (the exact bytes from the bus, unchanged) on `topic` with `kind`'s schema."""
        name = schema_name(kind)
        known = self._channels.get(topic)
        if known is not None and known[1] == name:
            cid = known[0]
        else:
            schema = self._kinds.get(kind)
            if schema is None:
                schema = self._kinds[kind] = json_schema(kind)
            cid = self._channel(topic, name, SCHEMA_ENCODING, schema)
        self._write(topic, cid, data, log_time_ns, publish_time_ns)

    def add_raw(self, topic: str, schema_name: str, schema_bytes: bytes, data: bytes, log_time_ns: int, *,
                publish_time_ns: int | None = None, schema_encoding: str = SCHEMA_ENCODING) -> None:
        """Record a message whose schema is given as bytes (the foxglove.* views)."""
        cid = self._channel(topic, schema_name, schema_encoding, schema_bytes)
        self._write(topic, cid, data, log_time_ns, publish_time_ns)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._check("metadata")
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def flush(self) -> None:
        """Close the chunk in progress and push it to the file (bounds what a crash can lose)."""
        if self._state == "started":
            self._writer.flush()

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far, per topic."""
        return dict(self._counts)

    def finish(self) -> None:
        """Write the summary and footer, close the file if this writer opened it. Idempotent."""
        if self._state == "finished":
            return
        if self._state == "started":
            self._writer.finish()
        self._state = "finished"
        if self._own:
            self._stream.close()
        else:
            self._stream.flush()

    def __enter__(self) -> RecordingWriter:
        return self.start() if self._state == "new" else self

    def __exit__(self, *exc: object) -> None:
        self.finish()


class RecordingError(Exception):
    """A file that cannot be read as a recording; the message is one line."""


MessageTuple = tuple[str, str, int, bytes]  # topic, schema name, log time (ns), data


@dataclass
class Recording:
    """Every message read from one MCAP file, in file order, with the raw bytes kept.

    `truncated`: the file has no footer (a crash); what was read is every complete chunk.
    `unread_bytes`: bytes after the last complete record read (None when the file is complete).
    `lost_messages`: messages known to be missing (from the summary's statistics), None if unknown.
    """

    path: Path
    messages: list[MessageTuple]
    metadata_records: list[tuple[str, dict[str, str]]]
    truncated: bool = False
    unread_bytes: int | None = None
    lost_messages: int | None = None
    problem: str = ""
    _by_topic: dict[str, list[tuple[int, bytes]]] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        for topic, _, log_time, data in self.messages:
            self._by_topic.setdefault(topic, []).append((log_time, data))
        self.schema_of = {topic: name for topic, name, _, _ in self.messages}

    def __iter__(self) -> Iterator[MessageTuple]:
        return iter(self.messages)

    @property
    def topics(self) -> dict[str, int]:
        """Message count per topic."""
        return {topic: len(msgs) for topic, msgs in self._by_topic.items()}

    def find_topics(self, suffix: str = "", schema: str = "") -> list[str]:
        """Topics ending in `suffix` (and carrying schema `schema`, if given), in order of first message."""
        return [t for t in self._by_topic
                if t.endswith(suffix) and (not schema or self.schema_of[t] == schema)]

    def raw(self, topic: str) -> list[tuple[int, bytes]]:
        """(log time, bytes) of one topic, in file order."""
        return self._by_topic.get(topic, [])

    def truth_topic(self) -> str | None:
        found = self.find_topics("/truth")
        if len(found) > 1:
            raise RecordingError(f"{self.path}: several /truth channels ({', '.join(found)})")
        return found[0] if found else None

    def truth_raw(self) -> list[tuple[Truth, bytes]]:
        """Truth messages with their bytes, in step order."""
        topic = self.truth_topic()
        dec = decoder(Truth)
        out = [(dec.decode(data), data) for _, data in self.raw(topic)] if topic else []
        out.sort(key=lambda p: p[0].step)
        return out

    def truth(self) -> list[Truth]:
        return [m for m, _ in self.truth_raw()]

    def commands(self) -> dict[int, dict[int, Command]]:
        """step -> robot id -> Command."""
        dec = decoder(Command)
        out: dict[int, dict[int, Command]] = {}
        for topic in self.find_topics("/cmd", schema_name(Command)):
            for _, data in self.raw(topic):
                cmd = dec.decode(data)
                out.setdefault(cmd.step, {})[cmd.id] = cmd
        return dict(sorted(out.items()))

    def fields(self) -> list[tuple[float, np.ndarray, tuple[float, float, float, float]]]:
        """(t, c with shape (ny, nx), (x0, y0, hx, hy)) per snapshot, in time order."""
        dec = decoder(FieldSnapshot)
        out = []
        for topic in self.find_topics("/field", schema_name(FieldSnapshot)):
            for _, data in self.raw(topic):
                f = dec.decode(data)
                c = np.frombuffer(f.c, dtype="<f4").reshape(f.ny, f.nx)
                out.append((f.t, c, (f.x0, f.y0, f.hx, f.hy)))
        out.sort(key=lambda p: p[0])
        return out

    def diagnostics(self) -> list[Diagnostic]:
        dec = decoder(Diagnostic)
        out = [dec.decode(data) for topic in self.find_topics("/diagnostics") for _, data in self.raw(topic)]
        out.sort(key=lambda d: (d.t, d.step))
        return out

    def metadata(self) -> dict[str, dict[str, str]]:
        """name -> key -> value; records with the same name are merged, later ones win."""
        out: dict[str, dict[str, str]] = {}
        for name, data in self.metadata_records:
            out.setdefault(name, {}).update(data)
        return out


def _check_magic(path: Path) -> int:
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(len(MAGIC))
    except FileNotFoundError:
        raise RecordingError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise RecordingError(f"{path}: is a directory, not an MCAP file") from None
    except OSError as e:
        raise RecordingError(f"{path}: cannot read ({e.strerror})") from None
    if size == 0:
        raise RecordingError(f"{path}: empty file (0 bytes)")
    if head != MAGIC[: len(head)]:
        raise RecordingError(f"{path}: not an MCAP file (bad magic)")
    if len(head) < len(MAGIC):
        raise RecordingError(f"{path}: file ends inside the MCAP magic ({size} bytes)")
    return size


def _read_complete(f: IO[bytes], path: Path) -> Recording | None:
    """Read with the seeking reader; None if the file has no valid footer."""
    reader = SeekingReader(f)
    try:
        summary = reader.get_summary()
    except Exception:  # whatever is wrong at the end, the linear pass below copes
        return None
    msgs: list[MessageTuple] = []
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        msgs.append((channel.topic, schema.name if schema else "", message.log_time, message.data))
    meta = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
    lost = None
    if summary is not None and summary.statistics is not None:
        lost = max(0, summary.statistics.message_count - len(msgs))
    return Recording(path, msgs, meta, lost_messages=lost)


def _read_partial(f: IO[bytes], path: Path, size: int) -> Recording:
    """One linear pass (what `NonSeekingReader` runs on), stopping at the first incomplete record.

    StreamReader is used directly so one pass gives messages and metadata; chunk CRCs are checked, so a
    chunk cut short is never half-read.
    """
    schemas: dict[int, Schema] = {}
    channels: dict[int, tuple[str, str]] = {}
    msgs: list[MessageTuple] = []
    meta: list[tuple[str, dict[str, str]]] = []
    good = 0  # file offset after the last complete record
    try:
        for record in StreamReader(f, validate_crcs=True).records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                sch = schemas.get(record.schema_id)
                channels[record.id] = (record.topic, sch.name if sch else "")
            elif isinstance(record, Message):
                topic, name = channels[record.channel_id]
                msgs.append((topic, name, record.log_time, record.data))
            elif isinstance(record, Metadata):
                meta.append((record.name, dict(record.metadata)))
            good = f.tell()
    except Exception as e:  # whatever the cut left behind: stop at the last complete record
        if f.tell() >= size:
            problem = "the file ends before its footer"
        else:
            problem = f"unreadable record after byte {good} ({type(e).__name__}); no valid footer"
    else:
        problem = "the summary section is unreadable"
    return Recording(path, msgs, meta, truncated=True, unread_bytes=max(0, size - good), problem=problem)


def read_recording(path: str | os.PathLike[str]) -> Recording:
    """Read every message of an MCAP file; tolerate a missing footer (see `Recording.truncated`).

    Raises `RecordingError` (one line) for a missing, empty or non-MCAP file.
    """
    p = Path(path)
    size = _check_magic(p)
    with p.open("rb") as f:
        rec = _read_complete(f, p)
        if rec is not None:
            return rec
        f.seek(0)
        return _read_partial(f, p, size)


__all__ = ["Recording", "RecordingError", "RecordingWriter", "read_recording", "time_ns"]
