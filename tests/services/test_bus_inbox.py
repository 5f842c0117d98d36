"""A node's inbox with a quiet part (a robot's): quiet samples wake nobody and come before the sample that woke."""

from __future__ import annotations

import threading
import time

import pytest

from services.bus import BusParams, Node, free_port, open_router


@pytest.fixture
def pair():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_router([endpoint]) as _router, Node(BusParams(connect=(endpoint,))) as robot, \
            Node(BusParams(connect=(endpoint,))) as other:
        robot.listen("t/in/*", "t/in/wake", quiet="t/in/from/*")
        time.sleep(0.3)  # the subscribers are known to the router before anything is put
        yield robot, other


def test_quiet_samples_come_before_the_sample_that_woke(pair):
    robot, other = pair
    other.put("t/in/from/1", b"neighbour 1")
    other.put("t/in/from/2", b"neighbour 2")
    other.put("t/in/sensors", b"sensors")
    got = []
    while len(got) < 3:
        ev = robot.recv(5.0)
        assert ev is not None, got
        got.append(ev)
    assert got == [("t/in/from/1", b"neighbour 1"), ("t/in/from/2", b"neighbour 2"), ("t/in/sensors", b"sensors")]
    assert robot.counts.received["t/in/from/1"] == 1 and robot.counts.received["t/in/sensors"] == 1


def test_a_quiet_sample_wakes_nobody_and_is_there_at_the_next_look(pair):
    robot, other = pair
    threading.Timer(0.05, other.put, ("t/in/from/3", b"late neighbour")).start()
    t0 = time.monotonic()
    got = robot.recv(0.5)  # the sample comes after 0.05 s; the wait ends only at its timeout, which then has it
    assert time.monotonic() - t0 >= 0.45, "a quiet sample does not end a wait"
    assert got == ("t/in/from/3", b"late neighbour")
    assert robot.recv(0.0) is None


def test_poll_hands_out_what_is_in_in_recv_order_and_never_waits(pair):
    robot, other = pair
    t0 = time.monotonic()
    assert robot.poll() is None  # nothing in: at once
    assert time.monotonic() - t0 < 0.1
    other.put("t/in/from/1", b"neighbour 1")
    other.put("t/in/sensors", b"sensors")
    time.sleep(0.3)  # both have come in
    robot.post("event")
    got = []
    while (ev := robot.poll()) is not None:
        got.append(ev)
    assert got == [("t/in/from/1", b"neighbour 1"), ("t/in/sensors", b"sensors"), ("event", b"")]
    assert robot.counts.received["t/in/sensors"] == 1 and "t/in/wake" not in robot.counts.received
