"""What every command line shares: scenario selection, overrides, and one-line errors.

A user's mistake (a bad flag, a bad scenario file, a port in use) ends with one line on stderr and exit
status 2; an interrupted run exits 130. Tracebacks are for our bugs only.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable

import msgspec

from schemas import scenario as scn

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class UsageError(Exception):
    """A mistake of the user's: printed as one line, exit status 2."""


class BusError(UsageError):
    """A zenoh session that cannot be opened (bad endpoint, port in use, refused credentials)."""


class Parser(argparse.ArgumentParser):
    """argparse that prints one line (not the usage block) on a bad argument, and exits 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


def positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{s} must be at least 1")
    return v


def positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{s} must be a positive finite number")
    return v


def add_scenario_args(p: argparse.ArgumentParser, required: bool = False, robots: bool = True) -> None:
    g = p.add_argument_group("scenario")
    g.add_argument("--scenario", "-s", required=required, metavar="NAME|FILE",
                   help=f"a built-in scenario ({', '.join(scn.BUILTIN)}) or a TOML file")
    if robots:
        g.add_argument("--robots", "-n", type=positive_int, default=None, metavar="N",
                       help="number of robots (overrides the scenario)")
    g.add_argument("--law", choices=["default", "paper"], default=None,
                   help="control law: 'default' (working forms) or 'paper' (as printed); overrides the scenario")
    g.add_argument("--seed", type=int, default=None, help="seed of the sensor noise (overrides the scenario)")
    g.add_argument("--duration", type=positive_float, default=None, metavar="D",
                   help="simulated seconds the robots run, from their deployment (t_end = t_deploy + D)")
    g.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", dest="settings",
                   help="any scenario field, e.g. --set robots.control.k5=5 --set clock.deadline=1 (repeatable)")


def scenario_from_args(a: argparse.Namespace, name: str | None = None) -> scn.Scenario:
    sc = scn.load(name if name is not None else a.scenario)
    settings = dict(scn.parse_setting(x) for x in getattr(a, "settings", []))
    sc = scn.with_overrides(sc, settings=settings)  # --set first, so that the named flags win
    t_end = None if a.duration is None else sc.clock.t_deploy + a.duration
    return scn.with_overrides(sc, robots=getattr(a, "robots", None), law=a.law, seed=a.seed, t_end=t_end)


def scenario_to_json(sc: scn.Scenario) -> bytes:
    return msgspec.json.encode(sc)


def scenario_from_json(data: bytes) -> scn.Scenario:
    return msgspec.json.decode(data, type=scn.Scenario)


def guarded(run: Callable[[], int]) -> int:
    """Run a command's body: user errors -> one line + exit 2; Ctrl-C -> exit 130."""
    try:
        return run()
    except (UsageError, scn.ScenarioError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
