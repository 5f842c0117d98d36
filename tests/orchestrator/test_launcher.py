"""The robot launcher (services/orchestrator/launcher.py) forks every robot from a process that has imported
what a robot needs: a module a forked robot still imports itself is paid by every robot of the team (numpy, via
the estimator, cost each robot 200 ms of CPU, and a 1000-robot run 200 CPU-seconds before its first step)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

# A robot's way to its first steps without the bus, in the order services.agent.node.run takes it: the Welcome's
# scenario, the controller, the harness (and its estimator), the Hello, the mailbox, step 0, the messages' bytes.
ROBOT_START = textwrap.dedent("""
    import json, sys
    import msgspec
    from schemas.scenario import load, with_overrides
    from services.orchestrator.launcher import preload

    welcomes = [msgspec.json.encode(with_overrides(load(name), robots=4)) for name in sys.argv[1:]]
    preload()
    before = set(sys.modules)
    from schemas import messages as m
    from services.agent.controller import load as load_controller
    from services.agent.node import Mailbox, hello
    from services.agent.robot import harness
    from services.cli import scenario_from_json
    from services.node import setup_logging

    setup_logging()
    for welcome in welcomes:
        sc = scenario_from_json(welcome)
        for rid in sc.robots.ids:
            spec = load_controller(sc.robots.controller_of(rid))
            robot = harness(sc, rid, spec)
            robot.set_topology(list(sc.robots.ids), 0)
            m.encode(hello(f"robot-{rid}", spec))
            Mailbox(sc.domain, sc.robots.count)
            s = m.Sensors(step=0, t=sc.clock.time_of(0), id=rid, x=m.Vec2(1.0 * rid, 0.5), theta=0.0, c=0.05,
                          grad_c=m.Vec2(0.01, 0.02), laplacian_c=0.0, v=m.Vec2(0.0, 0.0))
            cmd, outs = robot.step(s, {})
            for msg in (cmd, *outs):
                m.encode(msg)
    print(json.dumps(sorted(set(sys.modules) - before)))
""")


def test_a_forked_robot_imports_nothing_the_launcher_has_not():
    out = subprocess.run([sys.executable, "-c", ROBOT_START, "paper-multi", "sea-trial"], cwd=ROOT, check=False,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    new = json.loads(out.stdout.strip().splitlines()[-1])
    assert new == [], f"a robot imports these after the launcher's fork, each robot paying for them: {new}"
