"""What a run's access control costs before anything starts: writing the credentials and policy, and the router
loading them (`services.acl`). `python -m benchmarks.acl_cost --robots 100,1000` prints both for each N.

With a grant of N - 1 key expressions a robot (N^2 in all) they took 5.6 s and 12.7 s at 1000 robots; with one
(`robot/*/in/from/i`) they grow as N (docs/performance.md, "A thousand robots")."""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from services import acl
from services.bus import free_port, open_router
from services.cli import robot_counts
from services.orchestrator.supervise import router_limits


def cost(n: int) -> tuple[float, float]:
    """(seconds to write the credentials and policy of n robots, seconds for a router to open with them)."""
    with tempfile.TemporaryDirectory(prefix="plume-acl-") as tmp:
        t0 = time.perf_counter()
        with acl.run_access(Path(tmp) / "credentials", "plume", range(1, n + 1)) as access:
            t1 = time.perf_counter()
            with open_router([f"tcp/127.0.0.1:{free_port()}"], access.router + router_limits(n)):
                t2 = time.perf_counter()
    return t1 - t0, t2 - t1


def main() -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.acl_cost", description=__doc__.split("\n\n")[0])
    p.add_argument("--robots", type=robot_counts, default=[100, 1000], help="comma-separated N (default 100,1000)")
    for n in p.parse_args().robots:
        write, load = cost(n)
        print(f"{n:>6} robots: credentials and policy {write:.2f} s, router open {load:.2f} s", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
