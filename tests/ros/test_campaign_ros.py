"""`mgncs campaign` through the ROS 2 graph: every cell a recorded lockstep run, and — since a lockstep run equals
the offline simulator bit for bit — the same observed verdicts and growth rates as the offline runner."""

from __future__ import annotations

import csv
import subprocess

import pytest
import yaml

from microgrid_graph.mcap_reader import bag_info

pytestmark = [pytest.mark.ros, pytest.mark.slow]

CAMPAIGN = {"name": "ros_two", "description": "two cells either side of the upper boundary at h = 0.3 s",
            "scenarios": ["restoration"], "duration_s": 20, "kick_pu": 1e-3, "runner": "ros",
            "matrix": {"h_s": [0.3], "delay_s": [0.1, 0.5]}}


def _campaign(ros_env, tmp_path, runner: str) -> list[dict]:
    path = tmp_path / f"{runner}.yaml"
    path.write_text(yaml.safe_dump(CAMPAIGN))
    out = tmp_path / runner
    proc = subprocess.run([ros_env.python, "-m", "analysis.cli", "campaign", str(path), "--out", str(out),
                           "--runner", runner, "--workers", "1", "--no-plot", "--no-progress"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
    with open(out / "campaign.csv") as fh:
        return list(csv.DictReader(fh))


def test_campaign_cells_are_recorded_ros_runs_equal_to_offline(ros_env, tmp_path):
    ros = _campaign(ros_env, tmp_path, "ros")
    off = _campaign(ros_env, tmp_path, "offline")
    assert [r["observed"] for r in ros] == ["stable", "unstable"]
    assert all(r["predicted"] == r["observed"] and r["agree"] == "yes" and r["judged"] == "yes" for r in ros)
    for a, b in zip(ros, off, strict=True):
        # the same numbers from the graph and from the offline simulator (lockstep: bit for bit)
        for col in ("predicted_radius", "observed", "sigma_per_s", "settling_s"):
            assert a[col] == b[col], (col, a, b)
        info = bag_info(tmp_path / "ros" / a["recording"])
        counts = {t["topic"]: t["count"] for t in info["topics"]}
        assert info["complete"] and counts["/plant/sample"] >= 20 / 0.3
        assert b["recording"] == ""
