"""The ROS graph of two networked microgrids in lockstep (microgrid_graph.areas): each microgrid's participants
(cyber_link, mgc, pcc_reporter, lc_G1..G3) in its namespace /mg1, /mg2, one plant for the networked plant; the
plant's trajectory equals the offline simulator's (analysis.networked_hybrid) bit for bit, as
tests/ros/test_graph_lockstep.py checks for the single microgrid."""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest
import yaml

from analysis.graph_results import load_trajectory, recorded_messages
from analysis.networked_hybrid import run_networked_scenario
from analysis.scenario import load_scenario

pytestmark = [pytest.mark.ros, pytest.mark.slow]

RUN_TIMEOUT_S = 150.0

# The restoration scenario's cyber values (h = 0.43 s, tau ~ N(0.31, 0.031) s on the downlink, so each microgrid's
# link draws its own random delays), 12 s with the 671 pick-up in mg2 at 4 s: short for CI, long enough for both
# MGCs to act on it (mg1 through the tie).
TWO_MICROGRIDS_12S = {
    "name": "two_microgrids_12s", "description": "two networked microgrids, 671 of mg2 picked up at 4 s",
    "case": "ieee13_microgrid", "microgrids": 2, "duration_s": 12, "seed": 7,
    "cyber": {"h_s": 0.43, "up": {"delay_s": 0.0},
              "down": {"delay_kind": "normal", "delay_s": 0.31, "delay_std_s": 0.031}, "reorder": "drop_stale"},
    "events": [{"at_s": 4, "event": "mg2/restore_671"}],
}


def test_lockstep_two_microgrids_equal_offline(ros_env, ros_procs, tmp_path):
    sc_path = tmp_path / "scenario.yaml"
    sc_path.write_text(yaml.safe_dump(TWO_MICROGRIDS_12S, sort_keys=False))
    out = tmp_path / "run"
    argv = [ros_env.python, "-m", "analysis.cli", "run", str(sc_path), "--out", str(out),
            "--domain-id", str(ros_env.domain_id), "--no-plot"]
    t0 = time.monotonic()
    proc = ros_procs.start("run2mg", argv)
    try:
        rc = proc.wait(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        rc = None
    out_text, err_text = ros_procs.output("run2mg")
    log = f"--- run ({time.monotonic() - t0:.1f} s) stdout\n{out_text}\n--- stderr\n{err_text}"
    assert rc == 0, f"mgncs run exit status {rc}\n{log}"
    ros_procs.stop("run2mg")

    summary = json.loads((out / "summary.json").read_text())
    assert summary["ros"]["status"] == "completed", log
    assert summary["microgrids"] == 2
    # 2 x (cyber_link, mgc, pcc_reporter, 3 LCs) in their namespaces, the plant and the recorder, all exited 0
    nodes = summary["ros"]["nodes"]
    want = {f"mg{i}/{n}" for i in (1, 2) for n in ("cyber_link", "mgc", "pcc_reporter", "lc_G1", "lc_G2", "lc_G3")}
    assert want <= set(nodes) and "plant" in nodes, nodes
    for i in (1, 2):
        mgc = json.loads((out / "nodes" / f"mg{i}" / "mgc.json").read_text())
        assert mgc["counters"]["computed_samples"] == 28, mgc["counters"]  # samples at 0, 0.43, .., 11.61 s
        assert mgc["messages"]["rejected"] == 0

    sc = load_scenario(sc_path)
    off = run_networked_scenario(sc)
    ros = load_trajectory(out)
    assert ros["output_names"] == off.output_names and "p_tie_mg2" in ros["output_names"]
    assert ros["input_names"] == off.input_names
    assert np.array_equal(ros["t_s"], off.t_s), "different sample times"
    for key, ref in (("outputs", off.outputs), ("inputs", off.inputs)):
        assert ros[key].shape == ref.shape
        diff = np.abs(ros[key] - ref)
        assert np.array_equal(ros[key], ref), f"{key} differ: max |ROS - offline| = {diff.max():.3g}"
    # the pick-up moved both microgrids (the comparison is not between flat lines), and the tie carried it
    n = off.output_names
    for mg in ("mg1", "mg2"):
        assert off.outputs[:, n.index(f"f_pcc_{mg}")].min() < 1.0 - 1e-4
    assert off.outputs[:, n.index("p_tie_mg1")].max() > 0.2
    # both microgrids' protocol topics are in the recording, each with its own traffic
    rec = recorded_messages(out / "run.mcap", ["/mg1/mgc/command", "/mg2/mgc/command", "/mg2/plant/tie",
                                               "/mg1/field/G3/command"])
    for i in (1, 2):
        cmds = rec[f"/mg{i}/mgc/command"]
        assert len(cmds) == 3 * 28 and {c.target for c in cmds} == {"G1", "G2", "G3"}
    assert len(rec["/mg2/plant/tie"]) == 28 and len(rec["/mg1/field/G3/command"]) == 28
    print(f"two microgrids lockstep: {off.t_s.size} rows equal, launcher {time.monotonic() - t0:.1f} s")
