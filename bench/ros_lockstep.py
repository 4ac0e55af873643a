"""Benchmark: the graph's cost per lockstep round against the offline simulator of the same scenario,
measured in the same run.

The 900 s restoration scenario runs through the ROS graph in lockstep, every node in its own OS process
(plant, MGC, three LCs, PCC reporter, cyber link, and the recorder unless --no-record), with message
authentication on (the default of ``mgncs run``; --no-auth turns it off). The in-run baseline is the
offline hybrid simulator (``analysis.hybrid.run_scenario``) on the same scenario: both wall times, the
rounds, ms per round and the ratio graph / offline (target of issue 9: <= 1.5). Both trajectories must
be equal (bit for bit).

The floor: the round trip of a small message (a SyncStep, same QoS as the protocol topics, the graph's
lean executor turn) between two processes, measured in the same run, halved = one hop, times the number
of sequential hops of a lockstep round (HOPS_PER_ROUND). That much of a round is transport, whatever the
nodes do.

    python bench/ros_lockstep.py [--scenario restoration] [--plant balanced|three_phase] [--no-record] [--no-auth]
                                 [--keep DIR] [--pings 2000]

--plant three_phase runs the unbalanced three-phase plant (issue 12) in the graph and in the offline baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# The sequential hops of one lockstep round (docs/ros_graph.md): plant -> reporters (/plant/sample,
# /sync/step), reporters -> cyber link (/field/measurement), cyber link -> MGC (/mgc/measurement),
# MGC -> cyber link (/mgc/command), cyber link -> LCs (/field/<G>/command), LCs -> plant (/plant/setpoint,
# /sync/done). /mgc/round (MGC -> LCs) runs in parallel with the two command hops.
HOPS_PER_ROUND = 6
PING_TOPIC, PONG_TOPIC = "/bench/ping", "/bench/pong"


# ------------------------------------------------------------------------------------------------
# floor: DDS round trip between two processes
# ------------------------------------------------------------------------------------------------


def _ping_node(role: str, n: int) -> int:
    """One side of the ping-pong (a child process): 'echo' returns every ping; 'ping' sends n pings one
    at a time and prints the round trips (JSON) on stdout."""
    import rclpy
    from rclpy.serialization import serialize_message

    from microgrid_graph.executor import lean_spin_once
    from microgrid_graph.qos import protocol_qos
    from microgrid_interfaces.msg import SyncStep

    rclpy.init()
    node = rclpy.create_node(f"bench_{role}")
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor()
    ex.add_node(node)
    q = protocol_qos()
    out_topic, in_topic = (PING_TOPIC, PONG_TOPIC) if role == "ping" else (PONG_TOPIC, PING_TOPIC)
    pub = node.create_publisher(SyncStep, out_topic, q)
    got: list[bytes] = []
    node.create_subscription(SyncStep, in_topic, got.append, q, raw=True)
    t_end = time.monotonic() + 30
    while (pub.get_subscription_count() < 1 or node.count_publishers(in_topic) < 1) and time.monotonic() < t_end:
        lean_spin_once(node, ex, 0.05)
    if role == "echo":
        from rclpy.executors import ExternalShutdownException

        t_last = time.monotonic()
        try:
            while time.monotonic() - t_last < 5:
                if lean_spin_once(node, ex, 0.5):
                    t_last = time.monotonic()
                for d in got:
                    pub.publish(d)
                got.clear()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass  # terminated by the pinging side
        return 0
    msg = serialize_message(SyncStep(step_index=1, time_s=0.0, participant="plant", kind=SyncStep.STEP))
    rtt = []
    for i in range(n + 50):  # the first 50: warm-up
        got.clear()
        t0 = time.perf_counter()
        pub.publish(msg)
        while not got:
            lean_spin_once(node, ex, 1.0)
        if i >= 50:
            rtt.append(time.perf_counter() - t0)
    print(json.dumps(rtt))
    return 0


def measure_floor(n: int) -> dict:
    """Round trips of n pings between two processes on a domain of their own."""
    from microgrid_graph import domain as domains

    d = domains.acquire_domain_id("bench/ros_lockstep.py ping")
    try:
        env = dict(os.environ, ROS_DOMAIN_ID=str(d), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
        env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        me = [sys.executable, str(Path(__file__).resolve())]
        echo = subprocess.Popen([*me, "--ping-role", "echo"], env=env, stdout=subprocess.DEVNULL)
        try:
            out = subprocess.run([*me, "--ping-role", "ping", "--pings", str(n)], env=env, check=True,
                                 capture_output=True, text=True, timeout=120).stdout
        finally:
            echo.terminate()
            echo.wait(10)
    finally:
        domains.release_domain_id(d)
    rtt = np.asarray(json.loads(out.strip().splitlines()[-1]))
    return {"n": rtt.size, "rtt_p50_s": float(np.median(rtt)), "rtt_p90_s": float(np.percentile(rtt, 90)),
            "hop_s": float(np.median(rtt)) / 2}


# ------------------------------------------------------------------------------------------------
# graph and offline runs
# ------------------------------------------------------------------------------------------------


def run_graph(sc, out: Path, *, record: bool = True, auth: bool = True) -> dict:
    """One lockstep run of the graph; the plant's summary with the launcher's total time added."""
    from analysis.graph_results import resolve_run_config
    from microgrid_graph.launcher import GraphRun

    t0 = time.perf_counter()
    outcome = GraphRun(resolve_run_config(sc), sc.raw, out, record=record, auth=auth, log=lambda m: None).run()
    launcher_s = time.perf_counter() - t0
    if outcome.exit_code:
        raise RuntimeError(f"graph run failed: {outcome.message} (see {out})")
    plant = json.loads((out / "nodes" / "plant.json").read_text())
    plant["launcher_s"] = launcher_s
    # CPU of every node process during the run (all its threads; the recorder writes no summary)
    plant["node_cpu_s"] = {f.stem: json.loads(f.read_text()).get("cpu_run_s") or 0.0
                           for f in sorted((out / "nodes").glob("*.json"))}
    return plant


def run_offline(sc):
    from analysis.hybrid import run_scenario

    t0 = time.perf_counter()
    off = run_scenario(sc)
    return off, time.perf_counter() - t0


def max_error(out: Path, off) -> float:
    from analysis.graph_results import load_trajectory

    ros = load_trajectory(out)
    if ros["t_s"].shape != off.t_s.shape or not np.array_equal(ros["t_s"], off.t_s):
        return float("nan")
    return float(np.max(np.abs(ros["outputs"] - off.outputs)))


def load() -> str:
    return "load {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="restoration")
    ap.add_argument("--plant", choices=("balanced", "three_phase"), default=None,
                    help="plant model (default: the scenario's)")
    ap.add_argument("--no-record", action="store_true", help="run without the recorder process")
    ap.add_argument("--no-auth", action="store_true", help="message authentication off")
    ap.add_argument("--keep", default=None, help="keep the run directory here")
    ap.add_argument("--pings", type=int, default=2000, help="round trips of the floor measurement (0: skip)")
    ap.add_argument("--ping-role", choices=("ping", "echo"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.ping_role:
        return _ping_node(args.ping_role, args.pings)
    os.environ.setdefault("MPLBACKEND", "Agg")
    from analysis.scenario import load_scenario

    sc = load_scenario(args.scenario)
    if args.plant:
        from dataclasses import replace

        sc = replace(sc, plant_model=args.plant, raw={**sc.raw, "plant_model": args.plant})
    out = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="mgncs-bench-ros-"))
    record, auth = not args.no_record, not args.no_auth
    try:
        print(f"[ros_lockstep] {sc.name} ({sc.plant_model} plant): {sc.duration_s:g} s, h = {sc.phases[0].h_s} s, "
              f"{'with' if record else 'no'} recorder, authentication {'on' if auth else 'OFF'}; {os.cpu_count()} "
              f"CPUs, {load()} before the run", flush=True)
        try:
            plant = run_graph(sc, out, record=record, auth=auth)
        except RuntimeError as exc:
            print(f"[ros_lockstep] FAILED: {exc}")
            return 1
        load_graph = load()
        off, offline_s = run_offline(sc)
        load_off = load()
        floor = measure_floor(args.pings) if args.pings > 0 else None
        load_floor = load()
        err = max_error(out, off)

        rounds = plant["counters"]["samples"]
        lat = plant.get("round_latency_s", {}).get("to_complete", {})
        run_s = plant["wall_s"]
        g_ms, o_ms = 1e3 * run_s / rounds, 1e3 * offline_s / rounds
        ratio = run_s / offline_s
        print(f"[ros_lockstep] graph:   {run_s:6.1f} s plant wall for {rounds} rounds = {g_ms:5.2f} ms/round "
              f"({sc.duration_s / run_s:.1f}x real time; launcher {plant['launcher_s']:.1f} s incl. start-up and "
              f"summary) [{load_graph} after]")
        print(f"[ros_lockstep]   network part of a round (sample out -> round complete) p50 "
              f"{lat.get('p50', float('nan')) * 1e3:.2f} ms, p90 {lat.get('p90', float('nan')) * 1e3:.2f} ms; "
              f"{plant['round_wait_s']:.1f} s of the run waiting for rounds, {run_s - plant['round_wait_s']:.1f} s "
              "integrating and publishing")
        cpu = plant["node_cpu_s"]
        print(f"[ros_lockstep]   CPU of the node processes: {1e3 * sum(cpu.values()) / rounds:.2f} ms/round in all "
              f"(on {os.cpu_count()} CPUs; recorder not counted): "
              + ", ".join(f"{n} {1e3 * c / rounds:.2f}" for n, c in cpu.items()))
        print(f"[ros_lockstep] offline: {offline_s:6.1f} s for the same {rounds} rounds = {o_ms:5.2f} ms/round "
              f"[{load_off} after]")
        print(f"[ros_lockstep] graph / offline = {ratio:.2f} (target <= 1.5: {'met' if ratio <= 1.5 else 'MISSED'}); "
              f"graph - offline = {g_ms - o_ms:.2f} ms/round")
        if floor is not None:
            hop_ms = 1e3 * floor["hop_s"]
            print(f"[ros_lockstep] floor: DDS round trip between two processes (SyncStep, protocol QoS, lean "
                  f"executor) p50 {1e3 * floor['rtt_p50_s']:.3f} ms, p90 {1e3 * floor['rtt_p90_s']:.3f} ms over "
                  f"{floor['n']} pings -> one hop {hop_ms:.3f} ms x {HOPS_PER_ROUND} sequential hops = "
                  f"{HOPS_PER_ROUND * hop_ms:.2f} ms/round of transport ({HOPS_PER_ROUND * hop_ms / g_ms:.0%} of the "
                  f"graph's round; offline + floor = {(o_ms + HOPS_PER_ROUND * hop_ms) / o_ms:.2f}x offline) "
                  f"[{load_floor} after]")
        cpu_ms = 1e3 * sum(cpu.values()) / rounds
        print(f"[ros_lockstep] CPU bound: the nodes' {cpu_ms:.2f} ms of CPU per round on {os.cpu_count()} CPUs, even "
              f"perfectly parallel, take >= {cpu_ms / os.cpu_count():.2f} ms/round = "
              f"{cpu_ms / os.cpu_count() / o_ms:.2f}x offline (the rounds are mostly sequential: the real bound is "
              "higher)")
        print(f"[ros_lockstep] max |graph - offline| over {off.t_s.size} recorded samples: {err:.3g} p.u.")
        return 0 if err == 0.0 else 1  # the ratio is reported, not enforced (shared, loaded hosts)
    finally:
        if not args.keep:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
