"""Golden runs: the decoded /truth of three short runs, pinned by hash.

The hashes were computed with the commit the controller interface started from (4e61374, `plume-sim` with
`--law default`, `--law paper` and with sensor noise), so they show that turning the paper's laws into
controllers, the new wire format and the fast field step changed nothing the robots or the field do. The
scenario uses a uniform flow, so the flow solver cannot move it. A change that alters the physics or the laws
must regenerate them (`python -m tests.golden.test_golden`) and say why in its commit message.
"""

from __future__ import annotations

import hashlib
import struct
from pathlib import Path

import pytest

from schemas import scenario
from services.coordinator.sim import simulate

SCENARIO = Path(__file__).with_name("uniform-team.toml")
# (name, --set overrides, sha256 of the decoded /truth)
GOLDEN = [
    ("working method", {}, "7aa80af1cd1539b54fd121c92f123538e7538cddccc67eb6dc717ad0a741e217"),
    ("(18) and (19c) as printed", {"robots.control.follower": "printed", "robots.control.boundary": "printed"},
     "8a8cdf4717c2d8242456626118de8baa916f18aa6d7ad913515667f5c197e620"),
    ("sensor noise, seed 3", {"robots.noise.c": 0.002, "robots.noise.grad_c": 0.002, "seed": 3},
     "418ff791abc126a553999f4e32ba35a1925b083c754b0bfebfc29671930e4754"),
]


def truth_hash(truths) -> str:
    """sha256 over every step's (step, t, ids, x, y, theta, c, c0) as little-endian numbers: the wire format
    (tuples then, {x, y} objects now) does not enter it."""
    h = hashlib.sha256()
    for tr in truths:
        xs = [v for p in tr.x for v in (p.x, p.y)]
        h.update(struct.pack(f"<qd{len(tr.ids)}q", tr.step, tr.t, *tr.ids))
        h.update(struct.pack(f"<{len(xs)}d{len(tr.theta)}d{len(tr.c)}dd", *xs, *tr.theta, *tr.c, tr.c0))
    return h.hexdigest()


def golden_truth(settings: dict) -> str:
    sc = scenario.with_overrides(scenario.load(SCENARIO), settings=settings)
    run = simulate(sc)
    assert run.ok, run.reason
    return truth_hash(run.collector.recording().truth())


@pytest.mark.parametrize(("name", "settings", "digest"), GOLDEN, ids=[g[0] for g in GOLDEN])
def test_decoded_truth_is_the_golden_one(name, settings, digest):
    assert golden_truth(settings) == digest


if __name__ == "__main__":
    for name, settings, _ in GOLDEN:
        print(f"{name}: {golden_truth(settings)}")
