"""`plume-bench errors --robots 3,5,10,20,30,50,100`: the paper's indices at the end of the run against N.

The paper claims the method is distributed and scalable. Each N runs the paper scenario through `plume-sim`
(the in-process reference, which the distributed run reproduces bit for bit), and the figures come from
its recording through the same analysis as `plume-analyze`.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from recordings.analyze import analyze
from recordings.mcap_io import read_recording
from schemas import scenario as scn
from services.coordinator import sim


def errors_at_end(n: int, scenario: str, workdir: Path) -> dict:
    sc = scn.with_overrides(scn.load(scenario), robots=n)
    out = workdir / f"errors-{n}.mcap"
    t0 = time.perf_counter()
    sim.run(sc, out)
    wall = time.perf_counter() - t0
    a = analyze(read_recording(out))
    c0 = sc.robots.control.c0
    row = {"robots": n, "tracking_pct_c0": 100 * float(a.tracking[-1]) / c0,
           "tracking_rms_pct_c0_after_4s": 100 * float(((a.tracking[a.t >= 4.0] ** 2).mean()) ** 0.5) / c0,
           "formation_pct_spacing": None, "spacing_m": None, "coverage_pct": None, "boundary_gap_m": None,
           "wall_s": wall}
    if a.formation is not None and a.spacing is not None and a.spacing[-1] > 0:
        row["formation_pct_spacing"] = 100 * float(a.formation[-1] / a.spacing[-1])
        row["spacing_m"] = float(a.spacing[-1])
    if a.front is not None:
        row["coverage_pct"] = 100 * a.front["coverage"]
        row["boundary_gap_m"] = a.front["boundary_gap"]
    out.unlink()
    return row


def _f(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def run(robots: list[int], scenario: str = "paper-multi", plot: Path | None = None) -> list[dict]:
    print(f"plume-bench errors: scenario {scenario}, errors at the end of the run (t_end) against the robot count")
    print(f"{'robots':>6} {'track % c0':>11} {'track RMS':>10} {'form % spc':>11} {'spacing m':>10} "
          f"{'covers %':>9} {'gap m':>7} {'wall s':>7}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="plume-errors-") as tmp:
        for n in robots:
            r = errors_at_end(n, scenario, Path(tmp))
            rows.append(r)
            print(f"{n:>6} {r['tracking_pct_c0']:>11.2g} {r['tracking_rms_pct_c0_after_4s']:>10.2g} "
                  f"{_f(r['formation_pct_spacing'], '>11.3g')} {_f(r['spacing_m'], '>10.3g')} "
                  f"{_f(r['coverage_pct'], '>9.1f')} {_f(r['boundary_gap_m'], '>7.2g')} {r['wall_s']:>7.1f}",
                  flush=True)
    if plot is not None:
        draw(rows, plot, scenario)
        print(f"wrote {plot}")
    return rows


def draw(rows: list[dict], path: Path, scenario: str) -> None:
    from matplotlib.figure import Figure  # noqa: PLC0415

    fig = Figure(figsize=(7, 3.2), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    n = [r["robots"] for r in rows]
    ax1.semilogy(n, [max(r["tracking_rms_pct_c0_after_4s"], 1e-6) for r in rows], "o-")
    ax1.set(xlabel="robots N", ylabel="tracking error, RMS over t >= 4 s (% of c0)", title="tracking")
    fm = [(r["robots"], r["formation_pct_spacing"]) for r in rows if r["formation_pct_spacing"] is not None]
    ax2.plot([a for a, _ in fm], [b for _, b in fm], "s-", color="tab:red")
    ax2.axhline(5.0, ls="--", color="grey", lw=0.8)
    ax2.set(xlabel="robots N", ylabel="formation error at t_end (% of spacing)", title="formation")
    fig.suptitle(f"{scenario}: errors at the end against N (plume-bench errors)", fontsize=9)
    fig.savefig(path, dpi=110)
