"""RecordingWriter / read_recording: round trip, schemas, metadata, attachments, protocol 1 files, a file cut short."""

from __future__ import annotations

import io
import json

import msgspec
import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import SeekingReader
from mcap.records import Chunk, Footer, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, IndexType, Writer

from recordings.mcap_io import BusSchemas, RecordingError, RecordingWriter, View, _Writer, read_recording, time_ns
from schemas import messages as m
from schemas.keys import Keys
from schemas.messages import Command, Diagnostic, FieldSnapshot, Truth, encode
from schemas.wire import json_schema, schema_bytes

K = Keys()
RUN = {"protocol": str(m.PROTOCOL), "prefix": K.prefix}  # what every recording of protocol 2 says of itself


def truth(step: int, n: int = 3) -> Truth:
    t = 2.0 + 0.01 * step
    return Truth(step, t, list(range(n)), [m.Vec2(float(i), t) for i in range(n)], [0.0] * n, [0.1] * n, 0.1)


def command(step: int, i: int) -> Command:
    return Command(step, 2.0 + 0.01 * step, i, m.Vec2(1.0, 0.0), 0.0,
                   {"u": {"x": 1.0, "y": 0.0}, "saturated": False, "mode": "track", "x_hat": {"x": float(i), "y": 0.0},
                    "k4": 3.0})


def write_run(path, steps: int = 200, n: int = 3, chunk_size: int = 256 * 1024,
              compression: CompressionType | None = None) -> list[tuple[str, bytes]]:
    """Truth + n Commands per step; returns (topic, bytes) in the order written."""
    written = []
    with RecordingWriter(path, chunk_size=chunk_size, compression=compression) as w:
        w.add_metadata("run", {**RUN, "scenario": "test", "controller": "paper", "robots": str(n)})
        for k in range(steps):
            tr = truth(k, n)
            items = [(K("truth"), Truth, encode(tr))] + [(K("cmd", i=i), Command, encode(command(k, i)))
                                                         for i in range(n)]
            for topic, kind, data in items:
                w.add(topic, kind, data, time_ns(tr.t))
                written.append((topic, data))
    return written


def test_round_trip_bytes_schemas_metadata(tmp_path):
    p = tmp_path / "run.mcap"
    data = encode(truth(7)) + b" "  # bytes as they crossed the bus, even with odd whitespace
    diag = b'{ "step":7,"t":2.07,"source":"env","level":"info","event":"hello" }'  # not as msgspec would write it
    grid = json.dumps({"title": "foxglove.Grid", "type": "object"}).encode()
    with RecordingWriter(p) as w:
        w.add(K("truth"), Truth, data, time_ns(2.07), publish_time_ns=5)
        w.add(K("diagnostics"), Diagnostic, diag, time_ns(2.07))
        w.add_view(View("/grid", "foxglove.Grid", grid, b'{"x": 1}', time_ns(2.07)))
        w.add_metadata("run", {**RUN, "scenario": "paper-multi", "seed": 3})  # type: ignore[dict-item]
        w.add_attachment("layout.json", "application/json", b'{"layout": 1}')
        assert w.counts == {K("truth"): 1, K("diagnostics"): 1, "/grid": 1}
    rec = read_recording(p)
    assert not rec.truncated and rec.lost_messages == 0
    assert list(rec) == [(K("truth"), "plume.Truth", 2_070_000_000, data),
                         (K("diagnostics"), "plume.Diagnostic", 2_070_000_000, diag),
                         ("/grid", "foxglove.Grid", 2_070_000_000, b'{"x": 1}')]
    assert rec.raw(K("diagnostics")) == [(2_070_000_000, diag)]  # the bytes written, unchanged
    assert rec.diagnostics() == [Diagnostic(7, 2.07, "env", "info", "hello")]
    assert rec.truth() == [truth(7)] and rec.truth_raw() == [(truth(7), data)]
    assert rec.metadata() == {"run": {**RUN, "scenario": "paper-multi", "seed": "3"}}
    assert (rec.protocol, rec.keys.prefix) == (m.PROTOCOL, "plume")
    assert rec.attachments == [("layout.json", "application/json", b'{"layout": 1}')]
    with p.open("rb") as f:
        reader = SeekingReader(f)
        summary = reader.get_summary()
        publish = {msg.log_time: msg.publish_time for _, ch, msg in reader.iter_messages() if ch.topic == K("truth")}
    assert summary is not None
    assert publish == {2_070_000_000: 5}
    schemas = {s.name: s for s in summary.schemas.values()}
    assert schemas["plume.Truth"].encoding == "jsonschema"
    assert schemas["plume.Truth"].data == schema_bytes(Truth)
    assert json.loads(schemas["plume.Diagnostic"].data) == json_schema(Diagnostic)
    assert schemas["foxglove.Grid"].data == grid
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}


