"""Live: `plume-up --foxglove --foxglove-port P` serves the views on a Foxglove WebSocket while the run goes on.

A real run on loopback, a WebSocket client speaking the Foxglove protocol (serverInfo, advertise, subscribe,
binary message data, opcode 0x01); every process is killed at the end, whatever happens.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import struct
import subprocess
import sys
import time

import pytest

from recordings import views
from services.bus import free_port
from tests.conftest import kill_run, processes_started_by

websockets = pytest.importorskip("websockets")
pytestmark = pytest.mark.slow

# foxglove-sdk 0.30 accepts only "foxglove.sdk.v1", the same protocol as "foxglove.websocket.v1" renamed;
# a client offers both, as current Foxglove apps do.
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
MESSAGE_DATA = 0x01


async def _first_scene(url: str, deadline: float) -> tuple[str, list[dict], int, dict]:
    """Connect (retrying until the recorder serves), subscribe to the robots' view, return its first message:
    (subprotocol, channels advertised, log time, the decoded SceneUpdate)."""
    while True:
        try:
            ws = await websockets.connect(url, subprotocols=SUBPROTOCOLS, open_timeout=2)
            break
        except (OSError, websockets.exceptions.InvalidHandshake):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)
    async with ws:
        channels: list[dict] = []
        while time.monotonic() < deadline:
            frame = await asyncio.wait_for(ws.recv(), timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(frame, str):
                op = json.loads(frame)
                if op["op"] == "advertise":
                    channels += op["channels"]
                    robots = [c["id"] for c in op["channels"] if c["topic"] == views.ROBOTS_TOPIC]
                    if robots:
                        await ws.send(json.dumps({"op": "subscribe",
                                                  "subscriptions": [{"id": 1, "channelId": robots[0]}]}))
            elif frame[0] == MESSAGE_DATA:
                sub, log_time = struct.unpack_from("<IQ", frame, 1)
                assert sub == 1
                return ws.subprotocol, channels, log_time, json.loads(frame[13:])
        raise TimeoutError("no message data from the live view")


def test_live_view_during_a_run(tmp_path):
    port = free_port()
    out = tmp_path / "live.mcap"
    p = subprocess.Popen([sys.executable, "-c", "from services.coordinator.up import main; raise SystemExit(main())",
                          "--robots", "3", "--duration", "30", "--out", str(out), "--no-progress",
                          "--foxglove", "--foxglove-port", str(port)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        proto, channels, log_time, scene = asyncio.run(_first_scene(f"ws://127.0.0.1:{port}",
                                                                    time.monotonic() + 90))
        assert p.poll() is None, "the run is still going"
        os.kill(p.pid, signal.SIGINT)  # enough seen: end the run the way Ctrl-C does
        p.communicate(timeout=30)
    finally:
        kill_run(p)
    assert proto in SUBPROTOCOLS
    by_topic = {c["topic"]: c for c in channels}
    assert {views.FIELD_TOPIC, views.FRONT_TOPIC, views.ROBOTS_TOPIC, views.TF_TOPIC} <= set(by_topic)
    robots = by_topic[views.ROBOTS_TOPIC]
    assert (robots["encoding"], robots["schemaName"], robots["schemaEncoding"]) == \
        ("json", "foxglove.SceneUpdate", "jsonschema")
    assert json.loads(robots["schema"]) == views.SCHEMAS["foxglove.SceneUpdate"]
    ts = scene["entities"][0]["timestamp"]
    assert log_time == ts["sec"] * 10**9 + ts["nsec"] >= 2 * 10**9  # simulation time, from t_deploy = 2 s
    assert len(scene["entities"][0]["spheres"]) == 2 and len(scene["entities"][0]["cubes"]) == 1
    assert processes_started_by(p.pid) == []
