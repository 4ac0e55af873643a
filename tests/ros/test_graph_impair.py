"""Network-layer impairments (`mgncs impair`) of a realtime run across hosts: a 256 kbit/s limit on the
MGC host's link (a tbf queue of 1 s) and a flood of 0.25 Mbit/s each way, from t = 20 s (the
restoration of load 671) for 10 s. Measured from the recording (/plant/applied): the achieved delay
grows from the emulated 0.31 s to seconds (DDS repairing the packets the full queue drops), the
verdict of the impaired window (analysis.verdict's growth rule, from the impairment's start to its
stop) is unstable, and once the impairment is reverted the delays return
to the emulated ones and the run settles. The same run without impairment, beside it, stays stable.
Also: bad options are refused with one line naming the option, and every impairment is reverted
(its start and stop on /run/events, in impairments.jsonl and in the summary)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from test_graph_lockstep import RESTORATION_60S

from analysis.graph_results import load_trajectory, recorded_messages
from analysis.verdict import growth_verdict
from microgrid_graph.impair import ImpairError, build_spec, parse_rate

ROOT = pytest.mark.skipif(os.geteuid() != 0, reason="network namespaces need root (CI and dev machines are)")

START_S, FOR_S = 20.0, 10.0         # the flood starts with the restoration of load 671 at t = 20 s
END_S = 50.0
SCENARIO = {**RESTORATION_60S, "name": "restoration_50s", "duration_s": END_S}
EMULATED_S = 0.31                   # the scenario's downlink delay (normal, std 0.031 s)


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "analysis.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def _wait_run_json(out, proc, timeout: float = 30.0) -> dict:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        assert proc.poll() is None, "the run ended early"
        try:
            run = json.loads((out / "run.json").read_text())
            if run.get("hosts") and run.get("nodes"):
                return run
        except (OSError, ValueError):
            pass
        time.sleep(0.1)
    pytest.fail("no run.json")


def _window_delays(out, a: float, b: float) -> np.ndarray:
    """Achieved sample-to-application delays of the commands sampled in [a, b), from the recording."""
    rec = recorded_messages(out / "run.mcap", ["/plant/applied"])["/plant/applied"]
    return np.array([m.applied_time_s - m.sampled_time_s for m in rec if a <= m.sampled_time_s < b and not m.stale])


def _f_v(out):
    tr = load_trajectory(out)
    n = tr["output_names"]
    return tr["t_s"], tr["outputs"][:, n.index("f_pcc")], tr["outputs"][:, n.index("v_pcc")]


def test_rates_and_bad_values(tmp_path):
    assert parse_rate("256kbit") == 256e3 and parse_rate("2mbit") == 2e6 and parse_rate("1e4bit") == 1e4
    assert parse_rate("32kbps") == 256e3        # tc: bps is bytes per second
    for bad in ("12furlongs", "", "-3kbit", "1bit"):
        with pytest.raises(ImpairError, match=f"--rate {bad}:"):
            parse_rate(bad)
    with pytest.raises(ImpairError, match="--run .*: no such run"):
        build_spec(tmp_path, "h1", loss=0.1)
    (tmp_path / "run.json").write_text(json.dumps({"launcher_pid": os.getpid(), "hosts": None, "domain_id": 1}))
    with pytest.raises(ImpairError, match="the run is on one host"):
        build_spec(tmp_path, "h1", loss=0.1)
    (tmp_path / "run.json").write_text(json.dumps({"launcher_pid": os.getpid(), "exit_code": 0}))
    with pytest.raises(ImpairError, match="the run is not running"):
        build_spec(tmp_path, "h1", loss=0.1)
    for kw, text in (({"loss": -0.1}, "--loss -0.1"), ({"loss": float("nan")}, "--loss nan"),
                     ({"flood_mbit": 0.0}, "--flood 0"), ({"for_s": 0.0, "partition": True}, "--for 0"),
                     ({"at_s": -1.0, "partition": True}, "--at -1"), ({}, "nothing to do")):
        with pytest.raises(ImpairError, match=text):
            build_spec(tmp_path, "h1", **kw)


def test_the_flood_runs_only_inside_a_run_namespace():
    r = subprocess.run([sys.executable, "-m", "microgrid_graph.impair", "flood", "--to", "10.213.0.1", "--mbit", "1",
                        "--for", "1", "--subnet", "10.213.0.0/24", "--launcher", str(os.getpid()), "--ns",
                        "mgncs-1-h1"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "refused" in r.stderr and "datagrams" not in r.stdout


@ROOT
@pytest.mark.ros
@pytest.mark.slow
def test_flood_through_256kbit_on_the_mgc_host(ros_env, ros_procs, tmp_path):
    sc = tmp_path / "r50.yaml"
    sc.write_text(yaml.safe_dump(SCENARIO))
    runs = {"impaired": tmp_path / "impaired", "plain": tmp_path / "plain"}
    common = ["--hosts", "per-node", "--clock", "realtime", "--rate", "1", "--no-plot"]
    # the plain run in a domain the launcher picks (and locks), the impaired one in the test's
    ros_procs.start("plain", [ros_env.python, "-m", "analysis.cli", "run", str(sc), "--out", str(runs["plain"]),
                              *common])
    proc = ros_procs.start("impaired", [ros_env.python, "-m", "analysis.cli", "run", str(sc), "--out",
                                        str(runs["impaired"]), "--domain-id", str(ros_env.domain_id), *common])
    run = _wait_run_json(runs["impaired"], proc)
    host = run["hosts"]["nodes"]["mgc"]
    out = runs["impaired"]

    # bad values: one line naming the option and the value, exit 2, nothing applied
    for args, text in ((["--rate", "12furlongs"], "--rate 12furlongs"), (["--loss", "1.5"], "--loss 1.5"),
                       (["--host", "attic", "--loss", "0.1"], "--host attic: unknown host"),
                       (["--flood", "1e6"], "--flood 1e+06"), (["--for", "-1", "--partition"], "--for -1")):
        argv = ["impair", "--run", str(out), *(["--host", host] if "--host" not in args else []), *args]
        r = _cli(*argv)
        assert r.returncode == 2 and text in r.stderr and len(r.stderr.strip().splitlines()) == 1, (argv, r.stderr)
    r = _cli("impair", "--run", str(tmp_path / "nothing"), "--host", host, "--loss", "0.1")
    assert r.returncode == 2 and "no such run" in r.stderr, r.stderr

    r = _cli("impair", "--run", str(out), "--host", host, "--rate", "256kbit", "--queue", "1", "--flood", "0.25",
             "--at", str(START_S),
             "--for", str(FOR_S))
    assert r.returncode == 0, r.stderr
    assert f"impairment #1 on host {host}" in r.stdout and "mgc" in r.stdout, r.stdout

    for name in runs:
        rc, stdout, log = ros_procs.finish(name, 150)
        assert rc == 0, f"{name}: exit status {rc}\n{log}"

    # the log: start at t = 20 s, stop 8 wall s later (x1: about t = 28 s), reverted
    recs = [json.loads(line) for line in (out / "impairments.jsonl").read_text().splitlines()]
    start = next(x for x in recs if x["event"] == "start")
    stop = next(x for x in recs if x["event"] == "stop")
    assert abs(start["sim_s"] - START_S) < 0.5 and stop["reason"] == f"--for {FOR_S:g} s elapsed"
    a, b = start["sim_s"], stop["sim_s"]
    assert FOR_S - 0.5 < b - a < FOR_S + 2.0 and stop["revert_errors"] == []
    tbf = stop["counters"]
    assert tbf["tbf eth0"]["drops"] > 0 and tbf[f"tbf v{sorted(run['hosts']['hosts']).index(host)}"]["drops"] > 0
    events = recorded_messages(out / "run.mcap", ["/run/events"])["/run/events"]
    imp = [(e.name, e.time_s) for e in events if e.kind == "impairment"]
    assert [n for n, _ in imp] == ["start", "stop"] and abs(imp[0][1] - a) < 1e-6 and abs(imp[1][1] - b) < 1e-6

    # the achieved delay, from the recording: the emulated one before, seconds in the window, back after
    before = _window_delays(out, 5.0, a)
    during = _window_delays(out, a, b)
    after = _window_delays(out, b + 6.0, END_S)
    assert before.size >= 30 and np.percentile(before, 99) < EMULATED_S + 0.15, before
    lost = 1.0 - during.size / (3 * round((b - a) / 0.43))
    assert during.size == 0 or np.percentile(during, 50) > EMULATED_S + 0.5 or lost > 0.5, (during, lost)
    assert during.size and during.max() > 1.0, during   # a queue of seconds, not milliseconds
    assert after.size >= 30 and np.percentile(after, 99) < EMULATED_S + 0.15, after

    # the verdicts (analysis.verdict): the impaired window unstable, what follows it stable
    # The window is unstable, or its loop is open: in one CI dry run of seven the deviation of the load pick-up
    # decayed (sigma -0.119 1/s) under the governors' droop alone while 58 % of the commands never arrived and the
    # rest came 9 s late; the growth rule then calls the window stable although no control reached the plant.
    t, f, v = _f_v(out)
    m = t < b
    summ = json.loads((out / "summary.json").read_text())["ros"]["impairments"][0]
    window_open = summ["impaired"]["command_loss"] > 0.5 and np.percentile(during, 50) > 10 * EMULATED_S
    assert not growth_verdict(t[m], f[m], v[m], a)["stable"] or window_open, summ
    assert growth_verdict(t, f, v, b)["stable"]
    assert summ["verdict_in_window"]["verdict"] == "unstable" or window_open
    assert summ["verdict_after"]["verdict"] == "stable"
    assert summ["impaired"]["achieved_delay_s"].get("max", 0) > 1.0

    # the same run without impairment: stable in the same window and as a whole, delays as emulated
    plain = runs["plain"]
    t, f, v = _f_v(plain)
    m = t < b
    assert growth_verdict(t[m], f[m], v[m], a)["stable"]
    assert json.loads((plain / "summary.json").read_text())["verdict"] == "stable"
    d = _window_delays(plain, 5.0, END_S)
    assert d.size >= 100 and np.percentile(d, 99) < EMULATED_S + 0.15

    # nothing left: no keeper, no flood, no namespace
    left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert f"mgncs-{run['launcher_pid']}-" not in left


@ROOT
@pytest.mark.ros
@pytest.mark.slow
def test_a_crashed_launcher_leaves_no_impairment(ros_env, ros_procs, tmp_path):
    """SIGKILL the launcher during an impairment without --for: the keeper sees it gone, stops the floods,
    reverts and logs the stop; the next launcher's stale clean-up removes the namespaces."""
    from microgrid_graph.hosts import remove_stale

    sc = tmp_path / "r30.yaml"
    sc.write_text(yaml.safe_dump({**RESTORATION_60S, "name": "restoration_30s", "duration_s": 30}))
    out = tmp_path / "run"
    proc = ros_procs.start("run", [ros_env.python, "-m", "analysis.cli", "run", str(sc), "--out", str(out), "--hosts",
                                   "per-node", "--clock", "realtime", "--no-plot", "--no-record", "--domain-id",
                                   str(ros_env.domain_id)])
    run = _wait_run_json(out, proc)
    host = run["hosts"]["nodes"]["mgc"]
    r = _cli("impair", "--run", str(out), "--host", host, "--rate", "256kbit", "--flood", "0.5")
    assert r.returncode == 0 and "until the run ends" in r.stdout, r.stderr
    ns = run["hosts"]["namespaces"][host]
    qd = subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "show", "dev", "eth0"], capture_output=True,
                        text=True).stdout
    assert "tbf" in qd and "256Kbit" in qd, qd
    proc.kill()
    proc.wait(10)
    t_end, stop = time.monotonic() + 10, None
    while time.monotonic() < t_end and stop is None:
        recs = [json.loads(x) for x in (out / "impairments.jsonl").read_text().splitlines()]
        stop = next((x for x in recs if x["event"] == "stop"), None)
        time.sleep(0.1)
    assert stop is not None and stop["reason"] == "the launcher has gone" and stop["revert_errors"] == [], stop
    assert "tbf" not in subprocess.run(["ip", "netns", "exec", ns, "tc", "qdisc", "show", "dev", "eth0"],
                                       capture_output=True, text=True).stdout
    # the keeper exits once it has logged the stop (rclpy's shutdown takes a moment); the floods before it
    for pattern in (f"microgrid_graph.impair flood .*--launcher {proc.pid} ", f"microgrid_graph.impair keep {out}"):
        t_end = time.monotonic() + 10
        while subprocess.run(["pgrep", "-f", pattern], capture_output=True).stdout and time.monotonic() < t_end:
            time.sleep(0.1)
        assert not subprocess.run(["pgrep", "-f", pattern], capture_output=True).stdout, f"still running: {pattern}"
    removed = remove_stale(log=lambda _: None)
    assert ns in removed and not [x for x in removed if x.startswith(f"mgncs-{os.getpid()}-")]
