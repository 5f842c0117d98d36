"""The floor of a lock-step step: a tick out, N no-op processes' acks back, through the same router.

`python -m benchmarks.barrier --id I --connect EP` is one no-op participant; `measure(...)` is the
ticking side. `plume-bench bus` puts a full step's time next to this floor.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

from schemas import messages as m
from schemas.keys import Keys
from services.bus import BusParams, Node
from services.node import ENDINGS, block_signals, handle_signals

# The barrier's keys below the run's prefix, Tick payloads: the benchmark's own, not rows of the product's key
# table (`schemas.keys.TABLE`). The ticking side puts TICK into every participant's inbox, `bench/in/**`; each
# participant i answers on ACK, inside the ticking side's inbox, `bench/ack/in/**`.
INBOX, TICK = "bench", "bench/in/tick"
ACKS, ACK = "bench/ack", "bench/ack/in/{i}"
JOIN_S_PER_PROCESS = 1.0  # s of joining allowed per participant, if more than `timeout`: each imports zenoh anew


def participant(i: int, params: BusParams, prefix: str) -> int:
    """One no-op participant: the same inbox and publishers a robot has, and nothing to compute."""
    keys = Keys(prefix)
    with Node(params) as node:
        handle_signals(node)
        node.listen(keys.inbox(INBOX), keys.wake(INBOX))
        node.subscribe(keys("stop"))
        ack = node.publisher(f"{keys.prefix}/{ACK.format(i=i)}", m.schema_name(m.Tick))
        node.token(keys.alive("robot", i))
        while True:
            ev = node.recv()
            if ev is None:
                continue
            key, data = ev
            if key in ENDINGS or key == keys("stop"):
                return 0
            ack.put(data)


def measure(node: Node, keys: Keys, endpoint: str, n: int, ticks: int, timeout: float = 120.0) -> float:
    """Ticks per second of a bare barrier with n participant processes (started and stopped here)."""
    from services.orchestrator.supervise import JOIN_WINDOW  # noqa: PLC0415 (not in the participants' imports)

    node.listen(keys.inbox(ACKS), keys.wake(ACKS))
    alive: set[str] = set()
    node.watch_liveliness(f"{keys.prefix}/alive/robot/*", lambda k, a: (alive.add if a else alive.discard)(k))
    env = {**os.environ, "PLUME_PARENT_PID": str(os.getpid())}  # they leave if the bench dies (services.node)
    procs: list[subprocess.Popen] = []
    try:
        end = time.monotonic() + max(timeout, JOIN_S_PER_PROCESS * n)
        while len(alive) < n:
            if time.monotonic() > end:
                raise RuntimeError(f"only {len(alive)} of {n} barrier participants joined")
            # started in a window, as plume-up starts its robots: 1000 started at once on 2 cores starved each
            # other past zenoh's open timeout, and 392 of them never joined
            while len(procs) < n and len(procs) - len(alive) < JOIN_WINDOW:
                procs.append(subprocess.Popen([sys.executable, "-P", "-m", "benchmarks.barrier", "--id",
                                               str(len(procs) + 1), "--connect", endpoint, "--prefix", keys.prefix],
                                              stdin=subprocess.DEVNULL, env=env))
            time.sleep(0.02)
        tick = node.publisher(f"{keys.prefix}/{TICK}", m.schema_name(m.Tick))
        t0 = 0.0
        for k in range(ticks + 10):  # 10 warm-up ticks
            if k == 10:
                t0 = time.perf_counter()
            tick.put(m.encode(m.Tick(step=k, t=0.0)))
            got = 0
            while got < n:
                if node.recv(30) is None:
                    raise RuntimeError(f"barrier tick {k}: {got} of {n} answers within 30 s")
                got += 1
        return ticks / (time.perf_counter() - t0)
    finally:
        node.put(keys("stop"), m.encode(m.Stop(step=0, t=0.0, reason="bench done", ok=True)))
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
    block_signals()
    return participant(a.id, BusParams(connect=(a.connect,)), a.prefix)


if __name__ == "__main__":
    raise SystemExit(main())
