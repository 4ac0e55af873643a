"""Benchmark: the graph across network hosts (every node in its own network namespace, DDS over UDP with
unicast discovery) against the same graph on one host, measured in the same run.

1. Lockstep, the 60 s restoration (load 671 at 20 s): the plant's wall time, ms per round and real-time
   factor on one host and across hosts, and the ratio hosts / one host.
2. Realtime x1, 20 s with the restoration's cyber settings: achieved minus configured delay (the real
   graph's latency on top of the emulated one), p50 and p99, on one host and across hosts, against the
   floor measured beside each run: a plain (normally scheduled) thread that sleeps 1 ms and records how
   late it wakes (``microgrid_graph.wakeup_probe``). Target (issue 10): p99 excess across hosts at most
   2 ms above that floor's p99.

Needs root (network namespaces). Say which machine gave the numbers: they are absolute times.

    python bench/hosts.py [--repeat 3]

With --repeat N the cases alternate (one host, hosts, one host, ...) so that a change of load hits
both; the lockstep figures are the best of N, the realtime ones each run and their median.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

from microgrid_graph.wakeup_probe import WakeupProbe

CYBER = {"h_s": 0.43, "up": {"delay_s": 0.0},
         "down": {"delay_kind": "normal", "delay_s": 0.31, "delay_std_s": 0.031}, "reorder": "drop_stale"}
LOCKSTEP = {"name": "restoration_60s", "description": "restoration, 60 s", "duration_s": 60, "seed": 7,
            "cyber": CYBER, "events": [{"at_s": 20, "event": "restore_671"}]}
REALTIME = {"name": "restoration_20s", "description": "restoration cyber settings, 20 s", "duration_s": 20,
            "seed": 7, "cyber": CYBER, "events": [{"at_s": 8, "event": "restore_671"}]}


def run(tmp: Path, scenario: dict, hosts: bool, realtime: bool, tag: str) -> tuple[dict, dict | None]:
    sc = tmp / f"{scenario['name']}.yaml"
    sc.write_text(yaml.safe_dump(scenario))
    out = tmp / tag
    argv = [sys.executable, "-m", "analysis.cli", "run", str(sc), "--out", str(out), "--no-plot", "--no-record"]
    if hosts:
        argv += ["--hosts", "per-node"]
    if realtime:
        argv += ["--clock", "realtime", "--rate", "1"]
    probe = WakeupProbe(priority=None) if realtime else None
    if probe is not None:
        probe.__enter__()
    try:
        res = subprocess.run(argv, capture_output=True, text=True, timeout=600)
    finally:
        if probe is not None:
            probe.__exit__()
    if res.returncode != 0:
        raise SystemExit(f"[bench] {tag}: mgncs run exit status {res.returncode}\n{res.stdout}\n{res.stderr}")
    return json.loads((out / "summary.json").read_text())["ros"], None if probe is None else probe.stats()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=1, help="runs of each case, alternated (default 1)")
    args = ap.parse_args()
    if os.geteuid() != 0:
        print("[bench] hosts: not run, network namespaces need root")
        return 0
    print(f"[bench] load before: {os.getloadavg()[0]:.2f} (1-min average), {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory(prefix="mgncs-bench-hosts-") as d:
        tmp = Path(d)
        lock = {False: [], True: []}
        for i in range(args.repeat):
            for hosts in (False, True):
                r, _ = run(tmp, LOCKSTEP, hosts, False, f"lock{i}{'h' if hosts else '1'}")
                rounds = r["plant"]["counters"]["samples"]
                lock[hosts].append((r["plant"]["wall_s"], rounds, r["realtime_factor"]))
        for hosts, rows in lock.items():
            best = min(rows)
            print(f"[bench] lockstep 60 s, {'8 hosts' if hosts else 'one host'}: plant {best[0]:.2f} s wall, "
                  f"{best[1]} rounds, {best[0] / best[1] * 1e3:.2f} ms per round, {best[2]:.1f}x real time "
                  f"(best of {len(rows)})")
        ratio = min(lock[True])[0] / min(lock[False])[0]
        print(f"[bench] lockstep: 8 hosts / one host = {ratio:.2f} (round time)")
        rt = {False: [], True: []}
        for i in range(args.repeat):
            for hosts in (False, True):
                r, floor = run(tmp, REALTIME, hosts, True, f"rt{i}{'h' if hosts else '1'}")
                ex = r["excess_delay_s"]
                rt[hosts].append((ex["p50"], ex["p99"], floor["p99"]))
                over = ex["p99"] - floor["p99"]
                print(f"[bench] realtime x1 20 s, {'8 hosts' if hosts else 'one host'}: excess delay p50 "
                      f"{ex['p50'] * 1e3:.2f} ms, p99 {ex['p99'] * 1e3:.2f} ms over {ex['count']} setpoints; floor "
                      f"(plain sleeping thread, same run) p50 {floor['p50'] * 1e3:.3f} ms, "
                      f"p99 {floor['p99'] * 1e3:.3f} ms, max {floor['max'] * 1e3:.1f} ms; "
                      f"p99 excess - floor p99 = {over * 1e3:.2f} ms"
                      + (f" (target <= 2 ms: {'met' if over <= 0.002 else 'NOT met'})" if hosts else ""))
        # medians over the repeats: one stalled run must not decide
        med = {h: np.median(np.array(rows), axis=0) for h, rows in rt.items()}
        print(f"[bench] realtime x1, median of {args.repeat}: excess p50 8 hosts {med[True][0] * 1e3:.2f} ms vs "
              f"one host "
              f"{med[False][0] * 1e3:.2f} ms (+{(med[True][0] - med[False][0]) * 1e3:.2f} ms); p99 8 hosts "
              f"{med[True][1] * 1e3:.2f} ms vs one host {med[False][1] * 1e3:.2f} ms "
              f"(+{(med[True][1] - med[False][1]) * 1e3:.2f} ms); floor p99 {med[True][2] * 1e3:.3f} ms; "
              f"8 hosts p99 - floor p99 = {(med[True][1] - med[True][2]) * 1e3:.2f} ms (target <= 2 ms: "
              f"{'met' if med[True][1] - med[True][2] <= 0.002 else 'NOT met'})")
    print(f"[bench] load after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
