"""Benchmark: networked microgrids at n ≈ 1,000 .. 10,000 states (issue 13) — the matrix-free spectral radius
(ARPACK + the shift-and-invert Krylov exponential on the sparse descriptor model) against the dense evaluator in the
same run.

Stages (each size in its own subprocess, so that its peak RSS is its own):
  scaling   — build the model (power flow, Jacobians, LU) and time one matrix-free evaluation at (0.43 s, 0.31 s)
              at each n (its set-up apart: the LU per h, the thin input terms per (h, τ); ms per application);
              the dense NcsEvaluator too where n <= --dense-max-n; ratio printed.
  accuracy  — ρ matrix-free vs dense at --accuracy-points random (h, τ), h in [0.05, 0.6] s, τ in [0, 1.5 h]
              (so τ > h at a third of them): max relative difference (target 1e-8).
  boundary  — `analysis.boundary.trace_boundary` at --boundary-h values of h in [0.05, 0.6] s on the matrix-free
              path and, where it fits, on the dense path; the largest difference of the boundaries (target
              1e-4 s), the times and their ratio.
Sizes are target state counts; M = round((n + 1) / 35) copies of the built-in microgrid are used (ring ties,
default impedance and load spread).

Usage: python bench/large.py [--stages scaling,accuracy,boundary] [--sizes 1000,2000,5000,10000]
       [--accuracy-sizes 1000,2000] [--accuracy-points 200] [--boundary-sizes 1000,10000] [--boundary-h 20]
       [--accuracy-time-limit S] [--dense-max-n 2100] [--workers N] [--quick] [--json FILE]
--quick: scaling at 1000 and 2000, accuracy with 5 points at 1000, boundary at 1000 with 2 values of h.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
for pkg in ("sim_plant", "controllers", "analysis"):
    p = str(ROOT / "ros_ws" / "src" / pkg)
    if p not in sys.path:
        sys.path.append(p)

POINT = (0.43, 0.31)


def copies_for(n: int) -> int:
    return max(1, round((n + 1) / 35))


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def _large(M: int):
    from analysis.large_ncs import networked_ncs
    from sim_plant.networked import NetworkSpec

    return networked_ncs(NetworkSpec(n_microgrids=M))


def stage_scaling(n: int, dense_max_n: int) -> dict:
    M = copies_for(n)
    t0 = time.perf_counter()
    large = _large(M)
    mf = large.evaluator(dense_below=0)
    mf._action()  # exact trace and 1-norm of the operator (n columns, blockwise)
    t_build = time.perf_counter() - t0
    out = {"n_target": n, "M": M, "n": large.model.n, "build_s": t_build, "norm1": mf._expm.norm1,
           "expm": mf.expm}
    v0 = np.random.default_rng(0).standard_normal(mf.lifted_size(*POINT))
    t0 = time.perf_counter()
    if mf.expm == "shift-invert":  # the per-h and per-(h, τ) set-up, timed apart (rho_details reuses them)
        from analysis.ncs import split_delay

        sai = mf._sai(POINT[0])
        t1 = time.perf_counter()
        mf._thin(POINT[0], split_delay(*POINT)[1])
        t2 = time.perf_counter()
        out.update(sai_lu_s=t1 - t0, thin_s=t2 - t1)
    d = mf.rho_details(*POINT, v0=v0)
    out.update(mf_s=time.perf_counter() - t0, rho_mf=d.rho, residual=d.residual, applications=d.n_applications,
               lifted=d.size, peak_rss_mb_mf=peak_rss_mb(), expm_fallbacks=mf.n_expm_fallbacks)
    if mf.expm == "shift-invert":
        # one application of the map is one exponential (the certificate's, by the Taylor method, excluded)
        out["sai_solves"] = sai.n_solves
        out["sai_steps_per_application"] = sai.n_solves / (2 if sai.refine else 1) / max(1, d.n_applications - 1)
        out["ms_per_application"] = 1e3 * (out["mf_s"] - out["sai_lu_s"] - out["thin_s"]) / d.n_applications
    if large.model.n <= dense_max_n:
        dense = large.evaluator(dense_below=10**9)
        t0 = time.perf_counter()
        r1 = dense.rho(*POINT)
        t1 = time.perf_counter()
        dense.rho(0.2, 0.1)  # a second point: the first one includes the modal set-up
        t2 = time.perf_counter()
        out.update(dense_first_s=t1 - t0, dense_s=t2 - t1, rho_dense=r1, rel_diff=abs(d.rho - r1) / r1,
                   ratio_dense_over_mf=(t2 - t1) / out["mf_s"], peak_rss_mb=peak_rss_mb())
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def stage_accuracy(n: int, points: int, time_limit_s: float | None = None) -> dict:
    large = _large(copies_for(n))
    mf, dense = large.evaluator(dense_below=0), large.evaluator(dense_below=10**9)
    rng = np.random.default_rng(13)
    hs = rng.uniform(0.05, 0.6, points)
    taus = hs * rng.uniform(0.0, 1.5, points)
    worst, rows, t_mf, t_dense = 0.0, [], 0.0, 0.0
    t_start = time.perf_counter()
    for h, tau in zip(hs, taus, strict=True):
        if time_limit_s is not None and time.perf_counter() - t_start > time_limit_s:
            break  # the points are drawn up front, so a shorter run is a prefix of the full one
        t0 = time.perf_counter()
        d = mf.rho_details(h, tau, v0=np.random.default_rng(0).standard_normal(mf.lifted_size(h, tau)))
        t1 = time.perf_counter()
        r = dense.rho(h, tau)
        t2 = time.perf_counter()
        t_mf, t_dense = t_mf + t1 - t0, t_dense + t2 - t1
        rel = abs(d.rho - r) / r
        worst = max(worst, rel)
        rows.append([float(h), float(tau), d.rho, r, rel, d.residual])
        print(f"  accuracy n={large.model.n}: h={h:.4f} tau={tau:.4f} rho_mf={d.rho:.12f} rho_dense={r:.12f} "
              f"rel={rel:.2e} res={d.residual:.1e} ({t1 - t0:.1f} s / {t2 - t1:.1f} s)", file=sys.stderr, flush=True)
    done = len(rows)
    return {"n": large.model.n, "points": done, "points_asked": points,
            "tau_above_h": int(np.sum(taus[:done] > hs[:done])), "max_rel_diff": worst,
            "max_abs_diff": max((abs(r[2] - r[3]) for r in rows), default=None),
            "max_residual": max((r[5] for r in rows), default=None),
            "mf_s": t_mf, "dense_s": t_dense, "rows": rows, "peak_rss_mb": peak_rss_mb()}


def stage_boundary(n: int, n_h: int, dense_max_n: int, workers: int | None) -> dict:
    from analysis.boundary import BoundarySettings, trace_boundary

    M = copies_for(n)
    hs = np.linspace(0.05, 0.6, n_h)
    st = BoundarySettings(tau_max_s=1.0, n_scan=11, tol_s=1e-4)
    spec = {"n_microgrids": M}
    out = {"n_target": n, "M": M, "h_values": n_h}
    res = {}
    for label, dense_below in (("mf", 0), ("dense", 10**9)):
        if label == "dense" and M * 35 - 1 > dense_max_n:
            continue
        t0 = time.perf_counter()
        r = trace_boundary({"kind": "large", "spec": spec, "tie_bias_pu": None, "dense_below": dense_below}, hs, st,
                           workers=workers)
        out[f"{label}_s"] = time.perf_counter() - t0
        out[f"{label}_evaluations"] = r.times_s["evaluations"]
        res[label] = r
    if "dense" in res:
        worst = 0.0
        for a, b in zip(res["mf"].rows, res["dense"].rows, strict=True):
            if len(a["intervals"]) != len(b["intervals"]):
                worst = float("inf")
                continue
            for ia, ib in zip(a["intervals"], b["intervals"], strict=True):
                worst = max(worst, abs(ia[0] - ib[0]), abs(ia[1] - ib[1]))
        out["max_boundary_diff_s"] = worst
        out["ratio_dense_over_mf"] = out["dense_s"] / out["mf_s"]
    out["boundary_mf"] = [r["intervals"] for r in res["mf"].rows]
    out["peak_rss_mb"] = peak_rss_mb()
    return out


def _run_child(args: list[str]) -> dict:
    proc = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    sys.stderr.write(proc.stderr)
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--stages", default="scaling,accuracy,boundary")
    ap.add_argument("--sizes", default="1000,2000,5000,10000")
    ap.add_argument("--accuracy-sizes", default="1000,2000")
    ap.add_argument("--accuracy-points", type=int, default=200)
    ap.add_argument("--accuracy-time-limit", type=float, default=None,
                    help="stop the accuracy stage after this many seconds per size (the points done are reported)")
    ap.add_argument("--boundary-sizes", default="1000,10000")
    ap.add_argument("--boundary-h", type=int, default=20)
    ap.add_argument("--dense-max-n", type=int, default=2100)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=None)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:  # one stage at one size, in this process: print its JSON
        stage, n = args.child.split(":")
        if stage == "scaling":
            out = stage_scaling(int(n), args.dense_max_n)
        elif stage == "accuracy":
            out = stage_accuracy(int(n), args.accuracy_points, args.accuracy_time_limit)
        else:
            out = stage_boundary(int(n), args.boundary_h, args.dense_max_n, args.workers)
        print(json.dumps(out, default=float))
        return 0
    if args.quick:
        args.sizes, args.accuracy_sizes, args.accuracy_points = "1000,2000", "1000", 5
        args.boundary_sizes, args.boundary_h = "1000", 2
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    sizes = {"scaling": args.sizes, "accuracy": args.accuracy_sizes, "boundary": args.boundary_sizes}
    report = {"machine": {"cpus": os.cpu_count(), "load_avg": os.getloadavg()}, "stages": {}}
    common = ["--dense-max-n", str(args.dense_max_n), "--accuracy-points", str(args.accuracy_points),
              "--boundary-h", str(args.boundary_h)] + (["--workers", str(args.workers)] if args.workers else [])
    if args.accuracy_time_limit is not None:
        common += ["--accuracy-time-limit", str(args.accuracy_time_limit)]
    for stage in stages:
        report["stages"][stage] = []
        for n in (int(s) for s in sizes[stage].split(",") if s.strip()):
            t0 = time.perf_counter()
            r = _run_child(["--child", f"{stage}:{n}", *common])
            r["wall_s"] = time.perf_counter() - t0
            report["stages"][stage].append(r)
            slim = {k: v for k, v in r.items() if k not in ("rows", "boundary_mf")}
            print(f"{stage} n~{n}: " + json.dumps(slim, default=float), flush=True)
    report["machine"]["load_avg_end"] = os.getloadavg()
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
