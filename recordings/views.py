"""Foxglove views of a run, made from its own messages: pure (messages in, view JSON bytes out; no bus, no file).

What a recording (or the live server) shows in Foxglove's 3D panel, like the paper's Fig. 6:

- `/view/field`  `foxglove.Grid`, the concentration c (float32 field "c"), one per FieldSnapshot (0.25 s simulated);
- `/view/front`  `foxglove.SceneUpdate`, the c = c0 contour of that snapshot and the sources, at the same rate;
- `/view/robots` `foxglove.SceneUpdate`, every `robots_every` steps: boundary robots (first and last id of the chain)
  as red spheres, followers as blue cubes turned to their heading, each robot's estimate x_hat as a small yellow
  sphere, and the chain as a white line through the robots in chain order (the paper's Fig. 1);
- `/view/tf`     `foxglove.FrameTransform` map -> world (identity), so the 3D panel has a frame;
- `<prefix>/analysis/errors` `plume.Errors` every step: the paper's two indices, for the Plot panel.

Every view's `timestamp` is the simulation time of the message it comes from; so is its log time (Foxglove places
3D messages by `timestamp`). The schemas stored with the channels are Foxglove's published JSON Schemas (those in
shared/foxglove-schemas, MIT) rebuilt here without their descriptions, so a recorder installed without that folder
still writes them; a test checks they are the published ones.
"""

from __future__ import annotations

import math
from typing import Any

import msgspec
import numpy as np

from recordings import metrics
from recordings.front import front_curves
from recordings.mcap_io import View, time_ns
from schemas import messages as m
from schemas.keys import Keys
from schemas.wire import schema_bytes
from schemas.scenario import Scenario

FRAME, PARENT_FRAME = "world", "map"
FIELD_TOPIC, FRONT_TOPIC, ROBOTS_TOPIC, TF_TOPIC = "/view/field", "/view/front", "/view/robots", "/view/tf"
ROBOTS_PERIOD_S = 0.05  # scene of the robots at 20 Hz simulated: smooth to watch, a fifth of a per-step scene's bytes
NS = 1_000_000_000


# --- Foxglove's JSON Schemas (https://github.com/foxglove/foxglove-sdk, schemas/jsonschema), without descriptions ---

_N, _S, _B = {"type": "number"}, {"type": "string"}, {"type": "boolean"}
_U = {"type": "integer", "minimum": 0}
_NSEC = {"type": "integer", "minimum": 0, "maximum": NS - 1}


