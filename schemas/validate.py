"""Decode what arrives on a key, or say in one phrase why it is refused.

Strict typed JSON decoding already refuses what must never change a run: a payload that is not JSON, a
message of the wrong type for its key, unknown fields, NaN or infinite numbers (msgspec writes NaN as null
and refuses 1e999 as out of range). This adds the checks that need the key: a robot's message must be
about the robot whose key it came on.
"""

from __future__ import annotations

import msgspec

from schemas import messages as m
from schemas.keys import TABLE, Keys


def decode(keys: Keys, key: str, data: bytes) -> tuple[msgspec.Struct | None, str | None]:
    """(message, None) if acceptable, else (None, reason)."""
    hit = keys.match(key)
    if hit is None:
        return None, f"no message type for key {key}"
    name, fields = hit
    kind = TABLE[name].kind
    try:
        msg = m.decoder(kind).decode(data)
    except msgspec.ValidationError as e:
        return None, f"invalid {kind.__name__} ({e})"
    except msgspec.DecodeError:
        return None, f"undecodable payload ({len(data)} bytes)"
    if isinstance(msg, m.Sensors | m.Command) and msg.id != int(fields["i"]):
        return None, f"{kind.__name__} for robot {msg.id} on robot {fields['i']}'s key"
    if isinstance(msg, m.NeighbourMsg) and (msg.sender, msg.receiver) != (int(fields["j"]), int(fields["i"])):
        return None, f"message {msg.sender}->{msg.receiver} on the key of {fields['j']}->{fields['i']}"
    return msg, None
