"""Benchmark: offline hybrid simulation of the paper's scenarios against the wall clock.

Targets (time-domain issue): the 900 s restoration scenario in at most 10 s of wall time; the
boundary validation for 10 reporting periods in at most 10 minutes (run with --validate; it takes
minutes). The baseline measured in the same run is the wall clock itself: the ratio printed is
simulated seconds per wall second, and the time against its target.
"""

from __future__ import annotations

import argparse
import os
import time

from analysis.hybrid import run_scenario
from analysis.scenario import load_scenario
from analysis.verdict import run_metrics


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--validate", action="store_true", help="also time validate-boundary for 10 values of h")
    args = ap.parse_args()
    print(f"[bench] machine load before the run: {os.getloadavg()[0]:.2f} (1-min average, 2 cores)")
    for name in ("restoration", "heavy_load", "fault_recloser"):
        sc = load_scenario(name)
        res = run_scenario(sc)
        met = run_metrics(res)
        target = " (target <= 10 s: ratio to target %.2f)" % (res.wall_s / 10.0) if name == "restoration" else ""
        print(f"[bench] {name:<16} {sc.duration_s:5.0f} s simulated in {res.wall_s:6.2f} s wall -> "
              f"{sc.duration_s / res.wall_s:6.1f}x real time{target}; verdict {met['verdict']}")
    if args.validate:
        from analysis.validate import ValidationSettings, validate_boundary

        hs = [0.1, 0.2, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65]
        t0 = time.perf_counter()
        res = validate_boundary(hs, ValidationSettings(), progress=False)
        wall = time.perf_counter() - t0
        n = sum(r["tau_sim_s"] is not None for r in res["boundaries"])
        print(f"[bench] validate-boundary, {len(hs)} values of h, {len(res['boundaries'])} crossings "
              f"({n} located): {wall:.0f} s wall (target <= 600 s: ratio to target {wall / 600:.2f})")


if __name__ == "__main__":
    main()
