"""Benchmark: the built-in 24-cell campaign (`mgncs campaign grid24`, ROS 2 graph in lockstep, every run recorded) on
one Dask worker and on two, in the same run: wall time of each, their ratio, the two tables compared (they must be
identical: lockstep runs are deterministic and each cell builds its own evaluators), and the agreement of predicted
and observed verdicts.

    python bench/campaign.py [--campaign grid24] [--runner ros|offline] [--out DIR]

Say which machine gave the numbers: they are absolute times.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from analysis.campaign import load_campaign, run_and_write


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--campaign", default="grid24")
    ap.add_argument("--runner", choices=["ros", "offline"], default=None)
    ap.add_argument("--out", default=None, help="keep the two campaigns here (default: a temporary directory)")
    args = ap.parse_args()
    spec = load_campaign(args.campaign)
    if args.runner:
        from dataclasses import replace

        spec = replace(spec, runner=args.runner)
    root = Path(args.out or tempfile.mkdtemp(prefix="mgncs-bench-campaign-"))
    print(f"[bench] campaign {spec.name}: {len(spec.cells)} cells, runner {spec.runner}, {spec.duration_s:g} s per "
          f"run, {os.cpu_count()} cores; output {root}")
    walls, tables, results = {}, {}, {}
    for workers in (1, 2):
        t0 = time.perf_counter()
        res, paths = run_and_write(spec, root / f"workers{workers}", workers=workers, progress=True, plot=True,
                                   log=lambda s: None)
        walls[workers] = time.perf_counter() - t0
        tables[workers] = paths["table"].read_text()
        results[workers] = res
        c = res["counts"]
        print(f"[bench] {workers} worker(s): {walls[workers]:.1f} s wall ({walls[workers] / len(spec.cells):.1f} s per "
              f"cell); judged {c['judged']}, agree {c['agree_judged']}, near the boundary {c['near_boundary']}")
    same = tables[1] == tables[2]
    print(f"[bench] 2 workers against 1: {walls[1] / walls[2]:.2f}x faster; tables identical: {same}")
    runs = [r["run_wall_s"] for r in results[1]["cells"]]
    preds = [r["predict_wall_s"] for r in results[1]["cells"]]
    print(f"[bench] per cell (1 worker): run {min(runs):.1f}-{max(runs):.1f} s, prediction {min(preds):.1f}-"
          f"{max(preds):.1f} s")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
