"""`mgncs campaign` through the ROS 2 graph with a device under test: the external example MGC
(examples/external_mgc, its own PI tuning) takes our MGC's place in every cell; each cell is a recorded lockstep
run, and — a lockstep run equals the offline simulator bit for bit — the observed verdicts and growth rates are
those of the offline runner with the same tuning, and the predictions are the analyser's for that tuning."""

from __future__ import annotations

import csv
import subprocess
from pathlib import Path

import pytest
import yaml

from microgrid_graph.mcap_reader import bag_info

pytestmark = [pytest.mark.ros, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
GAINS = {"kp_f": 1.25, "ki_f": 0.35, "kp_v": 1.5, "ki_v": 0.3}  # the example's tuning, not the case's
CAMPAIGN = {
    "name": "ros_external", "description": "an external MGC either side of its boundary at h = 0.6 s (rho 0.93, 1.07)",
    "scenarios": ["restoration"], "duration_s": 20, "kick_pu": 1e-3, "runner": "ros", "mgc_pi": GAINS,
    "controller": {"external": ["mgc"],
                   "command": ["{python}", str(REPO / "examples" / "external_mgc" / "external_mgc.py"), "--ros-args",
                               "-p", "contract:={contract}",
                               *[a for k, v in GAINS.items() for a in ("-p", f"{k}:={v}")]]},
    "matrix": {"h_s": [0.6], "delay_s": [0.1, 0.9]},
}


def _campaign(ros_env, tmp_path, data: dict, runner: str) -> list[dict]:
    path = tmp_path / f"{runner}.yaml"
    path.write_text(yaml.safe_dump(data))
    out = tmp_path / runner
    proc = subprocess.run([ros_env.python, "-m", "analysis.cli", "campaign", str(path), "--out", str(out),
                           "--workers", "1", "--no-plot", "--no-progress"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    with open(out / "campaign.csv") as fh:
        return list(csv.DictReader(fh))


def test_campaign_of_an_external_mgc_recorded_and_equal_to_offline(ros_env, tmp_path):
    ros = _campaign(ros_env, tmp_path, CAMPAIGN, "ros")
    offline = {k: v for k, v in CAMPAIGN.items() if k != "controller"} | {"runner": "offline"}
    off = _campaign(ros_env, tmp_path, offline, "offline")
    assert [r["observed"] for r in ros] == ["stable", "unstable"]
    assert all(r["predicted"] == r["observed"] and r["agree"] == "yes" and r["judged"] == "yes" for r in ros)
    for cell, a, b in zip(("c000", "c001"), ros, off, strict=True):
        # the same numbers from the graph with the external MGC and from the offline simulator (bit for bit)
        for col in ("predicted_radius", "observed", "sigma_per_s", "settling_s"):
            assert a[col] == b[col], (col, a, b)
        info = bag_info(tmp_path / "ros" / a["recording"])
        counts = {t["topic"]: t["count"] for t in info["topics"]}
        assert info["complete"] and counts["/plant/sample"] >= 20 / 0.6 and counts["/mgc/command"] > 0
        assert "steps answered, 0 messages rejected" in (tmp_path / "ros" / "cells" / f"{cell}.external.log"
                                                          ).read_text()
        assert b["recording"] == ""