def test_in_memory_stream_and_lifecycle():
    buf = io.BytesIO()
    w = RecordingWriter(buf, compression=CompressionType.NONE)
    with pytest.raises(RuntimeError):
        w.add(K("truth"), Truth, b"{}", 0)
    w.start()
    for i in range(3):  # one schema for every robot's cmd channel
        w.add(K("cmd", i=i), Command, encode(command(0, i)), 0)
    with pytest.raises(ValueError, match=r"already carries plume\.Command"):
        w.add_view(View(K("cmd", i=0), "foxglove.Grid", b"{}", b"{}", 0))
    w.finish()
    w.finish()  # idempotent
    with pytest.raises(RuntimeError):
        w.add(K("truth"), Truth, b"{}", 0)
    buf.seek(0)
    summary = SeekingReader(buf).get_summary()
    assert summary is not None
    assert [s.name for s in summary.schemas.values()] == ["plume.Command"]
    assert len(summary.channels) == 3


def test_a_topic_never_carries_two_message_types():
    """A channel has one schema: a message of another type on it would not validate against it."""
    w = RecordingWriter(io.BytesIO(), compression=CompressionType.NONE).start()
    w.add(K("cmd", i=0), Command, encode(command(0, 0)), 0)
    with pytest.raises(ValueError, match=r"already carries plume\.Command, not plume\.Truth"):
        w.add(K("cmd", i=0), Truth, encode(truth(0)), 0)


def test_helpers_commands_fields_start_find_topics(tmp_path):
    p = tmp_path / "f.mcap"
    c = np.arange(6, dtype="<f4").reshape(2, 3) / 7  # ny = 2, nx = 3
    field = encode(FieldSnapshot(0, 2.0, 1.0, 2.0, 0.5, 0.25, 3, 2, m.pack_grid(c)))
    start = m.Start(0, 2.0, m.PROTOCOL, [m.Member("env"), m.Member("robot-0", "paper", "plume.PaperPayload")])
    with RecordingWriter(p) as w:
        w.add_metadata("run", RUN)
        w.add(K("start"), m.Start, encode(start), time_ns(2.0))
        w.add(K("field"), FieldSnapshot, field, time_ns(2.0))
        for i in (1, 0):
            w.add(K("cmd", i=i), Command, encode(command(4, i)), time_ns(2.04))
    rec = read_recording(p)
    ((t, arr, geom),) = rec.fields()
    assert (t, arr.shape, geom) == (2.0, (2, 3), (1.0, 2.0, 0.5, 0.25))
    assert arr.dtype == np.dtype("<f4") and arr.tobytes() == c.tobytes()  # lossless
    assert rec.commands() == {4: {0: command(4, 0), 1: command(4, 1)}}
    assert rec.find_topics("cmd") == [K("cmd", i=1), K("cmd", i=0)]  # in order of first message
    assert rec.decoded("cmd", Command) == [command(4, 1), command(4, 0)]
    assert rec.start() == start
    assert rec.truth() == [] and rec.truth_topic() is None and rec.diagnostics() == []


def test_another_prefix_is_read_from_the_metadata(tmp_path):
    lab = Keys("lab/run-7")
    p = tmp_path / "lab.mcap"
    with RecordingWriter(p) as w:
        w.add_metadata("run", {"protocol": str(m.PROTOCOL), "prefix": lab.prefix})
        w.add(K("truth"), Truth, encode(truth(0)), 0)  # another run's traffic, on the default prefix
        w.add(lab("truth"), Truth, encode(truth(1)), 0)
    rec = read_recording(p)
    assert rec.keys.prefix == "lab/run-7" and rec.find_topics("truth") == [lab("truth")]
    assert rec.truth() == [truth(1)]


def test_bus_schemas_give_each_robot_its_controllers_schemas():
    tel = {"type": "object", "properties": {"error": {"type": "number"}}, "required": ["error"]}
    pay = {"type": "object", "properties": {"x": {"type": "number"}}, "required": ["x"]}
    s = BusSchemas(K)
    assert s.of(K("cmd", i=2), Command) == schema_bytes(Command)  # before the Start: the message type's
    s.start(m.Start(0, 2.0, m.PROTOCOL, [m.Member("env"), m.Member("robot-2", "mine", "Position", pay, tel)]))
    cmd2 = json.loads(s.of(K("cmd", i=2), Command))
    assert cmd2["title"] == "plume.Command" and cmd2["properties"]["telemetry"] == tel
    assert json.loads(s.of(K("neighbour", i=1, j=2), m.NeighbourMsg))["properties"]["payload"] == pay  # the sender's
    assert s.of(K("neighbour", i=2, j=1), m.NeighbourMsg) == schema_bytes(m.NeighbourMsg)  # robot 1 said nothing
    assert s.of(K("cmd", i=1), Command) == schema_bytes(Command)


