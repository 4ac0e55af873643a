"""`mgncs inject` does not disturb the run it changes (issue 10): a realtime x1 run with 10 `mgncs inject --run`
calls, accepted and refused, spread over the run, beside the same run without them (at the same time, so that a
stall of the machine hits both). The excess is achieved - configured delay of each setpoint (the summary's
``excess_delay_s``), so an accepted injection that changes the configured delay does not show in it; only a
disturbance of the graph does.

Asserted per call (at most one of ten over, none over 50 ms): no command in flight during a call is later
than the run without injections lets its own
commands be at that time, plus 1 ms. Printed: both runs' whole-run p99. With the calls through DDS (`mgncs inject
--domain-id`: a new participant joins and leaves the domain each time) the whole-run p99 went 4.01 -> 26.90 ms and
4.03 -> 31.04 ms; through the control socket the two p99 were within 1 ms in 8 of 14 paired runs on a shared 2-core
VM, the others differing by -2.33 to +6.00 ms at samples away from any call, 3 of 6 with the run without
injections the worse one: that machine's own run-to-run noise (docs/ros_graph.md)."""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest
import yaml

from analysis.graph_results import load_trajectory
from microgrid_graph.control_socket import ControlClient, ControlError, socket_path

pytestmark = [pytest.mark.ros, pytest.mark.slow]
TOLERANCE_S = 0.001
DURATION_S = 40.0

# The restoration scenario's cyber settings (h = 0.43 s, tau ~ N(0.31, 0.031) s on the downlink, ideal uplink).
SCENARIO = {
    "name": "restoration_40s", "description": "restoration cyber settings, 40 s, load pick-up at 8 s",
    "duration_s": DURATION_S, "seed": 7,
    "cyber": {"h_s": 0.43, "up": {"delay_s": 0.0},
              "down": {"delay_kind": "normal", "delay_s": 0.31, "delay_std_s": 0.031}, "reorder": "drop_stale"},
    "events": [{"at_s": 8, "event": "restore_671"}],
}

# (arguments, refusal reason or None if accepted). The accepted ones keep the loop where it is (the values it
# has, a small jitter for 3 s), so the configured delay stays meaningful and the loop stable.
INJECTS = [
    (["--leg", "down", "--delay", "0.31"], None),
    (["--delay", "-0.1"], "delay_s must be a finite number >= 0 (got -0.1)"),
    (["--leg", "down", "--jitter", "0.005", "--for", "3"], None),
    (["--leg", "up", "--loss", "1.5"], "loss_probability must be in [0, 1] (got 1.5)"),
    (["--leg", "up", "--loss", "0"], None),
    (["--leg", "down", "--jitter", "nan"], "jitter_s must be a finite number >= 0"),
    (["--leg", "up", "--delay", "0"], None),
    (["--leg", "down", "--delay", "inf"], "delay_s must be a finite number >= 0"),
    (["--leg", "down", "--jitter", "0"], None),
    (["--leg", "up", "--jitter", "-1"], "jitter_s must be a finite number >= 0"),
]
FIRST_AT_S, EVERY_S = 3.0, 3.3  # the calls at t = 3, 6.3, ..., 32.7 s of simulation time


def _sim_time(run_dir) -> float | None:
    try:
        return ControlClient(run_dir, timeout_s=2.0).sim_time(2.0)
    except ControlError:
        return None


def _start(ros_env, ros_procs, tmp_path, label: str, domain_args: list[str]):
    sc = tmp_path / "scenario.yaml"
    sc.write_text(yaml.safe_dump(SCENARIO))
    out = tmp_path / label
    proc = ros_procs.start(label, [ros_env.python, "-m", "analysis.cli", "run", str(sc), "--out", str(out),
                                   "--clock", "realtime", "--rate", "1.0", *domain_args, "--no-plot", "--no-record"])
    return proc, out


def _finish(ros_procs, label: str, proc, out) -> tuple[dict, dict]:
    try:
        rc = proc.wait(timeout=DURATION_S + 60)
    except subprocess.TimeoutExpired:
        rc = None
    stdout, stderr = ros_procs.output(label)
    assert rc == 0, f"{label}: exit status {rc}\n{stdout}\n{stderr}"
    s = json.loads((out / "summary.json").read_text())
    assert s["ros"]["status"] == "completed" and s["simulated_s"] == pytest.approx(DURATION_S)
    assert not socket_path(out).exists(), "the cyber link left its control socket behind"
    return s, json.loads((out / "nodes" / "cyber_link.json").read_text())


def _wait_sim_time(ros_procs, runs: dict, due: float, t_end: float) -> float:
    """Until both runs have reached ``due`` (sim time through their control sockets: no DDS participant);
    the time of the run with the injections."""
    while True:
        now = {}
        for label, (proc, out) in runs.items():
            assert proc.poll() is None, f"{label} ended early\n{ros_procs.output(label)}"
            now[label] = _sim_time(out) if socket_path(out).exists() else None
        assert time.monotonic() < t_end, f"sim time did not reach {due} s: {now}"
        if all(t is not None and t >= due for t in now.values()):
            return now["with"]
        time.sleep(0.05 if all(t is not None and t > due - 0.5 for t in now.values()) else 0.2)


