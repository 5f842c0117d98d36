"""`up(UpOptions(...))`: plume-up from Python. The run is the distributed one (real processes on loopback); what it
returns is the recording, its log and the summary `plume-up --json` prints, and its /truth is plume-sim's."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from recordings.analyze import analyze, compare
from recordings.mcap_io import read_recording
from schemas import scenario as scn
from services.errors import ControllerError, UsageError
from services.orchestrator.up import UpOptions, up
from services.reference.sim import simulate

pytestmark = pytest.mark.slow
DURATION = 1.0
LAW = """
import math

import msgspec

from services.agent.controller import Output, steer


class Nothing(msgspec.Struct, frozen=True):
    pass


class Report(msgspec.Struct, frozen=True):
    error: float


class Gains(msgspec.Struct, frozen=True):
    gain: float = 2.0


class Descend:
    '''Down the gradient to the front c = c0 (nothing to say to the neighbours).'''

    Payload, Telemetry, Params = Nothing, Report, Gains

    def __init__(self, robot_id, params, dt):
        self.c0, self.gain = params.c0, params.own.gain

    def step(self, sensors, inbox, place):
        s = sensors
        g2 = max(s.grad_c.x ** 2 + s.grad_c.y ** 2, 1e-12)
        a = -self.gain * (s.c - self.c0) / g2
        return Output(steer((a * s.grad_c.x, a * s.grad_c.y), s.theta, 4.0), Nothing(), Report(s.c - self.c0))
"""


def _truth_identical(path, ref):
    return compare(analyze(read_recording(path)), ref.analysis)["truth_identical"]


def test_up_from_python_returns_the_recording_and_the_summary_of_plume_up_json(tmp_path):
    r = up(UpOptions(scenario="paper-multi", robots=3, duration=DURATION, out=tmp_path / "up.mcap", no_progress=True))
    assert r.ok and r.status == 0 and r.reason == ""
    assert r.recording == tmp_path / "up.mcap" and r.recording.is_file() and r.log == tmp_path / "up.log"
    s = r.summary
    assert s["recording"] == str(r.recording) and s["published"] == s["recorded"] > 0 and s["differ"] == []
    assert s["analysis"]["robots"] == 3 and s["analysis"]["steps"] == round(DURATION / 0.01)  # control steps
    ph = s["phases_s"]  # where the wall time went: the start, the steps, the end add up to it; then the summary
    assert min(ph.values()) >= 0 and ph["steps"] > 0 and ph["summary"] > 0
    assert abs(ph["start"] + ph["steps"] + ph["end"] - s["wall_s"]) <= 0.03, ph  # three values rounded to 0.01
    # a forked robot's CPU until it joined: measured 27 to 39 ms (300 and 1000 robots); 200 ms when each robot
    # imported numpy itself, which this bound catches
    assert 0 < s["robot_cpu_ready_ms"] < 120, s["robot_cpu_ready_ms"]
    ref = simulate(scn.with_overrides(scn.load("paper-multi"), robots=3, t_end=2.0 + DURATION))
    assert _truth_identical(r.recording, ref), "up()'s /truth differs from plume-sim's"

    cli = subprocess.run([sys.executable, "-m", "services.orchestrator.up", "--scenario", "paper-multi", "--robots",
                          "3", "--duration", str(DURATION), "--out", str(tmp_path / "cli.mcap"), "--json",
                          "--no-progress"], capture_output=True, text=True, timeout=180, check=False)
    assert cli.returncode == 0, cli.stderr[-2000:]
    j = json.loads(cli.stdout)
    assert set(j) == set(s) and set(j["analysis"]) == set(s["analysis"])
    assert j["published"] == j["recorded"] > 0
    for k in ("robots", "steps", "t_start", "t_end", "tracking_error", "formation_error", "final_front"):
        assert j["analysis"][k] == s["analysis"][k], k  # computed from /truth: the same run


def test_up_takes_a_scenario_object_and_a_controller_class(tmp_path):
    """A Scenario (not a name) and a class loaded from a file: the robot processes import it by its file."""
    from services.agent.controller import load

    f = tmp_path / "descend.py"
    f.write_text(LAW)
    law = load(f"{f}:Descend").factory
    sc = scn.with_overrides(scn.load("paper-multi"), settings={"robots.params": {"gain": 3.0}})
    r = up(UpOptions(scenario=sc, robots=2, duration=0.5, controller=law, out=tmp_path / "up.mcap",
                     no_progress=True))
    assert r.ok, r.reason
    start = read_recording(r.recording).start()
    assert {mb.controller for mb in start.members[2:]} == {f"{f.resolve()}:Descend"}
    ref = simulate(scn.with_overrides(sc, robots=2, t_end=2.5), controller=law)
    assert _truth_identical(r.recording, ref)


def test_options_that_cannot_run_are_refused_before_anything_starts(tmp_path):
    class Local:  # a robot process could not import it
        pass

    out = tmp_path / "x.mcap"
    for options, says in [
        (UpOptions(robots=3, controller=Local, out=out), "a robot process cannot import it"),
        (UpOptions(robots=3, agents="elsewhere", out=out), "argument --agents: invalid choice: 'elsewhere'"),
        (UpOptions(robots=0, out=out), "argument --robots: 0 must be an integer of at least 1"),
        (UpOptions(robots=3, fault=("kill:robot-9@t=1",), out=out), "--fault kill:robot-9@t=1: there are robots 1..3"),
        (UpOptions(robots=3, settings=("robots.params.x=1",), out=out),
         "controller paper: robots.params: unknown field `x` (paper takes no parameters)"),
    ]:
        with pytest.raises(UsageError) as e:
            up(options)
        assert says in str(e.value)
    assert isinstance(e.value, ControllerError)
    assert list(tmp_path.iterdir()) == []  # nothing started: no recording, no log