class _TruthV1(msgspec.Struct):
    step: int
    t: float
    ids: list[int]
    x: list[tuple[float, float]]
    theta: list[float]
    c: list[float]
    c0: float


def test_a_protocol_1_recording_is_read_for_the_analysis(tmp_path):
    """The first wire protocol: no protocol metadata, sender-named keys, vectors as [x, y], raw float32 fields."""
    p = tmp_path / "v1.mcap"
    grid = np.arange(6, dtype="<f4").reshape(2, 3)
    with RecordingWriter(p) as w:
        w.add_metadata("run", {"scenario": "paper-multi", "law": "default"})
        for k in (1, 0):  # out of order: read back in step order
            data = msgspec.json.encode(_TruthV1(k, 2.0 + k / 100, [1, 2], [(1.0, 2.0), (3.0, 4.0 + k)], [0.0, 0.1],
                                                [0.1, 0.2], 0.1))
            w.add_view(View("plume/env/truth", "plume.Truth", b"{}", data, time_ns(2.0 + k / 100)))
        w.add_view(View("plume/robot/1/cmd", "plume.Command", b"{}", b'{"step": 0}', 0))
        w.add_view(View("plume/env/field", "plume.FieldSnapshot", b"{}",
                        msgspec.json.encode({"step": 0, "t": 2.0, "x0": 0.0, "y0": 0.0, "hx": 1.0, "hy": 1.0,
                                             "nx": 3, "ny": 2, "c": grid.tobytes()}), 0))
    rec = read_recording(p)
    assert rec.protocol == 1
    assert rec.truth() == [Truth(k, 2.0 + k / 100, [1, 2], [m.Vec2(1.0, 2.0), m.Vec2(3.0, 4.0 + k)], [0.0, 0.1],
                                 [0.1, 0.2], 0.1) for k in (0, 1)]
    assert rec.find_topics("cmd") == ["plume/robot/1/cmd"] and rec.commands() == {}  # commands of protocol 2 only
    ((_, c, _),) = rec.fields()
    assert np.array_equal(c, grid)


def test_a_recording_of_an_unknown_protocol_is_refused_in_one_line(tmp_path):
    p = tmp_path / "v9.mcap"
    with RecordingWriter(p) as w:
        w.add_metadata("run", {"protocol": "9"})
    with pytest.raises(RecordingError, match="wire protocol 9") as e:
        read_recording(p)
    assert "\n" not in str(e.value)


def _summary_start(blob: bytes) -> int:
    """The offset of the summary section, from the footer record's 20 bytes just before the closing magic."""
    return Footer.read(ReadDataStream(io.BytesIO(blob[-28:-8]))).summary_start


def _messages_in_complete_chunks(path, cut: int) -> int:
    """Messages in the chunks that end before byte `cut`, from the complete file's chunk index."""
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
        assert summary is not None
        n = 0
        for ci in summary.chunk_indexes:
            if ci.chunk_start_offset + ci.chunk_length <= cut:
                f.seek(ci.chunk_start_offset + 9)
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
    summary_start = _summary_start(blob)  # where the full file's data section ends (after its DataEnd)
    # a cut in the data section ends before the footer; one in the summary leaves every message readable
    assert rec.problem == ("the file ends before its footer" if cut < summary_start
                           else "the summary section is unreadable")
    expected = _messages_in_complete_chunks(p, cut)
    assert expected > 0
    assert [(msg[0], msg[3]) for msg in rec] == written[:expected]
    assert 0 < rec.unread_bytes < len(blob)
    assert rec.metadata()["run"]["scenario"] == "test" and rec.protocol == m.PROTOCOL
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


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_the_chunk_reader_gives_what_the_mcap_reader_gives(tmp_path, compression):
    """`read_recording` walks the chunks itself (the fast path); mcap's own reader is the reference."""
    p = tmp_path / "run.mcap"
    write_run(p, steps=300, chunk_size=8 * 1024, compression=compression)
    with p.open("rb") as f:
        reader = SeekingReader(f)
        assert len(reader.get_summary().chunk_indexes) > 5
        expected = [(c.topic, s.name, msg.log_time, msg.data)
                    for s, c, msg in reader.iter_messages(log_time_order=False)]
    assert read_recording(p).messages == expected


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_reading_some_kinds_gives_their_messages_and_every_topics_count(tmp_path, compression):
    """`read_recording(p, kinds)` jumps through the message indexes to the kinds asked for: the same messages, in
    the same order, as the whole file filtered by mcap's own reader; the counts are those of the whole file."""
    p = tmp_path / "run.mcap"
    write_run(p, steps=300, n=4, chunk_size=8 * 1024, compression=compression)
    with p.open("rb") as f:
        everything = [(c.topic, s.name, msg.log_time, msg.data)
                      for s, c, msg in SeekingReader(f).iter_messages(log_time_order=False)]
    some = read_recording(p, [Truth])
    assert some.messages == [t for t in everything if t[1] == "plume.Truth"] and len(some.messages) == 300
    assert some.topics == read_recording(p).topics == {K("truth"): 300, **{K("cmd", i=i): 300 for i in range(4)}}
    assert some.lost_messages == 0
    assert read_recording(p, [Command]).messages == [t for t in everything if t[1] == "plume.Command"]


