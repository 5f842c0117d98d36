"""RecordingWriter / read_recording: round trip, schemas, metadata, and a file cut short."""

from __future__ import annotations

import io
import json

import pytest
from mcap.reader import SeekingReader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType

from recordings.mcap_io import RecordingError, RecordingWriter, read_recording, time_ns
from schemas.keys import Keys
from schemas.messages import Command, Diagnostic, FieldSnapshot, Truth, encode, json_schema

K = Keys()


def truth(step: int, n: int = 3) -> Truth:
    t = 2.0 + 0.01 * step
    return Truth(step, t, list(range(n)), [(float(i), t) for i in range(n)], [0.0] * n, [0.1] * n, 0.1)


def command(step: int, i: int) -> Command:
    return Command(step, 2.0 + 0.01 * step, i, (1.0, 0.0), 0.0, (1.0, 0.0), False, "track", (float(i), 0.0), 3.0)


def write_run(path, steps: int = 200, n: int = 3, chunk_size: int = 256 * 1024,
              compression: CompressionType | None = None) -> list[tuple[str, bytes]]:
    """Truth + n Commands per step; returns (topic, bytes) in the order written."""
    written = []
    with RecordingWriter(path, chunk_size=chunk_size, compression=compression) as w:
        w.add_metadata("run", {"scenario": "test", "law": "default", "robots": str(n)})
        for k in range(steps):
            tr = truth(k, n)
            items = [(K.truth, Truth, encode(tr))] + [(K.cmd(i), Command, encode(command(k, i))) for i in range(n)]
            for topic, kind, data in items:
                w.add(topic, kind, data, time_ns(tr.t))
                written.append((topic, data))
    return written


def test_round_trip_bytes_schemas_metadata(tmp_path):
    p = tmp_path / "run.mcap"
    data = encode(truth(7)) + b" "  # bytes as they crossed the bus, even with odd whitespace
    grid = json.dumps({"title": "foxglove.Grid", "type": "object"}).encode()
    with RecordingWriter(p) as w:
        w.add(K.truth, Truth, data, time_ns(2.07), publish_time_ns=5)
        w.add(K.diagnostics, Diagnostic, encode(Diagnostic(7, 2.07, "env", "info", "hello")), time_ns(2.07))
        w.add_raw("/grid", "foxglove.Grid", grid, b'{"x": 1}', time_ns(2.07))
        w.add_metadata("run", {"scenario": "paper-multi", "seed": 3})  # type: ignore[dict-item]
        assert w.counts == {K.truth: 1, K.diagnostics: 1, "/grid": 1}
    rec = read_recording(p)
    assert not rec.truncated and rec.lost_messages == 0
    assert list(rec) == [(K.truth, "plume.Truth", 2_070_000_000, data),
                         (K.diagnostics, "plume.Diagnostic", 2_070_000_000, encode(rec.diagnostics()[0])),
                         ("/grid", "foxglove.Grid", 2_070_000_000, b'{"x": 1}')]
    assert rec.truth() == [truth(7)]
    assert rec.metadata() == {"run": {"scenario": "paper-multi", "seed": "3"}}
    with p.open("rb") as f:
        summary = SeekingReader(f).get_summary()
    assert summary is not None
    schemas = {s.name: s for s in summary.schemas.values()}
    assert schemas["plume.Truth"].encoding == "jsonschema"
    assert schemas["plume.Truth"].data == json_schema(Truth)
    assert schemas["foxglove.Grid"].data == grid
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}


def test_in_memory_stream_and_lifecycle():
    buf = io.BytesIO()
    w = RecordingWriter(buf, compression=CompressionType.NONE)
    with pytest.raises(RuntimeError):
        w.add(K.truth, Truth, b"{}", 0)
    w.start()
    for i in range(3):  # one schema for every robot's cmd channel
        w.add(K.cmd(i), Command, encode(command(0, i)), 0)
    with pytest.raises(ValueError, match=r"already carries plume\.Command"):
        w.add(K.cmd(0), Truth, encode(truth(0)), 0)
    w.finish()
    w.finish()  # idempotent
    with pytest.raises(RuntimeError):
        w.add(K.truth, Truth, b"{}", 0)
    buf.seek(0)
    summary = SeekingReader(buf).get_summary()
    assert summary is not None
    assert [s.name for s in summary.schemas.values()] == ["plume.Command"]
    assert len(summary.channels) == 3


def test_helpers_commands_fields(tmp_path):
    p = tmp_path / "f.mcap"
    c = bytes(range(24))  # 6 float32
    with RecordingWriter(p) as w:
        w.add(K.field, FieldSnapshot, encode(FieldSnapshot(0, 2.0, 1.0, 2.0, 0.5, 0.25, 3, 2, c)), time_ns(2.0))
        for i in (0, 1):
            w.add(K.cmd(i), Command, encode(command(4, i)), time_ns(2.04))
    rec = read_recording(p)
    ((t, arr, geom),) = rec.fields()
    assert (t, arr.shape, geom) == (2.0, (2, 3), (1.0, 2.0, 0.5, 0.25))
    assert arr.tobytes() == c
    assert rec.commands() == {4: {0: command(4, 0), 1: command(4, 1)}}
    assert rec.truth() == []


def _messages_in_complete_chunks(path, cut: int) -> int:
    """Messages in the chunks that end before byte `cut`, from the complete file's chunk index."""
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
        assert summary is not None
        n = 0
        for ci in summary.chunk_indexes:
            if ci.chunk_start_offset + ci.chunk_length <= cut:
                f.seek(ci.chunk_start_offset + 9)
                from mcap.data_stream import ReadDataStream
                n += sum(isinstance(r, Message) for r in breakup_chunk(Chunk.read(ReadDataStream(f))))
        return n


@pytest.mark.parametrize("compression", [None, CompressionType.NONE])
@pytest.mark.parametrize("fraction", [0.5, 0.77, 0.999])
def test_truncated_file_yields_every_complete_chunk(tmp_path, fraction, compression):
    p = tmp_path / "full.mcap"
    written = write_run(p, steps=200, chunk_size=2048, compression=compression)
    blob = p.read_bytes()
    cut = int(len(blob) * fraction)
    q = tmp_path / "cut.mcap"
    q.write_bytes(blob[:cut])
    rec = read_recording(q)
    assert rec.truncated
    assert "before its footer" in rec.problem
    expected = _messages_in_complete_chunks(p, cut)
    assert expected > 0
    assert [(m[0], m[3]) for m in rec] == written[:expected]
    assert 0 < rec.unread_bytes < len(blob)
    assert rec.metadata()["run"]["scenario"] == "test"
    steps = [tr.step for tr in rec.truth()]
    assert steps == list(range(len(steps)))


def test_cut_inside_the_header_reads_nothing(tmp_path):
    p = tmp_path / "full.mcap"
    write_run(p, steps=5)
    q = tmp_path / "cut.mcap"
    q.write_bytes(p.read_bytes()[:12])
    rec = read_recording(q)
    assert rec.truncated and rec.messages == []


@pytest.mark.parametrize(("content", "message"), [
    (b"", "empty file"),
    (b"hello, this is not a recording at all", "not an MCAP file (bad magic)"),
    (b"\x89MCAP", "ends inside the MCAP magic"),
])
def test_bad_files_raise_one_line(tmp_path, content, message):
    p = tmp_path / "bad.mcap"
    p.write_bytes(content)
    with pytest.raises(RecordingError) as e:
        read_recording(p)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(RecordingError, match="no such file"):
        read_recording(tmp_path / "nope.mcap")