def _obj(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": props, "required": list(props)}


def _arr(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


def _enum(title: str, *names: str) -> dict[str, Any]:
    return {"title": title, "oneOf": [{"title": n, "const": i} for i, n in enumerate(names)]}


def _vec(title: str, axes: str) -> dict[str, Any]:
    return _obj(title, dict.fromkeys(axes, _N))


_TIME = {"type": "object", "title": "time", "properties": {"sec": _U, "nsec": _NSEC}}
_DURATION = {"type": "object", "title": "duration", "properties": {"sec": {"type": "integer"}, "nsec": _NSEC}}
_V3, _P3, _Q = _vec("foxglove.Vector3", "xyz"), _vec("foxglove.Point3", "xyz"), _vec("foxglove.Quaternion", "xyzw")
_COLOR = _vec("foxglove.Color", "rgba")
_POSE = _obj("foxglove.Pose", {"position": _V3, "orientation": _Q})
_B64 = {"type": "string", "contentEncoding": "base64"}
_SHAPE = {"pose": _POSE, "size": _V3, "color": _COLOR}
_PRIMITIVES = {
    "arrows": _obj("foxglove.ArrowPrimitive", {"pose": _POSE, "shaft_length": _N, "shaft_diameter": _N,
                                               "head_length": _N, "head_diameter": _N, "color": _COLOR}),
    "cubes": _obj("foxglove.CubePrimitive", _SHAPE),
    "spheres": _obj("foxglove.SpherePrimitive", _SHAPE),
    "cylinders": _obj("foxglove.CylinderPrimitive", {"pose": _POSE, "size": _V3, "bottom_scale": _N,
                                                     "top_scale": _N, "color": _COLOR}),
    "lines": _obj("foxglove.LinePrimitive", {
        "type": _enum("foxglove.LineType", "LINE_STRIP", "LINE_LOOP", "LINE_LIST"), "pose": _POSE,
        "thickness": _N, "scale_invariant": _B, "points": _arr(_P3), "color": _COLOR, "colors": _arr(_COLOR),
        "indices": _arr(_U)}),
    "triangles": _obj("foxglove.TriangleListPrimitive", {"pose": _POSE, "points": _arr(_P3), "color": _COLOR,
                                                         "colors": _arr(_COLOR), "indices": _arr(_U)}),
    "texts": _obj("foxglove.TextPrimitive", {"pose": _POSE, "billboard": _B, "font_size": _N,
                                             "scale_invariant": _B, "color": _COLOR, "text": _S}),
    "models": _obj("foxglove.ModelPrimitive", {"pose": _POSE, "scale": _V3, "color": _COLOR, "override_color": _B,
                                               "url": _S, "media_type": _S, "data": _B64}),
}
_ENTITY = _obj("foxglove.SceneEntity", {
    "timestamp": _TIME, "frame_id": _S, "id": _S, "lifetime": _DURATION, "frame_locked": _B,
    "metadata": _arr(_obj("foxglove.KeyValuePair", {"key": _S, "value": _S})),
    **{k: _arr(v) for k, v in _PRIMITIVES.items()}})
_NUMERIC = _enum("foxglove.NumericType", "UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32",
                 "FLOAT32", "FLOAT64")
SCHEMAS: dict[str, dict[str, Any]] = {
    "foxglove.Grid": _obj("foxglove.Grid", {
        "timestamp": _TIME, "frame_id": _S, "pose": _POSE, "column_count": _U,
        "cell_size": _vec("foxglove.Vector2", "xy"), "row_stride": _U, "cell_stride": _U,
        "fields": _arr(_obj("foxglove.PackedElementField", {"name": _S, "offset": _U, "type": _NUMERIC})),
        "data": _B64}),
    "foxglove.SceneUpdate": _obj("foxglove.SceneUpdate", {
        "deletions": _arr(_obj("foxglove.SceneEntityDeletion", {
            "timestamp": _TIME, "type": _enum("foxglove.SceneEntityDeletionType", "MATCHING_ID", "ALL"), "id": _S})),
        "entities": _arr(_ENTITY)}),
    "foxglove.FrameTransform": _obj("foxglove.FrameTransform", {
        "timestamp": _TIME, "parent_frame_id": _S, "child_frame_id": _S, "translation": _V3, "rotation": _Q}),
}
for _name, _s in SCHEMAS.items():
    _s["$comment"] = "Foxglove's published JSON Schema (foxglove-sdk, MIT) without its descriptions"
SCHEMA_BYTES = {name: msgspec.json.encode(s) for name, s in SCHEMAS.items()}
FLOAT32 = 7  # foxglove.NumericType

# --- the messages ---

_Q0 = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_POSE0 = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _Q0}
RED, BLUE = {"r": 0.9, "g": 0.1, "b": 0.1, "a": 1.0}, {"r": 0.15, "g": 0.35, "b": 1.0, "a": 1.0}
YELLOW, WHITE = {"r": 1.0, "g": 0.9, "b": 0.1, "a": 1.0}, {"r": 1.0, "g": 1.0, "b": 1.0, "a": 0.8}
MAGENTA = {"r": 1.0, "g": 0.2, "b": 1.0, "a": 1.0}
Z_FRONT, Z_CHAIN, Z_ROBOTS = 0.02, 0.04, 0.1  # above the grid (z = 0), so nothing hides behind the field


def stamp(t_ns: int) -> dict[str, int]:
    """Foxglove `time` of a log time in nanoseconds."""
    return {"sec": t_ns // NS, "nsec": t_ns % NS}


def _pose(p: tuple[float, float] | list[float], z: float, yaw: float | None = None) -> dict[str, Any]:
    q = _Q0 if yaw is None else {"x": 0.0, "y": 0.0, "z": round(math.sin(yaw / 2), 5), "w": round(math.cos(yaw / 2), 5)}
    return {"position": {"x": round(p[0], 4), "y": round(p[1], 4), "z": z}, "orientation": q}


def _shape(p: tuple[float, float] | list[float], z: float, size: float, color: dict, yaw: float | None = None) -> dict:
    return {"pose": _pose(p, z, yaw), "size": {"x": size, "y": size, "z": size}, "color": color}


def _line(points: np.ndarray | list, z: float, thickness: float, color: dict, loop: bool = False) -> dict[str, Any]:
    pts = [{"x": round(float(x), 4), "y": round(float(y), 4), "z": z} for x, y in points]
    return {"type": 1 if loop else 0, "pose": _POSE0, "thickness": thickness, "scale_invariant": False,
            "points": pts, "color": color, "colors": [], "indices": []}


def entity(id_: str, ts: dict[str, int], frame: str = FRAME, metadata: dict[str, str] | None = None,
           **primitives: list[dict]) -> dict[str, Any]:
    """A SceneEntity with every list the schema requires (lifetime 0: it stays until replaced by its id)."""
    e: dict[str, Any] = {"timestamp": ts, "frame_id": frame, "id": id_, "lifetime": {"sec": 0, "nsec": 0},
                         "frame_locked": False,
                         "metadata": [{"key": k, "value": v} for k, v in (metadata or {}).items()]}
    e.update({k: primitives.get(k, []) for k in _PRIMITIVES})
    return e


class ViewBuilder:
    """Fed every message of a run in recording order; returns the views each one completes.

    The robots' scene of step k waits for the Commands of step k (their x_hat) and goes out when the last one
    arrives, or at the next Truth with whatever came (a robot that died), or at `finish()`.
    """

    def __init__(self, keys: Keys | None = None, *, c0: float | None = None,
                 sources: tuple[tuple[float, float], ...] | list = (), robots_every: int = 5,
                 robot_size: float = 0.35, source_radius: float = 0.25) -> None:
        self.keys = keys or Keys()
        self.c0, self.sources, self.robots_every = c0, [tuple(s) for s in sources], max(1, robots_every)
        self.robot_size, self.source_radius = robot_size, source_radius
        self._pending: m.Truth | None = None   # the Truth whose scene waits for its step's commands
        self._waiting: set[int] = set()        # robots whose command of that step has not come yet
        self._x_hat: dict[int, tuple[float, float]] = {}  # latest estimate of each robot
        self._last: m.Truth | None = None
        self._shown = -1  # step of the last robots' scene
        self._tf_sent = False
        self._errors_schema = schema_bytes(m.Errors)

    @classmethod
    def for_scenario(cls, sc: Scenario, keys: Keys | None = None) -> ViewBuilder:
        """Sizes from the domain, c0 and the sources from the scenario, the robots' scene every 0.05 s simulated."""
        extent = max(sc.domain.x[1] - sc.domain.x[0], sc.domain.y[1] - sc.domain.y[0])
        return cls(keys, c0=sc.robots.control.c0, sources=sc.plume.sources,
                   robots_every=max(1, round(ROBOTS_PERIOD_S / sc.clock.dt)), robot_size=round(extent / 80, 3),
                   source_radius=sc.plume.source_radius)

    def channels(self) -> list[tuple[str, str, bytes, str, str]]:
        """(topic, schema name, schema, schema encoding, message encoding) of every channel this builder writes
        (the live server advertises them)."""
        js = ("jsonschema", "json")
        return [(FIELD_TOPIC, "foxglove.Grid", SCHEMA_BYTES["foxglove.Grid"], *js),
                (FRONT_TOPIC, "foxglove.SceneUpdate", SCHEMA_BYTES["foxglove.SceneUpdate"], *js),
                (ROBOTS_TOPIC, "foxglove.SceneUpdate", SCHEMA_BYTES["foxglove.SceneUpdate"], *js),
                (TF_TOPIC, "foxglove.FrameTransform", SCHEMA_BYTES["foxglove.FrameTransform"], *js),
                (self.keys("errors"), m.schema_name(m.Errors), self._errors_schema, *js)]

    def topics(self) -> set[str]:
        """Topics written by the views, not published on the bus (a count of bus traffic leaves them out)."""
        return {c[0] for c in self.channels()}

    def feed(self, msg: msgspec.Struct) -> list[View]:
        """The views `msg` completes (often none)."""
        out: list[View] = []
        if isinstance(msg, m.Truth):
            if not self._tf_sent:
                out.append(self._tf(msg.t))
            out += self._on_truth(msg)
        elif isinstance(msg, m.Command):
            est = msg.telemetry.get("x_hat")
            if isinstance(est, dict) and isinstance(est.get("x"), float | int) and isinstance(est.get("y"), float | int):
                self._x_hat[msg.id] = (float(est["x"]), float(est["y"]))
            if self._pending is not None and msg.step == self._pending.step:
                self._waiting.discard(msg.id)
                if not self._waiting:
                    out += self._emit_pending()
        elif isinstance(msg, m.FieldSnapshot):
            out += [self._grid(msg), self._tf(msg.t), self._front(msg)]
        return out

    def finish(self) -> list[View]:
        """At the end of the run: the scene still waiting, and the last step's if it was not shown."""
        out = self._emit_pending()
        if self._last is not None and self._last.step != self._shown:
            out.append(self._robots(self._last))
        return out

    def _emit_pending(self) -> list[View]:
        tr, self._pending = self._pending, None
        return [] if tr is None else [self._robots(tr)]

    def _view(self, topic: str, schema_name: str, t: float, body: dict[str, Any] | bytes) -> View:
        data = body if isinstance(body, bytes) else msgspec.json.encode(body)
        schema = self._errors_schema if schema_name == m.schema_name(m.Errors) else SCHEMA_BYTES[schema_name]
        return View(topic, schema_name, schema, data, max(0, time_ns(t)))

    def _on_truth(self, tr: m.Truth) -> list[View]:
        out = self._emit_pending()
        self._last, self.c0 = tr, tr.c0
        if not tr.ids:
            return out
        n = len(tr.ids)
        xy = [(p.x, p.y) for p in tr.x]
        form = metrics.formation_error(np.asarray(xy, dtype=float).reshape(n, 2))
        err = m.Errors(step=tr.step, t=tr.t, tracking=float(metrics.tracking_error(np.asarray(tr.c), tr.c0)),
                       formation=msgspec.UNSET if form is None else float(form))
        out.append(self._view(self.keys("errors"), m.schema_name(m.Errors), tr.t, m.encode(err)))
        if tr.step % self.robots_every == 0:
            self._pending, self._waiting = tr, set(tr.ids)
        return out

    def _robots(self, tr: m.Truth) -> View:
        """Fig. 1/6 of the paper: boundary robots red, followers blue (turned to their heading), x_hat yellow."""
        self._shown = tr.step
        ts, s, n = stamp(max(0, time_ns(tr.t))), self.robot_size, len(tr.ids)
        x = [(p.x, p.y) for p in tr.x]
        ends = [0, n - 1] if n > 1 else [0]
        robots = entity("robots", ts, metadata={"step": str(tr.step), "ids": " ".join(map(str, tr.ids))},
                        spheres=[_shape(x[i], Z_ROBOTS, s, RED) for i in ends],
                        cubes=[_shape(x[i], Z_ROBOTS, s, BLUE, tr.theta[i]) for i in range(1, n - 1)])
        est = entity("estimates", ts, spheres=[_shape(self._x_hat[i], Z_ROBOTS, s / 3, YELLOW)
                                               for i in tr.ids if i in self._x_hat])
        chain = entity("chain", ts, lines=[_line(x, Z_CHAIN, s / 6, WHITE)] if n > 1 else [])
        return self._view(ROBOTS_TOPIC, "foxglove.SceneUpdate", tr.t,
                          {"deletions": [], "entities": [robots, est, chain]})

    def _grid(self, f: m.FieldSnapshot) -> View:
        return self._view(FIELD_TOPIC, "foxglove.Grid", f.t, {
            "timestamp": stamp(max(0, time_ns(f.t))), "frame_id": FRAME,
            "pose": {"position": {"x": f.x0, "y": f.y0, "z": 0.0}, "orientation": _Q0},  # corner of cell (0, 0)
            "column_count": f.nx, "cell_size": {"x": f.hx, "y": f.hy}, "row_stride": 4 * f.nx, "cell_stride": 4,
            "fields": [{"name": "c", "offset": 0, "type": FLOAT32}], "data": f.c})  # bytes: base64 in JSON

    def _front(self, f: m.FieldSnapshot) -> View:
        """The c = c0 contour of the snapshot (contourpy, on the cell centres) and the sources."""
        ts = stamp(max(0, time_ns(f.t)))
        lines = []
        if self.c0 is not None:
            c = m.unpack_grid(f.c, f.ny, f.nx)
            for cv in front_curves(c, (f.x0, f.y0, f.hx, f.hy), self.c0):
                pts = cv.points[:-1] if cv.closed else cv.points
                lines.append(_line(pts, Z_FRONT, self.robot_size / 4, MAGENTA, loop=cv.closed))
        d = 2 * self.source_radius
        src = entity("sources", ts, spheres=[_shape(p, Z_FRONT, d, WHITE) for p in self.sources],
                     texts=[{"pose": _pose((p[0] + d, p[1] + d), Z_ROBOTS), "billboard": True, "font_size": 14.0,
                             "scale_invariant": True, "color": WHITE, "text": f"S{k}"}
                            for k, p in enumerate(self.sources, 1)])
        front = entity("front", ts, metadata={"c0": repr(self.c0)}, lines=lines)
        return self._view(FRONT_TOPIC, "foxglove.SceneUpdate", f.t, {"deletions": [], "entities": [front, src]})

    def _tf(self, t: float) -> View:
        self._tf_sent = True
        return self._view(TF_TOPIC, "foxglove.FrameTransform", t, {
            "timestamp": stamp(max(0, time_ns(t))), "parent_frame_id": PARENT_FRAME, "child_frame_id": FRAME,
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0}, "rotation": _Q0})


__all__ = ["FIELD_TOPIC", "FRAME", "FRONT_TOPIC", "ROBOTS_TOPIC", "SCHEMAS", "SCHEMA_BYTES", "TF_TOPIC", "View",
           "ViewBuilder", "entity", "stamp"]
