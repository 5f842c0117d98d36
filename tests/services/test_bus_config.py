"""A zenoh config file is used as written: its mode and its connect endpoints hold unless a flag names them."""

from __future__ import annotations

import json
import time

import pytest
import zenoh

from services.bus import BusParams, Node, free_port, make_config, router_params
from services.errors import BusError


def _router(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def _file(tmp_path, endpoint: str, mode: str = "client"):
    f = tmp_path / "mine.json5"
    f.write_text(json.dumps({"mode": mode, "connect": {"endpoints": [endpoint]},
                             "scouting": {"multicast": {"enabled": False}}}))
    return f


def test_the_endpoint_a_config_file_names_is_the_one_dialled(tmp_path):
    port = free_port()  # not plume's default 7447: only the file names it
    router = _router(port)
    try:
        got = []
        sub = router.declare_subscriber("test/**", lambda s: got.append(s.payload.to_bytes()))
        with Node(BusParams(config_file=_file(tmp_path, f"tcp/127.0.0.1:{port}"))) as node:
            node.put("test/hello", b"through the file's endpoint")
            deadline = time.monotonic() + 5.0
            while not got and time.monotonic() < deadline:
                time.sleep(0.01)
        assert got == [b"through the file's endpoint"]
        del sub
    finally:
        router.close()


def test_a_file_whose_endpoint_has_no_router_fails_and_names_the_file(tmp_path):
    f = _file(tmp_path, f"tcp/127.0.0.1:{free_port()}")
    with pytest.raises(BusError, match=str(f.name)):
        Node(BusParams(config_file=f))


def test_flags_override_only_what_they_name(tmp_path):
    f = _file(tmp_path, "tcp/127.0.0.1:1", mode="peer")
    conf = make_config(BusParams(config_file=f, connect=("tcp/127.0.0.1:2",)))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:2"]
    assert json.loads(conf.get_json("mode")) == "peer"
    conf = make_config(BusParams(config_file=f, mode="client"))
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(conf.get_json("mode")) == "client"


def test_the_embedded_router_spends_no_time_scouting():
    """zenoh's routers look for other routers and peers for `scouting/delay` (500 ms) before their open returns;
    ours is dialled by everyone and dials no one, with multicast scouting off."""
    conf = make_config(router_params(["tcp/127.0.0.1:7447"], (("transport/unicast/max_sessions", "2000"),)))
    assert json.loads(conf.get_json("mode")) == "router"
    assert json.loads(conf.get_json("scouting/delay")) == 0
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/unicast/max_sessions")) == 2000  # what the caller adds holds
