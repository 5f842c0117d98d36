"""Messages and keys: JSON round trip, strict decoding, schemas fit for MCAP, one place for key names."""

import json
import math

import msgspec
import pytest

from schemas import messages as m
from schemas.keys import Keys
from schemas.validate import decode

K = Keys()
SENS = m.Sensors(step=3, t=2.03, id=4, x=(1.0, 2.0), theta=0.1, c=0.1 + 1e-17, grad_c=(0.3, -0.2),
                 laplacian_c=-1.5, v=(0.25, 1 / 3))


def test_round_trip_is_exact():
    assert m.decoder(m.Sensors).decode(m.encode(SENS)) == SENS


@pytest.mark.parametrize("kind", m.ALL)
def test_json_schema_root_is_an_object(kind):
    s = json.loads(m.json_schema(kind))
    assert s["type"] == "object" and s["title"] == m.schema_name(kind)
    assert ("properties" in s and "step" in s["properties"]) or kind is m.Stats


def test_non_finite_numbers_never_decode():
    as_null = m.encode(msgspec.structs.replace(SENS, c=math.nan))  # msgspec writes NaN as null
    assert decode(K, K.sensors(4), as_null)[0] is None
    literal = m.encode(SENS).replace(b'"c":0.1', b'"c":NaN')
    assert decode(K, K.sensors(4), literal)[0] is None
    big = m.encode(SENS).replace(b'"c":0.1', b'"c":1e999')
    assert decode(K, K.sensors(4), big)[0] is None


@pytest.mark.parametrize(("key", "data", "why"), [
    (K.sensors(4), b"\x00\xffgarbage", "undecodable"),
    (K.sensors(4), m.encode(m.Tick(step=1, t=0.0)), "invalid Sensors"),
    (K.sensors(5), m.encode(SENS), "robot 4 on robot 5"),
    (K.to(3, 4), m.encode(m.NeighbourMsg(step=1, t=0.0, sender=2, receiver=4, x_hat=(0, 0), a_grad_c=(0, 1),
                                         boundary=False)), "2->4 on key 3->4"),
    ("plume/elsewhere", b"{}", "no message type"),
    ("plume/robot/x/cmd", b"{}", "no message type"),
])
def test_bad_input_is_refused_with_a_reason(key, data, why):
    msg, reason = decode(K, key, data)
    assert msg is None and why in reason


def test_every_key_maps_to_its_type():
    assert K.kind_of(K.tick) is m.Tick
    assert K.kind_of(K.sensors(7)) is m.Sensors
    assert K.kind_of(K.cmd(7)) is m.Command
    assert K.kind_of(K.to(7, 8)) is m.NeighbourMsg
    assert K.kind_of(K.truth) is m.Truth and K.kind_of(K.field) is m.FieldSnapshot
    assert K.kind_of(K.stats("robot-3")) is m.Stats
    assert K.parse_robot(K.to(7, 8)) == (7, "to", 8)


def test_prefix_is_checked():
    with pytest.raises(ValueError, match="prefix"):
        Keys("plume/*")
