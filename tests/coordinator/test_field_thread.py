"""plume-sim's field thread (`sim._FieldThread`): one step per hand-over, its errors raised in the run's thread, and
it takes a CPU as soon as it is handed a step (the default policy, where the command runs under SCHED_BATCH)."""

from __future__ import annotations

import os
import threading

import pytest

from services import cli
from services.coordinator.sim import _FieldThread


class _World:
    def __init__(self, fail_at: int | None = None) -> None:
        self.steps, self.fail_at, self.threads, self.policies = 0, fail_at, set(), set()

    def advance(self) -> None:
        self.threads.add(threading.get_ident())
        if hasattr(os, "sched_getscheduler"):
            self.policies.add(os.sched_getscheduler(0))
        if self.steps == self.fail_at:
            raise FloatingPointError(f"step {self.steps}")
        self.steps += 1


def test_each_hand_over_is_one_step_done_by_the_time_wait_returns():
    w = _World()
    f = _FieldThread(w)
    f.wait()  # nothing handed over: returns at once
    for n in range(1, 51):
        f.start()
        f.wait()
        assert w.steps == n
    f.close()
    assert w.threads and threading.get_ident() not in w.threads and not f._thread.is_alive()


def test_an_error_of_the_field_is_raised_by_wait_in_the_run_thread():
    w = _World(fail_at=2)
    f = _FieldThread(w)
    for _ in range(2):
        f.start()
        f.wait()
    f.start()
    with pytest.raises(FloatingPointError, match="step 2"):
        f.wait()
    f.close()
    assert w.steps == 2 and not f._thread.is_alive()


@pytest.mark.skipif(not hasattr(os, "SCHED_BATCH"), reason="the scheduling policies are Linux's")
def test_the_field_thread_runs_under_the_default_policy_where_the_command_runs_under_sched_batch(monkeypatch):
    seen: list[set[int]] = []

    def run() -> None:  # a thread of its own: the test process keeps its policy
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        assert cli.batch_scheduling()
        w = _World()
        f = _FieldThread(w)
        f.start()
        f.wait()
        f.close()
        seen.append(w.policies)
        seen.append({os.sched_getscheduler(0)})

    monkeypatch.delenv(cli.SCHEDULER_ENV, raising=False)
    monkeypatch.setattr(cli, "_batched", False)
    t = threading.Thread(target=run)
    t.start()
    t.join()
    assert seen == [{os.SCHED_OTHER}, {os.SCHED_BATCH}]  # the field thread's, the run thread's
