"""The end of a run, from its recording alone: what each participant says it published against what was recorded,
and the paper's indices.

Every participant sends its Stats last (published and received counts per key). A key is complete when the
recording holds as many messages as its publisher says it published. A participant whose Stats did not reach
the recorder (it died, or its last message came after the recorder's wait) cannot vouch for its own keys; they
are then checked against the most any receiver counted of them, and the summary names the participant.
Exit status 4 means messages are missing from the recording, nothing else.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

from recordings.mcap_io import Recording
from schemas import messages as m
from schemas.keys import RECORDER, participants, robot_id, robot_name


@dataclass
class RecordingCheck:
    """The recording checked against what was published: the counts over every key, and what falls short."""

    published: int = 0            # what participants say they published (or, for a silent one, its receivers saw)
    recorded: int = 0             # of those keys, what the recording holds
    differ: list[str] = field(default_factory=list)   # keys with fewer messages recorded than published
    silent: list[str] = field(default_factory=list)   # participants that sent no Stats (and were not lost)


def bus_counts(rec: Recording, expected: set[str]) -> RecordingCheck:
    """Published against recorded over every key a participant published, except the Stats themselves (they
    carry the counts). Views the recorder derives are not bus traffic and are not counted."""
    stats = rec.decoded("stats", m.Stats)
    stats_keys = set(rec.find_topics("stats"))
    recorded = rec.topics
    published: dict[str, int] = {}
    for st in stats:
        for k, n in st.published.items():
            if k not in stats_keys:
                published[k] = published.get(k, 0) + n
    seen: dict[str, int] = {}  # what receivers counted, for keys no Stats vouch for
    for st in stats:
        for k, n in st.received.items():
            if k not in published and k not in stats_keys and rec.keys.match(k) is not None:
                seen[k] = max(seen.get(k, 0), n)
    lost = {robot_name(i) for t in rec.decoded("topology", m.Topology) for i in t.lost}
    silent = sorted(expected - {st.source for st in stats} - lost)
    want = {**seen, **published} if silent else published
    differ = sorted(k for k, n in want.items() if recorded.get(k, 0) < n)
    return RecordingCheck(sum(want.values()), sum(min(recorded.get(k, 0), n) for k, n in want.items()), differ, silent)


def summarise(rec: Recording, expected: set[str], wall_s: float) -> tuple[dict, str]:
    """(summary as data, the analysis table) from the recording alone."""
    from recordings.analyze import analyze, table, to_dict  # noqa: PLC0415

    c = bus_counts(rec, expected)
    a = analyze(rec)
    d = to_dict(a)
    for e in ("tracking_error", "formation_error"):
        if d[e] is not None:
            d[e].pop("series", None)
    d.pop("metadata", None)
    return ({"recording": str(rec.path), "published": c.published, "recorded": c.recorded, "differ": c.differ,
             "no_stats_from": c.silent, "wall_s": round(wall_s, 2), "robot_cpu_ready_ms": robot_cpu_ready_ms(rec),
             "analysis": d}, table(a))


def robot_cpu_ready_ms(rec: Recording) -> float | None:
    """The median robot's CPU (ms, all its threads) from its start until it had joined the run, from the Stats:
    what starting one more robot costs (None without robots' Stats)."""
    import statistics  # noqa: PLC0415

    ready = [st.cpu_ready_s for st in rec.decoded("stats", m.Stats) if robot_id(st.source) is not None]
    return round(1e3 * statistics.median(ready), 1) if ready else None


def complete(s: dict) -> bool:
    return s["published"] == s["recorded"] and not s["differ"]


def print_summary(s: dict, text: str) -> None:
    same = "equal" if complete(s) else f"MISMATCH on {', '.join(s['differ'][:5])}"
    print(text)
    print(f"messages    published {s['published']}, recorded {s['recorded']} ({same})")
    if s["no_stats_from"]:
        who = ", ".join(s["no_stats_from"][:8]) + (" ..." if len(s["no_stats_from"]) > 8 else "")
        print(f"            no Stats from {who}: their keys were checked against what their receivers counted")
    print(f"wall time   {s['wall_s']:.1f} s{_phases_text(s.get('phases_s'))}")
    if s.get("robot_cpu_ready_ms") is not None:
        print(f"            a robot's CPU until it had joined: {s['robot_cpu_ready_ms']:.0f} ms (the median robot)")


def phases(wall: float, first_tick: float | None, stop: float | None, summary: float) -> dict[str, float] | None:
    """Where a run's wall time went, in seconds: `start` (plume-up's start to the first tick: the processes,
    their joining), `steps` (the first tick to the Stop), `end` (the Stop to the last process gone: the Stats, the
    recording's end) and `summary` (reading the recording for this summary, after the wall time)."""
    if first_tick is None or stop is None:
        return None
    return {"start": round(first_tick, 2), "steps": round(stop - first_tick, 2), "end": round(wall - stop, 2),
            "summary": round(summary, 2)}


def _phases_text(p: dict[str, float] | None) -> str:
    if not p:
        return ""
    return (f": {p['start']:.1f} s to the first step, {p['steps']:.1f} s of steps, {p['end']:.1f} s to the "
            f"end; then {p['summary']:.1f} s for this summary")


def to_json(s: dict) -> str:
    return msgspec.json.encode(s).decode()


def expected_participants(robot_ids: Iterable[int]) -> set[str]:
    """The participants whose Stats a run's recording must hold: all but the recorder (it sends none)."""
    return set(participants(robot_ids)) - {RECORDER}


def read(out: Path) -> Recording:
    """What the summary reads of the run's recording: the analysis's messages, the Stats and the Topology (the
    counts of every topic come from the file's statistics)."""
    from recordings.analyze import READS  # noqa: PLC0415
    from recordings.mcap_io import read_recording  # noqa: PLC0415

    return read_recording(out, (*READS, m.Stats, m.Topology))
