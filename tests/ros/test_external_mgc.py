"""An external MGC (examples/external_mgc: plain rclpy, only the message package) takes the place of
ours through ``mgncs run --external mgc``: in lockstep its trajectory is the offline simulator's with
the same PI gains, bit for bit; in realtime the run completes with the summary's delay statistics and
verdict; when it stops answering, the run ends within the round timeout naming it and the step, with
the recording complete up to there."""

from __future__ import annotations

import json
import subprocess
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from analysis.graph_results import load_trajectory
from analysis.hybrid import run_scenario
from analysis.scenario import load_scenario
from analysis.verdict import run_metrics

pytestmark = [pytest.mark.ros, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "examples" / "external_mgc" / "external_mgc.py"
# The device's own tuning, deliberately not the case's (kp_f 2.0, ki_f 0.22, kp_v 2.0, ki_v 0.5): given
# to the example as parameters and to the offline simulator through the scenario's mgc.pi.
GAINS = {"kp_f": 1.25, "ki_f": 0.35, "kp_v": 1.5, "ki_v": 0.3}

# restoration (h = 0.43 s, tau ~ N(0.31, 0.031) s on the downlink), shortened: 671 picked up at 5 s
SCENARIO = {
    "name": "restoration_ext", "description": "restoration, 20 s, an external MGC's tuning", "duration_s": 20,
    "seed": 7, "mgc": {"pi": GAINS},
    "cyber": {"h_s": 0.43, "up": {"delay_s": 0.0},
              "down": {"delay_kind": "normal", "delay_s": 0.31, "delay_std_s": 0.031}, "reorder": "drop_stale"},
    "events": [{"at_s": 5, "event": "restore_671"}],
}


def _scenario(tmp_path: Path, **changes) -> Path:
    data = {**SCENARIO, **changes}
    p = tmp_path / f"{data['name']}.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def run_with_external(ros_env, ros_procs, sc: Path, out: Path, *extra: str, example_params=(),
                      timeout_s: float = 120.0) -> tuple[int | None, str, str, float]:
    """mgncs run SC --external mgc, the example started once the run's contract.json is there.
    (exit status, launcher output, example output, launcher wall s)."""
    argv = [ros_env.python, "-m", "analysis.cli", "run", str(sc), "--out", str(out), "--domain-id",
            str(ros_env.domain_id), "--no-plot", "--external", "mgc", "--join-timeout-s", "60", *extra]
    t0 = time.monotonic()
    run = ros_procs.start("run", argv)
    contract = out / "contract.json"
    while not contract.exists():
        assert run.poll() is None, f"mgncs run ended before writing contract.json\n{ros_procs.output('run')}"
        assert time.monotonic() - t0 < 60, "no contract.json after 60 s"
        time.sleep(0.1)
    params = [f"contract:={contract}", *(f"{k}:={v!r}" for k, v in GAINS.items()), *example_params]
    ex = ros_procs.start("example", [ros_env.python, str(EXAMPLE), "--ros-args",
                                     *[a for p in params for a in ("-p", p)]])
    try:
        rc = run.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        rc = None
    wall = time.monotonic() - t0
    try:
        ex.wait(timeout=15)
    except subprocess.TimeoutExpired:
        pass
    log = "\n".join(ros_procs.output("run"))
    ex_log = "\n".join(ros_procs.output("example"))
    ros_procs.stop("run")
    ros_procs.stop("example")
    return rc, log, ex_log, wall


