"""What plume-up does while a run goes on: it follows the run on its router's session (ticks, the Stop, error
diagnostics), draws the progress bar, fires the faults due, says who joins (external robots), and ends the run
at once when a participant exits before it has joined."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import msgspec

from schemas import messages as m
from schemas.keys import Keys
from schemas.scenario import Scenario
from services.orchestrator.faults import Injector
from services.orchestrator.supervise import LAUNCHER, Child, Joined, left_early

LEFT_EARLY_CHECK_S = 0.2  # how often plume-up looks for a participant that exited before it joined


@dataclass
class Watched:
    """What plume-up saw of a run on its own (router) session."""

    last_step: int = -1
    stop: m.Stop | None = None
    diagnostics: list[m.Diagnostic] = field(default_factory=list)
    left_early: str = ""  # a participant that exited before it joined: the run's end, in one line
    first_tick_at: float | None = None  # time.monotonic() of the first Tick, and of the Stop, as plume-up saw them
    stop_at: float | None = None


def watch(node, keys: Keys, run: Watched, kids: list[Child], sc: Scenario, progress: bool,
          injector: Injector | None = None, joined: Joined | None = None, external: bool = False) -> None:
    """Follow the run until the coordinator exits; update the progress bar from the ticks. A participant that
    exits before it has joined ends it at once (`Watched.left_early`)."""
    from tqdm import tqdm  # noqa: PLC0415

    coord = next(k for k in kids if k.name == "coordinator")
    bar = tqdm(total=sc.clock.steps, unit="step", disable=not progress, dynamic_ncols=True, file=sys.stderr,
               bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}]{postfix}")
    ticks = _Ticks(bar, sc, injector)
    robots_in, unjoined, checked = 0, [k for k in kids if k.name != LAUNCHER], 0.0
    try:
        while coord.proc.poll() is None or node.pending_event() is not None:
            if injector is not None:
                injector.poll()
            if joined is not None and unjoined and time.monotonic() - checked >= LEFT_EARLY_CHECK_S:
                checked = time.monotonic()  # (until all have joined; a process lost after that is the run's)
                unjoined = [k for k in unjoined if not joined.has_joined(k.name)]
                if gone := left_early(unjoined, joined):
                    run.left_early = gone.name
                    return
            if external and joined is not None:  # who joins (or leaves early)
                robots_in = _say_joins(bar, keys, joined, robots_in, sc.robots.count, ticks.t_start is None)
            ev = node.recv(0.2)
            if ev is None:
                continue
            key, data = ev
            kind = keys.kind_of(key)
            try:
                msg = m.decoder(kind).decode(data) if kind else None
            except msgspec.MsgspecError:
                continue
            if isinstance(msg, m.Tick):
                if run.first_tick_at is None:
                    run.first_tick_at = time.monotonic()
                run.last_step = msg.step
                ticks.on(msg)
            elif isinstance(msg, m.Stop):
                run.stop, run.stop_at = msg, run.stop_at or time.monotonic()
            elif isinstance(msg, m.Diagnostic):
                run.diagnostics.append(msg)
                if msg.level == "error":
                    bar.write(f"{msg.source}: {msg.event}: {msg.detail}", file=sys.stderr)
        if joined is not None and (gone := left_early(kids, joined)):  # the coordinator itself, say
            run.left_early = gone.name
    finally:
        bar.close()


def _say_joins(bar, keys: Keys, joined: Joined, robots_in: int, robots: int, before_start: bool) -> int:
    """External robots: say who has joined (or left before the start); the robots in now."""
    while not joined.events.empty():
        key, alive = joined.events.get()
        if key.startswith(keys.alive("robot") + "/"):
            robots_in += 1 if alive else -1
            if alive or before_start:
                bar.write(f"{joined.name_of(key)} {'joined' if alive else 'left'} ({robots_in} of {robots})",
                          file=sys.stderr)
    return robots_in


class _Ticks:
    """The progress bar (and the faults due) from the clock's ticks."""

    def __init__(self, bar, sc: Scenario, injector: Injector | None) -> None:
        self.bar, self.dt, self.injector = bar, sc.clock.dt, injector
        self.t_start: float | None = None

    def on(self, msg: m.Tick) -> None:
        bar = self.bar
        if self.injector is not None:
            self.injector.on_time(msg.t)
            for line in self.injector.log:
                bar.write(f"fault: {line}", file=sys.stderr)
            self.injector.log.clear()
        if self.t_start is None:
            self.t_start = time.monotonic()
            bar.set_description("running")
        wall = time.monotonic() - self.t_start
        if wall > 0 and msg.step:  # drawn with the bar, at most 10 times a second (not once a tick)
            sps = msg.step / wall
            bar.set_postfix_str(f"t={msg.t:.2f}s {sps:.0f} steps/s RTF {sps * self.dt:.2f}", refresh=False)
        bar.update(msg.step - bar.n)
