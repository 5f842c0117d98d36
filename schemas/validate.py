"""Decode what arrives on a key, or say in one phrase why it is refused.

Strict typed JSON decoding already refuses what must never change a run: a payload that is not JSON, a
message of the wrong type for its key, unknown fields, NaN or infinite numbers (msgspec writes NaN as null
and refuses 1e999 as out of range). This adds the checks that need the key: a robot's message must be
about the robot whose key it came on.
"""

from __future__ import annotations

import msgspec

from schemas import messages as m
from schemas.keys import Keys


def decode(keys: Keys, key: str, data: bytes) -> tuple[msgspec.Struct | None, str | None]:
    """(message, None) if acceptable, else (None, reason)."""
    kind = keys.kind_of(key)
    if kind is None:
        return None, f"no message type for key {key}"
    try:
        msg = m.decoder(kind).decode(data)
    except msgspec.ValidationError as e:
        return None, f"invalid {kind.__name__} ({e})"
    except msgspec.DecodeError:
        return None, f"undecodable payload ({len(data)} bytes)"
    if isinstance(msg, m.Sensors | m.Command):
        rid, _, _ = keys.parse_robot(key)
        if msg.id != rid:
            return None, f"{kind.__name__} for robot {msg.id} on robot {rid}'s key"
    elif isinstance(msg, m.NeighbourMsg):
        sender, _, receiver = keys.parse_robot(key)
        if (msg.sender, msg.receiver) != (sender, receiver):
            return None, f"message {msg.sender}->{msg.receiver} on key {sender}->{receiver}"
    return msg, None
