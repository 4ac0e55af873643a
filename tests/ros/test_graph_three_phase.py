"""The ROS graph in lockstep with the three-phase (unbalanced) plant: ``plant_model: three_phase`` reaches the
plant, MGC and LC nodes through the run configuration, and the plant's trajectory equals the offline hybrid
simulator's bit for bit (as tests/ros/test_graph_lockstep.py checks for the balanced plant)."""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest
import yaml

from analysis.graph_results import load_trajectory
from analysis.hybrid import run_scenario
from analysis.scenario import load_scenario

pytestmark = [pytest.mark.ros, pytest.mark.slow]

RUN_TIMEOUT_S = 120.0

# The restoration scenario's cyber values (h = 0.43 s, tau ~ N(0.31, 0.031) s on the downlink), 12 s long with
# the 671 pick-up at 4 s: short for CI, long enough for the pick-up to reach the loop.
RESTORATION_12S_3PH = {
    "name": "restoration_12s_three_phase", "description": "restoration on the three-phase plant, 12 s",
    "case": "ieee13_microgrid", "plant_model": "three_phase", "duration_s": 12, "seed": 7,
    "cyber": {"h_s": 0.43, "up": {"delay_s": 0.0},
              "down": {"delay_kind": "normal", "delay_s": 0.31, "delay_std_s": 0.031}, "reorder": "drop_stale"},
    "events": [{"at_s": 4, "event": "restore_671"}],
}


def test_lockstep_three_phase_equals_offline(ros_env, ros_procs, tmp_path):
    sc_path = tmp_path / "scenario.yaml"
    sc_path.write_text(yaml.safe_dump(RESTORATION_12S_3PH, sort_keys=False))
    out = tmp_path / "run"
    argv = [ros_env.python, "-m", "analysis.cli", "run", str(sc_path), "--out", str(out),
            "--domain-id", str(ros_env.domain_id), "--no-plot"]
    t0 = time.monotonic()
    proc = ros_procs.start("run3ph", argv)
    try:
        rc = proc.wait(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        rc = None
    out_text, err_text = ros_procs.output("run3ph")
    log = f"--- run ({time.monotonic() - t0:.1f} s) stdout\n{out_text}\n--- stderr\n{err_text}"
    assert rc == 0, f"mgncs run exit status {rc}\n{log}"
    ros_procs.stop("run3ph")

    summary = json.loads((out / "summary.json").read_text())
    assert summary["ros"]["status"] == "completed", log
    assert json.loads((out / "run_config.json").read_text())["scenario"]["plant_model"] == "three_phase"

    sc = load_scenario(sc_path)
    assert sc.plant_model == "three_phase"
    off = run_scenario(sc)
    ros = load_trajectory(out)
    assert ros["output_names"] == off.output_names and "vuf_675" in ros["output_names"]
    assert ros["input_names"] == off.input_names
    assert np.array_equal(ros["t_s"], off.t_s), "different sample times"
    for key, ref in (("outputs", off.outputs), ("inputs", off.inputs)):
        assert ros[key].shape == ref.shape
        diff = np.abs(ros[key] - ref)
        assert np.array_equal(ros[key], ref), f"{key} differ: max |ROS - offline| = {diff.max():.3g}"
    # the pick-up moved the plant (the comparison is not between two flat lines)
    f = off.outputs[:, off.output_names.index("f_pcc")]
    assert f.min() < 1.0 - 1e-4
    print(f"three-phase lockstep: {off.t_s.size} rows equal, launcher {time.monotonic() - t0:.1f} s")
