"""The floor of a lock-step step: a tick out, N no-op processes' acks back, through the same router.

`python -m services.coordinator.barrier --id I --connect EP` is one no-op participant; `measure(...)` is the
ticking side. `plume-bench bus` puts a full step's time next to this floor.
"""

from __future__ import annotations

import argparse
import os
import queue
import subprocess
import sys
import time

from schemas import messages as m
from schemas.keys import Keys
from services.bus import PARENT_GONE, BusParams, Node


def _ack_key(keys: Keys, i: int) -> str:
    return f"{keys.prefix}/bench/ack/{i}"


def participant(i: int, params: BusParams, prefix: str) -> int:
    keys = Keys(prefix)
    with Node(params) as node:
        node.subscribe(keys.tick)
        node.subscribe(keys.stop)
        ack = node.publisher(_ack_key(keys, i))
        node.token(keys.alive("robot", i))
        while True:
            key, data = node.inbox.get()
            if key in (keys.stop, PARENT_GONE):
                return 0
            ack.put(data)


def measure(node: Node, keys: Keys, endpoint: str, n: int, ticks: int, timeout: float = 120.0) -> float:
    """Ticks per second of a bare barrier with n participant processes (started and stopped here)."""
    q: queue.Queue = queue.Queue()
    node.subscribe(f"{keys.prefix}/bench/ack/*", q)
    alive: set[str] = set()
    node.watch_liveliness(f"{keys.prefix}/alive/robot/*", lambda k, a: (alive.add if a else alive.discard)(k))
    env = {**os.environ, "PLUME_PARENT_PID": str(os.getpid())}  # they leave if the bench dies (services.bus)
    procs = [subprocess.Popen([sys.executable, "-m", "services.coordinator.barrier", "--id", str(i),
                               "--connect", endpoint, "--prefix", keys.prefix], stdin=subprocess.DEVNULL, env=env)
             for i in range(1, n + 1)]
    try:
        end = time.monotonic() + timeout
        while len(alive) < n:
            if time.monotonic() > end:
                raise RuntimeError(f"only {len(alive)} of {n} barrier participants joined")
            time.sleep(0.05)
        tick = node.publisher(keys.tick)
        t0 = 0.0
        for k in range(ticks + 10):  # 10 warm-up ticks
            if k == 10:
                t0 = time.perf_counter()
            tick.put(m.encode(m.Tick(step=k, t=0.0)))
            for _ in range(n):
                q.get(timeout=30)
        return ticks / (time.perf_counter() - t0)
    finally:
        node.put(keys.stop, m.encode(m.Stop(step=0, t=0.0, reason="bench done", ok=True)))
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()


def main() -> int:
    p = argparse.ArgumentParser(prog="barrier-participant")
    p.add_argument("--id", type=int, required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--prefix", default="plume")
    a = p.parse_args()
    return participant(a.id, BusParams(connect=(a.connect,)), a.prefix)


if __name__ == "__main__":
    raise SystemExit(main())
