"""The analysis side of a ROS run: a scenario resolved into the graph's run configuration, and a run
directory turned back into results: the plant's saved trajectory and the nodes' summaries as a
``HybridResult`` (the offline simulator's result type), so the same metrics, verdict and plots apply;
plus the figures only a real graph has (achieved period, excess delay, exits, rejected messages)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from .hybrid import HybridResult, SampleLog, _thin
from .scenario import Scenario, parse_scenario


def load_run_config(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / "run_config.json").read_text())


def _node_json(run_dir: Path, name: str) -> dict:
    p = Path(run_dir) / "nodes" / f"{name}.json"
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def scenario_of_run(run_dir: Path) -> Scenario:
    raw = json.loads((Path(run_dir) / "scenario.json").read_text())
    cfg = load_run_config(run_dir)
    return parse_scenario(raw, source=cfg["scenario"].get("source", str(run_dir)))


def load_trajectory(run_dir: Path, thin: bool = True) -> dict:
    """The plant node's trajectory (every integration step; thinned to the record interval like
    ``analysis.hybrid.run_scenario`` when ``thin``)."""
    z = np.load(Path(run_dir) / "plant_trajectory.npz")
    t, outs, ins = z["t_s"], z["outputs"], z["inputs"]
    cfg = load_run_config(run_dir)
    sc = cfg["scenario"]
    if thin and t.size and sc["record_interval_s"] > sc["dt_s"] * 1.5:
        keep = _thin(t, sc["record_interval_s"])
        t, outs, ins = t[keep], outs[keep], ins[keep]
    return {"t_s": t, "outputs": outs, "inputs": ins, "output_names": [str(x) for x in z["output_names"]],
            "input_names": [str(x) for x in z["input_names"]], "samples": z["samples"], "applied": z["applied"],
            "generators": [str(x) for x in z["generators"]]}


def load_run_result(run_dir: Path) -> HybridResult:
    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    tr = load_trajectory(run_dir)
    plant = _node_json(run_dir, "plant")
    mgc = _node_json(run_dir, "mgc")
    link = _node_json(run_dir, "cyber_link")
    gens = tr["generators"]
    logs: dict[int, SampleLog] = {}
    for k, t_k, h, _wall in tr["samples"]:
        logs[int(k)] = SampleLog(int(k), float(t_k), h_s=float(h))
    for k, t_c, complete in mgc.get("computed", []):
        if int(k) in logs:
            logs[int(k)].computed_s, logs[int(k)].complete = t_c, bool(complete)
    for row in tr["applied"]:
        k, gi, _sampled, _sched, achieved = int(row[0]), int(row[1]), row[2], row[3], row[4]
        if k in logs:
            logs[k].applied_s[gens[gi]] = float(achieved)
    counters = dict(plant.get("counters", {}))
    for key in ("stale_reports", "incomplete_samples"):
        if key in mgc.get("counters", {}):
            counters[key] = mgc["counters"][key]
    counters["fallback_entries"] = sum(_node_json(run_dir, f"lc_{g}").get("fallback_entries", 0) for g in gens)
    from sim_plant.case import load_case

    case = load_case(cfg["scenario"]["case"])
    s_ratio = np.array([g.s_kva for g in case.generators]) / case.s_base_kva
    return HybridResult(
        scenario=scenario_of_run(run_dir), t_s=tr["t_s"], outputs=tr["outputs"], inputs=tr["inputs"],
        output_names=tr["output_names"], input_names=tr["input_names"], samples=[logs[k] for k in sorted(logs)],
        link_stats=link.get("stats", {}), counters=counters, diverged=plant.get("diverged"),
        plant_events=[(float(t), str(n)) for t, n in plant.get("plant_events", [])],
        wall_s=float(plant.get("wall_s", 0.0)), s_ratio=s_ratio)


def stats(a) -> dict:
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"count": 0}
    return {"count": int(a.size), "mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()),
            "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


def ros_metrics(run_dir: Path) -> dict:
    """What only the graph has: achieved sampling period (sim and wall), achieved delay and its excess
    over the emulated (configured) delay, losses by reason, node summaries."""
    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    tr = load_trajectory(run_dir, thin=False)
    plant = _node_json(run_dir, "plant")
    link = _node_json(run_dir, "cyber_link")
    smp = tr["samples"]
    rate = float(cfg["clock"].get("rate", 1.0))
    out: dict = {"clock": cfg["clock"]["mode"], "rate": rate if cfg["clock"]["mode"] == "realtime" else None}
    if smp.shape[0] >= 2:
        h_sim = np.diff(smp[:, 1])
        same_phase = np.isclose(smp[1:, 2], smp[:-1, 2])
        out["achieved_h_s"] = stats(h_sim[same_phase])
    sent = np.asarray(_node_json(run_dir, "pcc_reporter").get("sent", []), float).reshape(-1, 3)
    if sent.shape[0] >= 2 and cfg["clock"]["mode"] == "realtime":
        # The PCC reporter's send instants on the shared clock: the period the MGC actually sees.
        out["achieved_h_sent_s"] = stats(np.diff(sent[:, 2])[np.isclose(np.diff(sent[:, 1]), np.diff(sent[:, 1])[0])])
        out["send_lateness_s"] = stats(sent[:, 2] - sent[:, 1])
    ap = tr["applied"]
    if ap.shape[0]:
        achieved = ap[:, 4] - ap[:, 2]
        out["achieved_tau_s"] = stats(achieved)
        out["configured_tau_s"] = stats(ap[:, 5])
        out["excess_delay_s"] = stats(achieved - ap[:, 5])
        out["late_application_s"] = stats(ap[:, 4] - ap[:, 3])
    ls = link.get("stats", {})
    out["losses"] = {"up": ls.get("up", {}).get("lost"), "down": ls.get("down", {}).get("lost"),
                     "by_reason": link.get("lost_by_reason", {})}
    out["injections"] = link.get("injections", [])
    gens = cfg.get("generators", [])
    names = ["plant", "mgc", "cyber_link", "pcc_reporter", *(f"lc_{g}" for g in gens)]
    out["scheduling"] = {n: _node_json(run_dir, n).get("scheduling") for n in names
                         if _node_json(run_dir, n).get("scheduling")}
    out["plant"] = {k: plant.get(k) for k in ("status", "simulated_s", "wall_s", "round_wait_s", "counters")}
    sim_s, wall = plant.get("simulated_s") or 0.0, plant.get("wall_s") or 0.0
    out["realtime_factor"] = sim_s / wall if wall > 0 else None
    return out


def finite(x) -> float | None:
    return x if isinstance(x, float) and math.isfinite(x) else None


def recorded_payloads(mcap_path: Path, topics: list[str]) -> dict[str, list[bytes]]:
    """The serialized payloads (CDR) of some topics in a recording, in file order."""
    from mcap.reader import make_reader

    out: dict[str, list[bytes]] = {t: [] for t in topics}
    with open(mcap_path, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(topics=topics):
            out[channel.topic].append(bytes(message.data))
    return out


def recorded_messages(mcap_path: Path, topics: list[str]) -> dict[str, list]:
    """Messages of some topics in a recording, deserialized with the project's message classes."""
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message

    from microgrid_graph.client import message_class

    out: dict[str, list] = {t: [] for t in topics}
    with open(mcap_path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(topics=topics):
            out[channel.topic].append(deserialize_message(bytes(message.data), message_class(schema.name)))
    return out


def summarise_run(run_dir: Path, outcome, log=print, plots: bool = True) -> dict:
    """summary.json, timeseries.csv, samples.csv and the plots of a finished run directory."""
    from microgrid_graph.launcher import describe_exit

    from .run_outputs import plot_run, write_json, write_samples, write_timeseries
    from .verdict import run_metrics

    run_dir = Path(run_dir)
    if load_run_config(run_dir)["scenario"].get("microgrids", 1) > 1:
        return _summarise_networked(run_dir, outcome, log)
    res = load_run_result(run_dir)
    metrics = run_metrics(res)
    metrics["ros"] = ros_metrics(run_dir)
    metrics["ros"].update({"status": outcome.status, "message": outcome.message, "domain_id": outcome.domain_id,
                           "launcher_wall_s": outcome.wall_s,
                           "nodes": {n: describe_exit(v["exit_status"]) for n, v in outcome.nodes.items()},
                           "recording": str(run_dir / "run.mcap") if (run_dir / "run.mcap").exists() else None})
    if getattr(outcome, "gaps", None):
        metrics["ros"]["gaps"] = outcome.gaps  # respawned nodes: when each was down
    from .impairments import format_window, run_impairments

    impaired = run_impairments(run_dir)  # `mgncs impair`: each window's achieved delay, loss, verdict
    if impaired:
        metrics["ros"]["impairments"] = impaired
    write_json(run_dir / "summary.json", metrics)
    gens = [n[2:] for n in res.output_names if n.startswith("p_")]
    write_timeseries(run_dir / "timeseries.csv", res.t_s, res.outputs, res.inputs, res.output_names,
                     res.input_names)
    write_samples(run_dir / "samples.csv", res.samples, gens)
    if plots and len(res.t_s):
        plot_run(run_dir, res.t_s, res.outputs, res.output_names, res.plant_events,
                 f"{res.scenario.name} (ROS {metrics['ros']['clock']}): {metrics['verdict']}", gens)
    r = metrics["ros"]
    d = metrics["verdict_detail"]
    partial = "" if outcome.status in ("completed", "diverged") else f" -- PARTIAL run ({outcome.status})"
    log(f"  verdict: {metrics['verdict']} ({d['reason']}){partial}")
    rtf = r.get("realtime_factor")
    launcher = f", launcher {outcome.wall_s:.1f} s" if outcome.wall_s > 0 else ""
    log(f"  {metrics['simulated_s']:.1f} s simulated, plant {res.wall_s:.1f} s wall"
        f"{f' ({rtf:.1f}x real time)' if rtf else ''}{launcher}")
    tau = r.get("achieved_tau_s", {})
    if tau.get("count"):
        ex = r["excess_delay_s"]
        log(f"  achieved tau: mean {tau['mean'] * 1e3:.1f} ms, p99 {tau['p99'] * 1e3:.1f} ms over "
            f"{tau['count']} setpoints; achieved - configured: p50 {ex['p50'] * 1e3:.3f} ms, "
            f"p99 {ex['p99'] * 1e3:.3f} ms, max {ex['max'] * 1e3:.3f} ms")
    if r.get("clock") == "realtime":
        log(f"  scheduling: {describe_scheduling(r.get('scheduling', {}))}")
    for g in r.get("gaps", []):
        down, up = (g.get(f"{key}_sim_s") for key in ("down", "restarted"))
        log(f"  gap: {g['node']} {g['exit']} at t = {_fmt_s(down)}, restarted at t = {_fmt_s(up)}"
            + (f" ({g['down_wall_s']:.1f} s wall)" if g.get("down_wall_s") is not None else f" ({g.get('note', '')})"))
    for w in r.get("impairments", []):
        for line in format_window(w):
            log(f"  {line}")
    lo = r["losses"]
    log(f"  losses: up {lo['up']}, down {lo['down']} {lo['by_reason']}")
    log(f"  wrote {run_dir / 'summary.json'}" + (", run.mcap" if r["recording"] else " (no recording)"))
    return metrics


def _fmt_s(t: float | None) -> str:
    return "?" if t is None else f"{t:.2f} s"


def describe_scheduling(by_node: dict) -> str:
    """'SCHED_FIFO 10: cyber_link, ...; SCHED_OTHER: plant, ...' (and why a node was refused)."""
    groups: dict[str, list[str]] = {}
    refused = []
    for name, sch in sorted(by_node.items()):
        pol = sch.get("policy", "?") + (f" {sch['priority']}" if "priority" in sch else "")
        groups.setdefault(pol, []).append(name)
        if sch.get("refused"):
            refused.append(sch["refused"])
    text = "; ".join(f"{pol}: {', '.join(names)}" for pol, names in groups.items()) or "unknown"
    return text + (f" (refused: {refused[0]})" if refused else "")


def _summarise_networked(run_dir: Path, outcome, log=print) -> dict:
    """summary.json of a networked run: the launcher's outcome, the plant's figures and each microgrid's PCC
    extremes and tie flow (the single microgrid's verdict and plots are not computed for it)."""
    from microgrid_graph.launcher import describe_exit

    from .run_outputs import write_json

    cfg = load_run_config(run_dir)
    tr = load_trajectory(run_dir)
    plant = _node_json(run_dir, "plant")
    names, y = tr["output_names"], tr["outputs"]
    per_mg = {}
    for i in range(cfg["scenario"]["microgrids"]):
        mg = f"mg{i + 1}"
        if y.shape[0] == 0 or f"f_pcc_{mg}" not in names:
            continue
        f, v, pt = (y[:, names.index(f"{q}_{mg}")] for q in ("f_pcc", "v_pcc", "p_tie"))
        per_mg[mg] = {"f_min_pu": float(f.min()), "f_max_pu": float(f.max()), "v_min_pu": float(v.min()),
                      "v_max_pu": float(v.max()), "p_tie_start_pu": float(pt[0]), "p_tie_end_pu": float(pt[-1])}
    summary = {"scenario": cfg["scenario"]["name"], "microgrids": cfg["scenario"]["microgrids"],
               "microgrid": per_mg,
               "ros": {"status": outcome.status, "message": outcome.message, "domain_id": outcome.domain_id,
                       "clock": cfg["clock"]["mode"], "launcher_wall_s": outcome.wall_s,
                       "plant_wall_s": plant.get("wall_s"), "simulated_s": plant.get("simulated_s"),
                       "counters": plant.get("counters"), "solver": plant.get("solver"),
                       "nodes": {n: describe_exit(v["exit_status"]) for n, v in outcome.nodes.items()},
                       "recording": str(run_dir / "run.mcap") if (run_dir / "run.mcap").exists() else None}}
    write_json(run_dir / "summary.json", summary)
    log(f"  {summary['microgrids']} networked microgrids, {outcome.status}: {plant.get('simulated_s', 0):g} s "
        f"simulated, plant {plant.get('wall_s', 0):.1f} s wall")
    return summary


def resolve_run_config(sc: Scenario):
    """The scenario as the graph's run configuration (clock, run directory and key are the launcher's)."""
    import dataclasses

    from microgrid_graph.names import participants
    from microgrid_graph.run_config import RunConfig
    from sim_plant.case import load_case

    def leg(lg) -> dict:
        d = dataclasses.asdict(lg)
        d["trace_s"] = list(d["trace_s"])
        return d

    gens = [g.name for g in load_case(sc.case).generators]
    phases = [{"start_s": ph.start_s, "h_s": ph.h_s, "reorder": ph.link.reorder, "up": leg(ph.link.up),
               "down": leg(ph.link.down)} for ph in sc.phases]
    return RunConfig.model_validate({
        "scenario": {
            "name": sc.name, "description": sc.description, "source": sc.source, "case": sc.case,
            "loads": None if sc.loads is None else list(sc.loads), "duration_s": sc.duration_s, "dt_s": sc.dt_s,
            "record_interval_s": sc.record_interval_s, "seed": sc.seed, "phases": phases,
            "events": [{"at_s": e.at_s, "event": e.event} for e in sc.events],
            "perturbations": [{"at_s": p.at_s, "kind": p.kind, "delta_f_pu": p.delta_f_pu,
                               "delta_v_pu": p.delta_v_pu} for p in sc.perturbations],
            "mgc_deadline_s": sc.mgc_deadline_s, "mgc_pi": sc.mgc_pi,
            "lc_timeout_s": None if math.isinf(sc.lc_timeout_s) else sc.lc_timeout_s,
            "envelope": dataclasses.asdict(sc.envelope), "plant_model": sc.plant_model,
            **({"microgrids": sc.microgrids} if sc.microgrids > 1 else {}),
        },
        "generators": gens,
        "participants": participants(gens),
    })