def test_external_mgc_lockstep_equals_offline_with_its_gains(ros_env, ros_procs, tmp_path):
    sc = _scenario(tmp_path)
    out = tmp_path / "run"
    rc, log, ex_log, wall = run_with_external(ros_env, ros_procs, sc, out)
    assert rc == 0, f"exit status {rc}\n{log}\n--- example\n{ex_log}"
    assert "waiting for external participant(s) mgc (contract 1.0)" in log
    assert f"-p contract:={out / 'contract.json'}" in log and f"ROS_DOMAIN_ID={ros_env.domain_id}" in log
    run_json = json.loads((out / "run.json").read_text())
    assert run_json["external"] == ["mgc"] and run_json["contract"] == "1.0" and "mgc" not in run_json["nodes"]

    off = run_scenario(load_scenario(sc))
    ros = load_trajectory(out)
    assert np.array_equal(ros["t_s"], off.t_s), "different integration times"
    assert np.array_equal(ros["outputs"], off.outputs), \
        f"outputs differ: max {np.abs(ros['outputs'] - off.outputs).max():.3g}"
    assert np.array_equal(ros["inputs"], off.inputs), \
        f"inputs differ: max {np.abs(ros['inputs'] - off.inputs).max():.3g}"
    # the gains matter: with the case's tuning the offline trajectory is another one
    case_tuned = run_scenario(replace(load_scenario(sc), mgc_pi=None))
    assert not np.array_equal(case_tuned.inputs, off.inputs)

    summary = json.loads((out / "summary.json").read_text())
    samples = summary["ros"]["plant"]["counters"]["samples"]
    assert samples == 47 and summary["ros"]["status"] == "completed" and summary["verdict"] == "stable"
    assert f"{samples} steps answered, 0 messages rejected" in ex_log
    print(f"external MGC, lockstep: == offline bit for bit over {off.t_s.size} integration steps; {samples} steps; "
          f"launcher {wall:.1f} s")


def test_external_mgc_realtime_completes_with_delay_statistics(ros_env, ros_procs, tmp_path):
    # 8 s, 671 picked up at 2 s: the verdict's 10 s window then sees the pick-up and its decay
    sc = _scenario(tmp_path, name="restoration_ext_rt", duration_s=8, events=[{"at_s": 2, "event": "restore_671"}])
    out = tmp_path / "rt"
    rc, log, ex_log, wall = run_with_external(ros_env, ros_procs, sc, out, "--clock", "realtime", "--rate", "1")
    assert rc == 0, f"exit status {rc}\n{log}\n--- example\n{ex_log}"
    s = json.loads((out / "summary.json").read_text())
    r = s["ros"]
    assert r["clock"] == "realtime" and r["status"] == "completed"
    # the verdict of the offline simulator for this scenario (sigma = -0.49 1/s: far from the boundary, so the
    # realtime graph's extra milliseconds of delay do not change it)
    assert s["verdict"] == run_metrics(run_scenario(load_scenario(sc)))["verdict"] == "stable", s["verdict_detail"]
    n = r["plant"]["counters"]["samples"]
    assert n == 19
    tau, excess = r["achieved_tau_s"], r["excess_delay_s"]
    # every command of every sample reached the plant and took effect (3 generators)
    assert tau["count"] == excess["count"] >= 3 * (n - 2), (tau, n)
    # achieved = configured + excess, excess >= 0 (never before its time); how large it gets depends on the
    # load of the host (the example neither polls nor asks for SCHED_FIFO), so it is reported, not bounded
    assert r["configured_tau_s"]["count"] == tau["count"]
    assert 0.0 <= excess["min"] <= excess["p50"] <= excess["p99"] <= excess["max"] < 1.0, excess
    assert tau["p50"] == pytest.approx(r["configured_tau_s"]["p50"], abs=excess["max"] + 1e-9)
    print(f"external MGC, realtime x1: {n} samples, {tau['count']} setpoints, achieved tau p50 "
          f"{tau['p50'] * 1e3:.1f} ms, excess p50 {excess['p50'] * 1e3:.2f} ms p99 {excess['p99'] * 1e3:.2f} ms, "
          f"verdict {s['verdict']}; launcher {wall:.1f} s")


