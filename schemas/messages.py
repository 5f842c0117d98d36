"""Every message that crosses the bus: frozen msgspec structs, JSON on the wire.

Each carries the step number `step` and the simulation time `t` (seconds) of the step it belongs to;
a receiver never uses a message of another step in its place (DESIGN.md, "Determinism").
Vectors are [x, y] in the world frame, metres and metres per second.
"""

from __future__ import annotations

import msgspec

Vec = tuple[float, float]


class _Msg(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    pass


class Tick(_Msg):
    """Coordinator -> all: start step `step`. The environment answers with sensors, then `EnvDone`."""

    step: int
    t: float


class EnvDone(_Msg):
    """Environment -> coordinator: the commands of `step` are applied and the world is at t + dt."""

    step: int
    t: float
    commands: int


class Sensors(_Msg):
    """Environment -> robot `id`: its own sensors at step `step` (Assumption 1)."""

    step: int
    t: float
    id: int
    x: Vec                 # position x_r
    theta: float           # heading theta_r (rad)
    c: float               # concentration c_r
    grad_c: Vec            # gradient of c at x_r
    laplacian_c: float     # Laplacian of c at x_r
    v: Vec                 # flow velocity v_r
    epoch: int = 0         # the chain (Topology epoch) the environment is running this step with


class Command(_Msg):
    """Robot `id` -> environment: body-frame command for `step` (eq. 3), and what produced it."""

    step: int
    t: float
    id: int
    tau: Vec               # surge, sway (body frame), after saturation
    r: float               # yaw rate (rad/s) of the heading law
    u: Vec                 # world-frame velocity the law asked for, before saturation
    saturated: bool        # |u| exceeded v_max and was scaled down
    mode: str              # "track" | "climb" | "hold" (see services.agent.laws)
    x_hat: Vec             # observer estimate after this step
    k4: float              # tangential speed used this step
    switched: bool = False # boundary robot running (18)


class NeighbourMsg(_Msg):
    """Robot `sender` -> robot `receiver`: what the receiver's law needs of the sender at `step`."""

    step: int
    t: float
    sender: int
    receiver: int
    x_hat: Vec             # sender's observer estimate
    a_grad_c: Vec          # A grad c at the sender (the printed law (19c) needs it)
    boundary: bool         # the sender is a boundary robot


class Topology(_Msg):
    """Coordinator -> robots, environment: the chain from step `step` on, after a robot is lost.

    The initial chain (1..n) needs no message; each change increments `epoch`, and the environment stamps
    every Sensors message with the epoch it runs, so a robot never computes a step with an outdated chain.
    """

    step: int
    t: float
    ids: list[int]         # robots still running, in chain order; ids[0] and ids[-1] are the boundary robots
    epoch: int
    lost: list[int] = []   # the robots this change removes


class Stop(_Msg):
    """Coordinator -> all: the run ends (normally or not); processes finish and exit."""

    step: int
    t: float
    reason: str
    ok: bool


class Truth(_Msg):
    """Environment -> recorder: the ground truth of `step`, before its commands are applied."""

    step: int
    t: float
    ids: list[int]
    x: list[Vec]
    theta: list[float]
    c: list[float]
    c0: float


class FieldSnapshot(_Msg):
    """Environment -> recorder: the concentration field at `step`, every `clock.field_every` seconds.

    `c` is float32 little-endian, shape (ny, nx), row-major: c[j, i] at the cell centre
    (x0 + (i + 0.5) hx, y0 + (j + 0.5) hy). msgspec carries bytes as base64 in JSON.
    """

    step: int
    t: float
    x0: float
    y0: float
    hx: float
    hy: float
    nx: int
    ny: int
    c: bytes


class Errors(_Msg):
    """The paper's two indices at `step` (Section V.C), for plotting while replaying."""

    step: int
    t: float
    tracking: float
    formation: float | None


class Diagnostic(_Msg):
    """Any process -> recorder: an event worth knowing (late participant, lost robot, dropped message)."""

    step: int
    t: float
    source: str
    level: str             # "info" | "warning" | "error"
    event: str
    detail: str = ""
    wall: float = 0.0      # when it happened in real time (Unix seconds), to measure how fast faults are noticed


class Stats(_Msg):
    """Any process -> recorder, last thing before it exits: what it published and received, per key."""

    source: str
    published: dict[str, int]
    received: dict[str, int]
    dropped: dict[str, int] = {}
    cpu_ready_s: float = 0.0  # CPU seconds the process had used when it joined the run (imports, flow, ...)
    cpu_s: float = 0.0        # CPU seconds at the end


ALL = (Tick, EnvDone, Sensors, Command, NeighbourMsg, Topology, Stop, Truth, FieldSnapshot, Errors, Diagnostic, Stats)

_encoder = msgspec.json.Encoder()


def encode(msg: msgspec.Struct) -> bytes:
    return _encoder.encode(msg)


_decoders: dict[type, msgspec.json.Decoder] = {}


def decoder(kind: type) -> msgspec.json.Decoder:
    """A cached strict decoder for one message type."""
    d = _decoders.get(kind)
    if d is None:
        d = _decoders[kind] = msgspec.json.Decoder(kind)
    return d


def json_schema(kind: type) -> bytes:
    """JSON Schema of a message type with its definition lifted to the root (MCAP needs an object)."""
    s = msgspec.json.schema(kind)
    defs = s.pop("$defs", {})
    ref = s.get("$ref", "")
    name = ref.rsplit("/", 1)[-1]
    root = dict(defs.pop(name)) if name in defs else s
    if defs:
        root["$defs"] = defs
    root["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    root["title"] = f"plume.{kind.__name__}"
    return msgspec.json.encode(root)


def schema_name(kind: type) -> str:
    return f"plume.{kind.__name__}"
