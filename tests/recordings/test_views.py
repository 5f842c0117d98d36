"""Foxglove views: Foxglove's own schemas, every message of a real run valid, and what the views show."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import SeekingReader

from recordings import metrics, views
from recordings.mcap_io import read_recording, time_ns
from schemas import messages as m
from schemas import scenario as scn
from schemas.keys import Keys

jsonschema = pytest.importorskip("jsonschema")

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "foxglove-schemas"
needs_shared = pytest.mark.skipif(not SHARED.is_dir(), reason=f"Foxglove's published schemas not found at {SHARED} "
                                                               "(CI lays a copy of shared/ beside the clone)")
K = Keys()


def _published(name: str) -> dict:
    return json.loads((SHARED / f"{name.removeprefix('foxglove.')}.json").read_text())


def _strip(d):
    """A schema without its prose (descriptions, comments): what validation depends on."""
    if isinstance(d, dict):
        return {k: _strip(v) for k, v in d.items() if k not in ("description", "$comment")}
    if isinstance(d, list):
        return [_strip(x) for x in d]
    return d


@needs_shared
@pytest.mark.parametrize("name", sorted(views.SCHEMAS))
def test_stored_schemas_are_foxglove_published_ones(name):
    pub = _published(name)
    assert '"$ref"' not in json.dumps(pub), "self-contained: no registry needed to validate"
    assert _strip(json.loads(views.SCHEMA_BYTES[name])) == _strip(pub)


@pytest.fixture(scope="module")
def small_run(tmp_path_factory) -> Path:
    """plume-sim --scenario paper-multi --robots 5 --duration 2.5."""
    from services.coordinator import sim

    out = tmp_path_factory.mktemp("views") / "sim.mcap"
    sim.run(scn.with_overrides(scn.load("paper-multi"), robots=5, t_end=4.5), out)
    return out


def _by_topic(path: Path) -> dict[str, tuple[str, bytes, list[tuple[int, bytes]]]]:
    """topic -> (schema name, stored schema, [(log time, data)])."""
    out: dict[str, tuple[str, bytes, list[tuple[int, bytes]]]] = {}
    with path.open("rb") as f:
        for schema, channel, msg in SeekingReader(f).iter_messages(log_time_order=False):
            assert schema is not None and schema.encoding == "jsonschema" and channel.message_encoding == "json"
            out.setdefault(channel.topic, (schema.name, schema.data, []))[2].append((msg.log_time, msg.data))
    return out


@needs_shared
def test_every_message_validates_against_its_schema(small_run):
    topics = _by_topic(small_run)
    assert {views.FIELD_TOPIC, views.FRONT_TOPIC, views.ROBOTS_TOPIC, views.TF_TOPIC, K.errors} <= set(topics)
    checked = 0
    for topic, (name, stored, msgs) in topics.items():
        schema = _published(name) if name.startswith("foxglove.") else json.loads(stored)
        v = jsonschema.validators.validator_for(schema)(schema)
        for log_time, data in msgs:
            msg = json.loads(data)
            errs = list(v.iter_errors(msg))
            assert not errs, f"{topic}: {errs[0].message}"
            for stamped in msg.get("entities", [msg] if name.startswith("foxglove.") else []):
                ts = stamped["timestamp"]
                assert ts["sec"] * 10**9 + ts["nsec"] == log_time, topic  # timestamp = log time = simulation time
            checked += 1
    assert checked == sum(len(v[2]) for v in topics.values()) > 5000


def test_views_show_the_run(small_run):
    rec = read_recording(small_run)
    truths = {tr.step: tr for tr in rec.truth()}
    n, every = 5, round(views.ROBOTS_PERIOD_S / 0.01)
    scenes = [json.loads(d) for _, d in rec.raw(views.ROBOTS_TOPIC)]
    assert [int(s["entities"][0]["metadata"][0]["value"]) for s in scenes] == list(range(0, 251, every))
    cmds = rec.commands()
    for s in scenes:
        robots, est, chain = s["entities"]
        step = int(robots["metadata"][0]["value"])
        tr = truths[step]
        assert [e["color"] for e in robots["spheres"]] == [views.RED] * 2  # boundary robots: first and last id
        assert len(robots["cubes"]) == n - 2 and {c["color"]["b"] for c in robots["cubes"]} == {views.BLUE["b"]}
        got = [(p["pose"]["position"]["x"], p["pose"]["position"]["y"]) for p in robots["spheres"]]
        assert np.allclose(got, [tr.x[0], tr.x[-1]], atol=1e-4)
        pts = [(p["x"], p["y"]) for p in chain["lines"][0]["points"]]
        assert np.allclose(pts, tr.x, atol=1e-4)  # the chain in chain order
        want = [cmds[step][i].x_hat for i in tr.ids] if step in cmds else [cmds[step - 1][i].x_hat for i in tr.ids]
        assert np.allclose([(e["pose"]["position"]["x"], e["pose"]["position"]["y"]) for e in est["spheres"]],
                           want, atol=1e-4)


def test_grid_front_and_errors(small_run):
    rec = read_recording(small_run)
    fields, grids = rec.fields(), [json.loads(d) for _, d in rec.raw(views.FIELD_TOPIC)]
    assert len(grids) == len(fields) == 11  # every 0.25 s from t = 2 to 4.5
    for (t, c, (x0, y0, hx, hy)), g in zip(fields, grids, strict=True):
        assert time_ns(t) == g["timestamp"]["sec"] * 10**9 + g["timestamp"]["nsec"]
        assert (g["pose"]["position"]["x"], g["pose"]["position"]["y"], g["cell_size"]) == (x0, y0, {"x": hx, "y": hy})
        assert g["column_count"] * 4 == g["row_stride"] and g["fields"] == [{"name": "c", "offset": 0, "type": 7}]
        assert np.array_equal(np.frombuffer(base64.b64decode(g["data"]), "<f4").reshape(c.shape), c)
    front = json.loads(rec.raw(views.FRONT_TOPIC)[-1][1])
    lines = front["entities"][0]["lines"]
    assert lines and all(len(ln["points"]) > 10 for ln in lines)
    t, c, (x0, y0, hx, hy) = fields[-1]
    for p in lines[0]["points"]:  # on the c = c0 front: the nearest cell centres straddle c0
        i, j = int((p["x"] - x0) / hx - 0.5), int((p["y"] - y0) / hy - 0.5)
        near = c[j:j + 2, i:i + 2]
        assert near.min() <= 0.1 <= near.max()
    src = front["entities"][1]
    assert [(s["pose"]["position"]["x"], s["pose"]["position"]["y"]) for s in src["spheres"]] == [(13, 3), (7, 7)]
    assert [x["text"] for x in src["texts"]] == ["S1", "S2"]
    errs = [m.decoder(m.Errors).decode(d) for _, d in rec.raw(K.errors)]
    truths = rec.truth()
    assert [e.step for e in errs] == [tr.step for tr in truths]
    for e, tr in zip(errs, truths, strict=True):
        assert e.tracking == pytest.approx(float(metrics.tracking_error(np.array(tr.c), tr.c0)), rel=1e-12)
        assert e.formation == pytest.approx(float(metrics.formation_error(np.array(tr.x))), rel=1e-12)


def _truth(step: int, ids: list[int]) -> m.Truth:
    n = len(ids)
    return m.Truth(step, 2 + step / 100, ids, [(float(i), 0.0) for i in ids], [0.0] * n, [0.1] * n, 0.1)


def _cmd(step: int, i: int) -> m.Command:
    return m.Command(step, 2 + step / 100, i, (0.0, 0.0), 0.0, (0.0, 0.0), False, "track", (i + 0.5, 1.0), 3.0)


def test_robots_scene_waits_for_the_step_commands_or_the_next_step():
    vb = views.ViewBuilder(robots_every=1)
    first = vb.feed(_truth(0, [1, 2, 3]))
    assert [v.topic for v in first] == [views.TF_TOPIC, K.errors]
    assert vb.feed(_cmd(0, 1)) == [] and vb.feed(_cmd(0, 2)) == []
    (scene,) = vb.feed(_cmd(0, 3))  # the last command of the step completes it
    assert scene.topic == views.ROBOTS_TOPIC and scene.log_time_ns == 2_000_000_000
    assert [v.topic for v in vb.feed(_truth(1, [1, 2, 3]))] == [K.errors]
    vb.feed(_cmd(1, 1))  # robots 2 and 3 never send step 1: the next Truth shows step 1 as it is
    out = vb.feed(_truth(2, [1, 3]))
    assert [v.topic for v in out] == [views.ROBOTS_TOPIC, K.errors]
    est = json.loads(out[0].data)["entities"][1]["spheres"]
    assert [e["pose"]["position"]["x"] for e in est] == [1.5, 2.5, 3.5]
    assert len(json.loads(out[1].data)) == 4 and json.loads(out[1].data)["formation"] is None  # two robots
    (last,) = vb.finish()
    assert json.loads(last.data)["entities"][0]["metadata"][0] == {"key": "step", "value": "2"}
    assert vb.finish() == []


def test_layout_shows_what_the_recording_has(small_run):
    """layouts/plume.json: a 3D panel on frame "world" with the views, a Plot of both indices."""
    layout = json.loads((Path(__file__).resolve().parents[2] / "layouts" / "plume.json").read_text())
    rec = read_recording(small_run)
    panels = layout["configById"]
    assert set(panels) == {layout["layout"]["first"], layout["layout"]["second"]}
    three_d = next(v for k, v in panels.items() if k.startswith("3D!"))
    assert three_d["followTf"] == views.FRAME
    assert set(three_d["topics"]) <= set(rec.topics)
    assert three_d["topics"][views.FIELD_TOPIC]["colorField"] == "c"
    plot = next(v for k, v in panels.items() if k.startswith("Plot!"))
    err = json.loads(rec.raw(K.errors)[-1][1])
    for p in plot["paths"]:  # message path: topic (an id and /ids, no leading slash needed) then .field
        topic, field = p["value"].rsplit(".", 1)
        assert topic == K.errors and field in err and p["timestampMethod"] == "receiveTime"