def test_external_mgc_that_stops_answering_ends_the_run_naming_it(ros_env, ros_procs, tmp_path):
    from microgrid_graph import mcap_reader

    sc = _scenario(tmp_path)
    out = tmp_path / "stop"
    stop_after, round_timeout_s = 8, 2.0
    t0 = time.monotonic()
    rc, log, ex_log, wall = run_with_external(ros_env, ros_procs, sc, out, "--round-timeout-s", str(round_timeout_s),
                                              example_params=[f"stop_after_steps:={stop_after}"])
    assert rc == 1, f"exit status {rc}\n{log}"
    msg = json.loads((out / "run.json").read_text())["message"]
    assert f"external participant(s) mgc stopped answering at step {stop_after}" in msg, msg
    assert "no DONE from ['mgc'" in msg
    # the plant gave up after the round timeout (measured below from the recording's receive times)
    plant = json.loads((out / "nodes" / "plant.json").read_text())
    assert plant["status"].startswith(f"aborted: step {stop_after} stalled for 2 s")
    # the recording is complete up to there: the file is closed (indexed, readable without repair) and holds
    # every step announced, every DONE the MGC gave and its commands, and the trajectory the plant saved
    info = mcap_reader.bag_info(out / "run.mcap")
    assert info["message_count"] > 0
    steps = [m.msg for m in mcap_reader.iter_decoded(out / "run.mcap", ["/sync/step"])]
    dones = [m.msg for m in mcap_reader.iter_decoded(out / "run.mcap", ["/sync/done"])]
    cmds = [m.msg for m in mcap_reader.iter_decoded(out / "run.mcap", ["/mgc/command"])]
    assert sorted(int(m.step_index) for m in steps if m.kind == 1) == list(range(stop_after + 1))
    assert any(m.kind == 3 for m in steps), "no END recorded"
    assert sorted(int(m.step_index) for m in dones if m.participant == "mgc" and m.kind == 2) == list(range(stop_after))
    assert sorted((int(c.sample_index), c.target) for c in cmds) == [(k, g) for k in range(stop_after)
                                                                     for g in ("G1", "G2", "G3")]
    saved_t = np.load(out / "plant_trajectory.npz")["t_s"]
    states = list(mcap_reader.iter_decoded(out / "run.mcap", ["/plant/state"]))
    rec_t = np.concatenate([np.asarray(m.msg.t_s) for m in states])
    assert np.array_equal(rec_t, saved_t), "the recorded plant rows differ from the saved trajectory"
    assert saved_t[-1] == pytest.approx(0.43 * stop_after)
    # the run ended one round timeout after the MGC's last answer (recorder receive times)
    last_done = max(m.log_time_ns for m in mcap_reader.iter_raw(out / "run.mcap", ["/sync/done"])
                    if m.log_time_ns <= min(s.log_time_ns for s in mcap_reader.iter_decoded(
                        out / "run.mcap", ["/sync/step"]) if s.msg.kind == 3))
    end_ns = min(s.log_time_ns for s in mcap_reader.iter_decoded(out / "run.mcap", ["/sync/step"]) if s.msg.kind == 3)
    gap_s = (end_ns - last_done) * 1e-9
    assert round_timeout_s <= gap_s + 0.05 and gap_s < round_timeout_s + 2.0, gap_s
    print(f"external MGC silent after {stop_after} steps: END {gap_s:.2f} s after the last answer (round timeout "
          f"{round_timeout_s:g} s), launcher {time.monotonic() - t0:.1f} s: {msg}")


def test_realtime_external_mgc_that_stops_answering_ends_the_run(ros_env, ros_procs, tmp_path):
    """Realtime: nothing waits for a DONE, so the plant watches the external participants' answers and
    ends the run once one has not answered a step announced a round timeout ago."""
    sc = _scenario(tmp_path, name="restoration_ext_rt_stop")
    out = tmp_path / "rt_stop"
    stop_after, round_timeout_s = 5, 2.0
    rc, log, ex_log, wall = run_with_external(ros_env, ros_procs, sc, out, "--clock", "realtime", "--rate", "1",
                                              "--round-timeout-s", str(round_timeout_s),
                                              example_params=[f"stop_after_steps:={stop_after}"])
    assert rc == 1, f"exit status {rc}\n{log}"
    msg = json.loads((out / "run.json").read_text())["message"]
    assert f"external participant(s) mgc stopped answering at step {stop_after}" in msg, msg
    plant = json.loads((out / "nodes" / "plant.json").read_text())
    assert plant["status"].startswith(f"aborted: step {stop_after} stalled for 2 s: no DONE from ['mgc']")
    # it ended one round timeout (plus the 0.2 s watch period and a step) after the unanswered sample was
    # published, which the realtime plant does up to its lead (2.5 integration steps) before the instant
    t_unanswered = 0.43 * stop_after
    lead_s = 2.5 * json.loads((out / "run_config.json").read_text())["scenario"]["dt_s"]
    assert t_unanswered - lead_s + round_timeout_s <= plant["simulated_s"] <= t_unanswered + round_timeout_s + 0.8
    from microgrid_graph import mcap_reader

    assert mcap_reader.bag_info(out / "run.mcap")["message_count"] > 0  # closed and readable
    print(f"realtime, external MGC silent after {stop_after} steps: the run ended at t = {plant['simulated_s']:.2f} s "
          f"(unanswered sample at {t_unanswered:.2f} s, round timeout {round_timeout_s:g} s): {msg}")