def test_a_file_without_message_indexes_is_read_whole_for_some_kinds(tmp_path):
    """A writer may leave the message indexes out: the kinds asked for are then found by reading every chunk."""
    p = tmp_path / "noindex.mcap"
    with p.open("wb") as f:
        w = Writer(f, chunk_size=4096, index_types=IndexType.CHUNK)  # chunk indexes, no message indexes
        w.start()
        ids = {kind: w.register_channel(topic, "json", w.register_schema(f"plume.{kind.__name__}", "jsonschema",
                                                                         schema_bytes(kind)))
               for topic, kind in ((K("truth"), Truth), (K("cmd", i=0), Command))}
        for k in range(100):
            w.add_message(ids[Truth], log_time=k, data=encode(truth(k)), publish_time=k)
            w.add_message(ids[Command], log_time=k, data=encode(command(k, 0)), publish_time=k)
        w.add_metadata("run", RUN)
        w.finish()
    with p.open("rb") as f:
        assert all(not c.message_index_offsets for c in SeekingReader(f).get_summary().chunk_indexes)
    rec = read_recording(p, [Truth])
    assert [d for _, d in rec.raw(K("truth"))] == [encode(truth(k)) for k in range(100)]
    assert rec.topics == {K("truth"): 100, K("cmd", i=0): 100}


def test_messages_outside_chunks_are_read_by_the_mcap_reader(tmp_path):
    """A foreign file laid out without chunks still reads completely (the chunk walker declines it)."""
    from mcap.writer import Writer

    p = tmp_path / "flat.mcap"
    data = [encode(truth(k)) for k in range(20)]
    with p.open("wb") as f:
        w = Writer(f, use_chunking=False)
        w.start()
        sid = w.register_schema("plume.Truth", "jsonschema", schema_bytes(Truth))
        cid = w.register_channel(K("truth"), "json", sid)
        for k, d in enumerate(data):
            w.add_message(cid, log_time=k, data=d, publish_time=k)
        w.add_metadata("run", RUN)
        w.finish()
    assert [d for _, d in read_recording(p).raw(K("truth"))] == data


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_the_packed_writer_writes_the_bytes_of_mcaps_own(compression):
    """RecordingWriter's mcap Writer packs each message record and message index in one struct.pack: the file is
    byte for byte the one mcap's own Writer writes (several chunks, interleaved channels, out-of-order log times,
    publish times and sequence numbers, a chunk closed early by flush, metadata and an attachment between)."""

    def write(writer_class) -> bytes:
        buf = io.BytesIO()
        w = RecordingWriter(buf, chunk_size=4096, compression=compression)
        w._writer = writer_class(buf, chunk_size=4096, compression=compression)
        w.start()
        cids = [w.channel(f"/t{c}", "T", b"{}") for c in range(3)]
        for n in range(600):
            w.write(cids[n % 3], f"/t{n % 3}", bytes(range(n % 97)) * 3, 10_000 - n if n % 50 == 7 else n * 10,
                    publish_time_ns=n * 7 + 1)
            if n == 300:
                w.flush()
                w.add_metadata("half", {"n": "300"})
                w.add_attachment("a.txt", "text/plain", b"x" * 100, 5)
        w.finish()
        return buf.getvalue()

    fast, stock = write(_Writer), write(Writer)
    assert len(SeekingReader(io.BytesIO(fast)).get_summary().chunk_indexes) >= 5
    assert fast == stock
