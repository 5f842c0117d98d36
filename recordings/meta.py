"""What a recording says about how to reproduce itself (MCAP metadata)."""

from __future__ import annotations

import platform
import sys
from importlib import metadata

import msgspec

from schemas.scenario import Scenario


def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("plume-cosim", "eclipse-zenoh", "numpy", "scipy", "msgspec", "mcap"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def run_metadata(sc: Scenario, producer: str, command: list[str] | None = None) -> dict[str, dict[str, str]]:
    """Metadata records: 'run' (summary and the command line), 'scenario' (the whole scenario), 'versions'."""
    c = sc.robots.control
    run = {"producer": producer, "scenario": sc.name, "law": c.law, "robots": str(sc.robots.count),
           "seed": str(sc.seed), "dt": repr(sc.clock.dt), "t_deploy": repr(sc.clock.t_deploy),
           "t_end": repr(sc.clock.t_end), "c0": repr(c.c0), "l_dis": repr(c.l_dis),
           "sources": msgspec.json.encode(sc.plume.sources).decode(),
           "command": " ".join(command if command is not None else sys.argv)}
    return {"run": run, "scenario": {"json": msgspec.json.encode(sc).decode()}, "versions": versions()}
