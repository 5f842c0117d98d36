"""Shared command-line glue of the bus processes: bus flags, and the scenario from a flag or the coordinator."""

from __future__ import annotations

import argparse
import time

from schemas.keys import Keys
from schemas.scenario import Scenario
from services.bus import PARENT_GONE, BusParams, Node, add_bus_args
from services.cli_common import UsageError, add_scenario_args, scenario_from_args, scenario_from_json


def add_node_args(p: argparse.ArgumentParser, robots: bool = True) -> None:
    add_scenario_args(p, robots=robots)
    p.add_argument("--wait", type=float, default=120.0, metavar="S",
                   help="without --scenario: seconds to wait for the coordinator to serve it (default 120)")
    add_bus_args(p)


def resolve_scenario(a: argparse.Namespace, params: BusParams) -> Scenario:
    """--scenario (with overrides) if given, else ask the run's coordinator (a remote agent needs only --connect)."""
    if a.scenario:
        return scenario_from_args(a)
    given = [f for f, v in (("--set", a.settings), ("--law", a.law), ("--seed", a.seed),
                            ("--duration", a.duration), ("--robots", getattr(a, "robots", None))) if v]
    if given:
        raise UsageError(f"{', '.join(given)} need --scenario: without it the run's scenario comes from the "
                         "coordinator, whole")
    keys = Keys(a.prefix)
    end = time.monotonic() + a.wait
    with Node(params) as node:
        while time.monotonic() < end:
            if not node.inbox.empty() and node.inbox.get()[0] == PARENT_GONE:
                raise UsageError("plume-up is gone before the run started")
            data = node.query(keys.scenario, timeout=2.0)
            if data is not None:
                return scenario_from_json(data)
            time.sleep(0.2)
    raise UsageError(f"no --scenario given and no coordinator answered on {keys.scenario} within {a.wait:g} s")
