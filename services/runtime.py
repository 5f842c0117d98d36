"""What every bus node does besides its job: log one line, publish diagnostics, count and report.

No zenoh here: a `Reporter` is handed a `services.bus.Node`.
"""

from __future__ import annotations

import sys
import time
from collections import Counter

from schemas.keys import Keys
from schemas.messages import Diagnostic, Stats, encode

MAX_LINES_PER_KEY = 3  # a flood of garbage on one key is logged a few times, then only counted
FLUSH_S = 30.0  # after the last message: how long to wait for the round trip that shows the router has it


class Reporter:
    def __init__(self, node, keys: Keys, source: str) -> None:
        self.node, self.keys, self.source = node, keys, source
        self.dropped: Counter = Counter()
        self._t0 = time.monotonic()
        self.cpu_ready = time.process_time()

    def ready(self) -> None:
        """The process has joined the run: what it used so far is start-up cost, not per-step cost."""
        self.cpu_ready = time.process_time()

    def log(self, line: str) -> None:
        print(f"[{self.source} {time.monotonic() - self._t0:7.2f}s] {line}", file=sys.stderr, flush=True)

    def diag(self, step: int, t: float, level: str, event: str, detail: str = "") -> None:
        self.log(f"{level}: {event}{': ' + detail if detail else ''} (step {step}, t = {t:.2f} s)")
        self.node.put(self.keys.diagnostics, encode(Diagnostic(step=step, t=t, source=self.source, level=level,
                                                               event=event, detail=detail, wall=time.time())))

    def reject(self, step: int, t: float, key: str, reason: str) -> None:
        """A message that must not change the run: drop it, count it, say so (a few times per key)."""
        self.dropped[key] += 1
        if self.dropped[key] <= MAX_LINES_PER_KEY:
            self.diag(step, t, "warning", "dropped message", f"{key}: {reason}")

    def publish_stats(self) -> Stats:
        c = self.node.counts
        st = Stats(source=self.source, published=dict(c.published), received=dict(c.received),
                   dropped=dict(self.dropped), cpu_ready_s=self.cpu_ready, cpu_s=time.process_time())
        self.node.put(self.keys.stats(self.source), encode(st))
        self.flush()
        return st

    def flush(self) -> None:
        """Wait for a query's round trip through the router: it travels behind everything this process sent, so
        once it is answered (by the router, or the queryable's holder) the router has read all of it. The Stats
        are a process's last message before its session closes, and every zenoh TCP link here ends with a reset,
        which throws away what the router has not read yet: at the end of a 100-robot run the round trip took up
        to 3 s and the environment's Stats were lost in 4 runs of 4 (at 300 robots, 70 robots' Stats, and at
        times the coordinator's Stop). The key is one the process may query (services.acl.grants)."""
        t0 = time.monotonic()
        self.node.query(self.keys.env_status if self.source == "coordinator" else self.keys.scenario, FLUSH_S)
        if (waited := time.monotonic() - t0) > FLUSH_S / 2:
            self.log(f"the router took {waited:.1f} s to confirm this process's last messages")
