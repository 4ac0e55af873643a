"""The graph in containers (`make image`, `mgncs run --containers`), on a Docker engine the test starts
itself when none is running (scripts/docker-engine.sh: Debian's docker.io, a private data root and
socket under build/docker, stopped afterwards).

- The image builds offline (no registry: a debootstrap base, a wheelhouse, `docker build --network
  none`) and is cached by content: the second build finds it and builds nothing.
- The 60 s restoration in lockstep, one container per node, equals the offline simulator exactly, and the
  recorder (the launcher's own, in its container) records what it records on one host.
- `mgncs impair` shapes a container's link as it shapes a namespace host's: a 256 kbit/s limit and a
  flood on the MGC's container make the delays grow, and the run recovers once they are reverted.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from test_graph_hosts import NODES
from test_graph_impair import _wait_run_json, _window_delays
from test_graph_lockstep import RESTORATION_60S

from analysis.graph_results import load_trajectory, recorded_payloads
from analysis.hybrid import run_scenario
from analysis.scenario import load_scenario
from microgrid_graph.containers import PREFIX, RUN_LABEL, image_digest, source_digest

REPO = Path(__file__).resolve().parents[2]
ENGINE = REPO / "scripts" / "docker-engine.sh"

pytestmark = [pytest.mark.ros, pytest.mark.slow,
              pytest.mark.skipif(os.geteuid() != 0, reason="containers and their networks need root (CI is root)")]


@pytest.fixture(scope="module")
def docker_host():
    """DOCKER_HOST of a running engine: the user's, or a private one started (and stopped) here."""
    before = subprocess.run([str(ENGINE), "host"], capture_output=True, text=True, check=True).stdout.strip()
    env_before = os.environ.get("DOCKER_HOST")
    answered = subprocess.run(["docker", "version"], capture_output=True,
                              env={**os.environ, "DOCKER_HOST": before}).returncode == 0
    res = subprocess.run([str(ENGINE), "start"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    os.environ["DOCKER_HOST"] = res.stdout.strip()
    yield os.environ["DOCKER_HOST"]
    if env_before is None:
        os.environ.pop("DOCKER_HOST", None)
    else:
        os.environ["DOCKER_HOST"] = env_before
    if not answered:
        subprocess.run([str(ENGINE), "stop"], capture_output=True, timeout=120)


def _docker(*args: str) -> str:
    return subprocess.run(["docker", *args], capture_output=True, text=True, check=True).stdout


def _mgncs(*args: str, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "analysis.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def image(docker_host):
    """The node image of these sources. scripts/test.sh may have started this build in the background
    (at the lowest CPU priority, while the tests before this one ran): then this waits for it."""
    first = _mgncs("image", timeout=1800)
    assert first.returncode == 0, first.stdout + first.stderr
    second = _mgncs("image", timeout=300)
    assert second.returncode == 0, second.stderr
    assert "is up to date" in second.stdout and "docker build" not in second.stdout, second.stdout
    tag = second.stdout.strip().splitlines()[-1]
    digest = source_digest(REPO)
    assert tag == f"mgncs/node:{digest}" and image_digest(tag) == digest == image_digest("mgncs/node:latest")
    # built without a registry: the base is a local import (no repository digests), the layers from it
    base = json.loads(_docker("image", "inspect", tag))[0]
    assert base["RepoDigests"] == []
    return tag


def _left(launcher_pid: int) -> list[str]:
    ctr = _docker("ps", "-aq", "--filter", f"label={RUN_LABEL}={launcher_pid}").split()
    net = _docker("network", "ls", "-q", "--filter", f"label={RUN_LABEL}={launcher_pid}").split()
    ns = [n for n in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split()
          if n.startswith(f"{PREFIX}{launcher_pid}-")]
    return ctr + net + ns


def test_lockstep_in_containers_equals_offline(image, ros_env, ros_procs, tmp_path):
    sc = tmp_path / "r60.yaml"
    sc.write_text(yaml.safe_dump(RESTORATION_60S))
    out = tmp_path / "run"
    proc = ros_procs.start("run", [ros_env.python, "-m", "analysis.cli", "run", str(sc), "--out", str(out),
                                   "--containers", "--domain-id", str(ros_env.domain_id), "--no-plot"])
    run = _wait_run_json(out, proc, timeout=120)
    seen: dict[str, str] = {}
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end and len(seen) < len(NODES) and proc.poll() is None:
        for line in _docker("ps", "--filter", f"label={RUN_LABEL}={run['launcher_pid']}",
                            "--format", "{{.Names}} {{.Image}}").splitlines():
            name, img = line.split()
            seen[name] = img
        time.sleep(0.2)
    rc, stdout, log = ros_procs.finish("run", 240)
    assert rc == 0, f"exit status {rc}\n{log}"
    assert "8 containers of mgncs/node:latest (per-node), UDP, unicast discovery" in stdout, stdout
    assert len(seen) == len(NODES) and set(seen.values()) == {"mgncs/node:latest"}, seen
    run = json.loads((out / "run.json").read_text())
    hosts = run["hosts"]
    assert hosts["placement"] == "containers" and hosts["image_digest"] == source_digest(REPO)
    assert len(hosts["hosts"]) == 8 and len(set(hosts["bridge_ports"].values())) == 8
    assert all(n["argv"][:2] == ["docker", "run"] for n in run["nodes"].values())
    assert _left(run["launcher_pid"]) == [], "containers, network or namespace names left"

    off = run_scenario(load_scenario(sc))
    ros = load_trajectory(out)
    for key, ref in (("t_s", off.t_s), ("outputs", off.outputs), ("inputs", off.inputs)):
        assert np.array_equal(ros[key], ref), f"{key} differ from the offline simulator"
    # the recording: complete, as on one host (the same counts as test_graph_hosts asserts)
    rec = recorded_payloads(out / "run.mcap", ["/mgc/measurement", "/mgc/command", "/plant/setpoint", "/sync/step"])
    assert len(rec["/mgc/measurement"]) == 4 * 140 and len(rec["/mgc/command"]) == 3 * 140
    counters = json.loads((out / "summary.json").read_text())["ros"]["plant"]["counters"]
    assert len(rec["/plant/setpoint"]) == counters["commands_applied"] + counters["stale_commands"]
    assert len(rec["/sync/step"]) == 141


def test_rate_limit_and_flood_on_a_container_link(image, ros_env, ros_procs, tmp_path):
    start_s, for_s, end_s = 15.0, 8.0, 40.0
    sc = tmp_path / "r40.yaml"
    sc.write_text(yaml.safe_dump({**RESTORATION_60S, "name": "restoration_40s", "duration_s": end_s}))
    out = tmp_path / "run"
    proc = ros_procs.start("run", [ros_env.python, "-m", "analysis.cli", "run", str(sc), "--out", str(out),
                                   "--containers", "--clock", "realtime", "--rate", "1", "--no-plot",
                                   "--domain-id", str(ros_env.domain_id)])
    run = _wait_run_json(out, proc, timeout=120)
    host = run["hosts"]["nodes"]["mgc"]
    r = _mgncs("impair", "--run", str(out), "--host", host, "--rate", "256kbit", "--queue", "1", "--flood", "0.25",
               "--at", str(start_s), "--for", str(for_s), timeout=120)
    assert r.returncode == 0, r.stderr
    rc, stdout, log = ros_procs.finish("run", 180)
    assert rc == 0, f"exit status {rc}\n{log}"
    run = json.loads((out / "run.json").read_text())
    port = run["hosts"]["bridge_ports"][host]
    recs = [json.loads(line) for line in (out / "impairments.jsonl").read_text().splitlines()]
    start = next(x for x in recs if x["event"] == "start")
    stop = next(x for x in recs if x["event"] == "stop")
    assert abs(start["sim_s"] - start_s) < 0.5 and stop["revert_errors"] == []
    # both directions shaped: the container's eth0 and its veth peer on the engine's bridge dropped packets
    assert stop["counters"]["tbf eth0"]["drops"] > 0 and stop["counters"][f"tbf {port}"]["drops"] > 0
    a, b = start["sim_s"], stop["sim_s"]
    before, during, after = _window_delays(out, 3.0, a), _window_delays(out, a, b), _window_delays(out, b + 6.0, end_s)
    assert before.size >= 20 and np.percentile(before, 99) < 0.31 + 0.15, before
    assert during.size == 0 or during.max() > 1.0 or during.size < 0.5 * 3 * (b - a) / 0.43, during
    assert after.size >= 20 and np.percentile(after, 99) < 0.31 + 0.15, after
    summ = json.loads((out / "summary.json").read_text())["ros"]["impairments"][0]
    assert summ["host"] == host and summ["verdict_after"]["verdict"] == "stable"
    assert _left(run["launcher_pid"]) == []
