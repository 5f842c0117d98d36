"""A participant's last round trip (`Reporter.flush`) is answered by the router itself, which outlives everyone:
not by the coordinator, whose closing session left queries unanswered until their 30 s timeout."""

from __future__ import annotations

import time

from schemas.keys import Keys
from services.bus import BusParams, Node, free_port, open_router
from services.node import FLUSH_S, Reporter, serve_flush

K = Keys("flushtest")


def test_the_router_answers_the_last_round_trip_when_the_coordinator_is_gone():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router([endpoint]) as router, Node(BusParams(connect=(endpoint,))) as robot:
        serve_flush(router, K)
        with Node(BusParams(connect=(endpoint,))) as coordinator:  # the old target: gone before the robot leaves
            coordinator.serve(K("join"), lambda _q: b"")
        time.sleep(0.2)
        t0 = time.monotonic()
        reply = robot.query(K("flush"), FLUSH_S)
        Reporter(robot, K, "robot-1").flush()
        took = time.monotonic() - t0
    assert reply == b"" and took < 2.0, took