def _excess(run_dir) -> np.ndarray:
    """(sampled time, achieved - configured delay) of every applied setpoint of a run."""
    ap = load_trajectory(run_dir, thin=False)["applied"]
    return np.column_stack([ap[:, 2], ap[:, 4] - ap[:, 2] - ap[:, 5]])


def test_inject_leaves_excess_delay_p99_unchanged(ros_env, ros_procs, tmp_path, capsys):
    # The two runs go at the same time (the one without injections in a domain of its own, chosen by the
    # launcher): a stall of this shared VM then hits both (run after run, the p99 of the same run without
    # injections varied from 3.8 to 22.7 ms, docs/ros_graph.md), and what differs is only the injections.
    runs = {"with": _start(ros_env, ros_procs, tmp_path, "with", ["--domain-id", str(ros_env.domain_id)]),
            "without": _start(ros_env, ros_procs, tmp_path, "without", [])}
    calls = []
    t_end = time.monotonic() + DURATION_S + 50.0
    for i, (args, why) in enumerate(INJECTS):
        now = _wait_sim_time(ros_procs, runs, FIRST_AT_S + i * EVERY_S, t_end)
        name = f"inject{i}"
        p = ros_procs.start(name, [ros_env.python, "-m", "analysis.cli", "inject", *args, "--run",
                                   str(runs["with"][1]), "--timeout", "10"])
        try:
            rc = p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            rc = None
        so, se = ros_procs.output(name)
        calls.append((args, why, rc, so, se, now, _sim_time(runs["with"][1])))
    run, link = _finish(ros_procs, "with", *runs["with"])
    base, base_link = _finish(ros_procs, "without", *runs["without"])
    assert base_link["injections"] == []
    for args, why, rc, so, se, _, _ in calls:
        if why is None:
            assert rc == 0 and "injected into /cyber_link (control socket)" in so, f"{args}: {rc}\n{so}\n{se}"
        else:
            assert rc == 2 and "refused by /cyber_link" in se and why in se, f"{args}: {rc}\n{so}\n{se}"
    accepted = [c for c in calls if c[1] is None]
    # every accepted call was applied once, in order, while its `mgncs inject` ran (t_s: the last message the
    # link had seen, so up to one sampling period before the call started)
    assert len(link["injections"]) == len(accepted), link["injections"]
    h_s = SCENARIO["cyber"]["h_s"]
    for (args, _, _, _, _, t_req, t_back), inj in zip(accepted, link["injections"], strict=True):
        assert t_req - h_s <= inj["t_s"] <= t_back, (args, t_req, t_back, inj)
    assert "injection_until_s" in link["injections"][1]["set"]
    ex0, ex1 = base["ros"]["excess_delay_s"], run["ros"]["excess_delay_s"]
    assert min(ex0["count"], ex1["count"]) > 150
    # Per call: the commands in flight while it ran (sampled from one period plus the largest delay before it
    # started until it returned) are no later than the run without injections, at the same time, lets its own
    # commands be: its p99, or its worst excess within 2 s of that time (the runs go together, so a stall of the
    # machine hits both), plus 1 ms. The DDS path delayed every command of a sample set by 0.14-0.28 s here.
    e_with, e_without = _excess(runs["with"][1]), _excess(runs["without"][1])
    worst = []
    for args, _, _, _, _, t_req, t_back in calls:
        t_back = t_req + 1.0 if t_back is None else t_back
        a, b = t_req - h_s - 0.45, t_back
        inside = e_with[(e_with[:, 0] >= a) & (e_with[:, 0] <= b), 1]
        near = e_without[(e_without[:, 0] >= a - 2.0) & (e_without[:, 0] <= b + 2.0), 1]
        limit = max(ex0["p99"], near.max(initial=0.0)) + TOLERANCE_S
        worst.append((inside.max(initial=0.0), limit))
        assert inside.size >= 3, (args, a, b)
    # At most one call of ten over its limit (a stall of this VM can hit one run alone: 23.5 ms at one call in
    # one CI dry run of three), and none near the DDS path's disturbance (0.09-0.28 s per call).
    over = [(w, lim) for w, lim in worst if w > lim]
    assert len(over) <= 1 and max(w for w, _ in worst) < 0.05, f"calls over their limit (ms): {over}"
    with capsys.disabled():
        print(f"\n[inject undisturbed] realtime x1 {DURATION_S:g} s, excess delay over {ex1['count']} setpoints: "
              f"without injects p50 {ex0['p50'] * 1e3:.2f} p99 {ex0['p99'] * 1e3:.2f} max {ex0['max'] * 1e3:.2f} ms; "
              f"with {len(calls)} `mgncs inject --run` ({len(accepted)} accepted) p50 {ex1['p50'] * 1e3:.2f} p99 "
              f"{ex1['p99'] * 1e3:.2f} max {ex1['max'] * 1e3:.2f} ms; p99 difference "
              f"{(ex1['p99'] - ex0['p99']) * 1e3:+.2f} ms")
        print("[inject undisturbed] worst excess in flight during each call / limit (ms): "
              + ", ".join(f"{w * 1e3:.2f}/{lim * 1e3:.2f}" for w, lim in worst))
