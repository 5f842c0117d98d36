"""Decode what arrives on a key, or say in one phrase why it is refused.

Strict typed JSON decoding already refuses what must never change a run: a payload that is not JSON, a
message of the wrong type for its key, unknown fields, NaN or infinite numbers (msgspec writes NaN as null
and refuses 1e999 as out of range). This adds the checks that need the key: a robot's message must be
about the robot whose key it came on.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import msgspec

from schemas import messages as m
from schemas.keys import TABLE, Keys


class _Route(NamedTuple):
    """What a key says about the messages that arrive on it, worked out once per key."""

    kind: type
    decoder: msgspec.json.Decoder
    robot: int | None   # {i}: the robot a Sensors or Command is about, the receiver of a NeighbourMsg
    sender: int | None  # {j}: the sender of a NeighbourMsg


@functools.lru_cache(maxsize=65536)  # bounded: a flood of made-up keys must not grow it
def _route(keys: Keys, key: str) -> _Route | None:
    hit = keys.match(key)
    if hit is None:
        return None
    name, fields = hit
    kind = TABLE[name].kind
    i, j = fields.get("i"), fields.get("j")
    return _Route(kind, m.decoder(kind), None if i is None else int(i), None if j is None else int(j))


def decode(keys: Keys, key: str, data: bytes) -> tuple[msgspec.Struct | None, str | None]:
    """(message, None) if acceptable, else (None, reason)."""
    r = _route(keys, key)
    if r is None:
        return None, f"no message type for key {key}"
    try:
        msg = r.decoder.decode(data)
    except msgspec.ValidationError as e:
        return None, f"invalid {r.kind.__name__} ({e})"
    except msgspec.DecodeError:
        return None, f"undecodable payload ({len(data)} bytes)"
    kind = r.kind
    if (kind is m.Sensors or kind is m.Command) and msg.id != r.robot:
        return None, f"{kind.__name__} for robot {msg.id} on robot {r.robot}'s key"
    if kind is m.NeighbourMsg and (msg.sender != r.sender or msg.receiver != r.robot):
        return None, f"message {msg.sender}->{msg.receiver} on the key of {r.sender}->{r.robot}"
    return msg, None
