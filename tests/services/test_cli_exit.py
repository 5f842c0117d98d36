"""A command skips the interpreter's final garbage collection: its objects are frozen at exit, once."""

from __future__ import annotations

import subprocess
import sys

SCRIPT = """
import atexit, gc
import services.cli as cli
runs = []
freeze = cli._skip_final_collection
cli._skip_final_collection = lambda: (runs.append(1), freeze())
assert cli.guarded(lambda: 0) == 0 and cli.guarded(lambda: 0) == 0  # two commands in one process (the tests)
assert gc.get_freeze_count() == 0  # nothing is frozen while the process runs
atexit._run_exitfuncs()
print(len(runs), gc.get_freeze_count())
"""


def test_objects_are_frozen_at_exit_by_one_handler():
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, check=True)
    runs, frozen = (int(x) for x in r.stdout.split())
    assert runs == 1, "one exit handler, however many commands ran"
    assert frozen > 10_000, "what the process made is frozen before the interpreter's last collection"
