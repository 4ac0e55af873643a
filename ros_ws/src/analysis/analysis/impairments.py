"""What the network-layer impairments of a run (``mgncs impair``, microgrid_graph.impair) did: for each
impaired window [start, stop) of simulation time, the achieved sample-to-application delay and the
commands lost (sample sets whose command for a generator was never applied), the same figures in a
window of equal length just before, and the verdict (analysis.verdict's growth rule) of the window and
of what follows it (recovery).

The windows come from ``impairments.jsonl`` (run directory) or from the ``impairment`` events on
/run/events in a recording; the figures from the plant's trajectory or, in ``mgncs report``, from the
recorded /plant/applied setpoints.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .verdict import growth_verdict


def windows_from_log(records: list[dict], end_s: float) -> list[dict]:
    """Start/stop records -> one window per impairment (an impairment never stopped ends at ``end_s``)."""
    by_id: dict[int, dict] = {}
    for r in records:
        if r.get("event") == "start":
            by_id[r["id"]] = {"id": r["id"], "host": r["host"], "address": r.get("address"), "what": r["what"],
                              "params": r.get("params", {}), "start_s": r.get("sim_s"), "stop_s": None,
                              "start_wall_unix_s": r.get("wall_unix_s")}
        elif r.get("event") == "stop" and r.get("id") in by_id:
            w = by_id[r["id"]]
            w.update({"stop_s": r.get("sim_s"), "stop_reason": r.get("reason"),
                      "stop_wall_unix_s": r.get("wall_unix_s"), "counters": r.get("counters", {})})
    out = []
    for w in sorted(by_id.values(), key=lambda w: w["id"]):
        if w["stop_s"] is None:
            w["stop_s"] = end_s
        out.append(w)
    return out


def windows_from_events(events: list[tuple[float, str, str, str]], end_s: float) -> list[dict]:
    """(time_s, source, name, detail) of kind-``impairment`` RunEvents -> windows (by source, the keeper)."""
    by_src: dict[str, dict] = {}
    for t, src, name, detail in sorted(events):
        if name == "start":
            by_src[src] = {"id": src, "what": detail, "start_s": t, "stop_s": None}
        elif name == "stop" and src in by_src:
            by_src[src]["stop_s"] = t
    out = []
    for w in by_src.values():
        if w["stop_s"] is None:
            w["stop_s"] = end_s
        out.append(w)
    return sorted(out, key=lambda w: w["start_s"])


def _stats(a) -> dict:
    a = np.asarray(a, float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {"count": 0}
    return {"count": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "mean": float(a.mean())}


def window_figures(a_s: float, b_s: float, sample_times: np.ndarray, n_gens: int, applied_sampled: np.ndarray,
                   applied_delay: np.ndarray) -> dict:
    """Delay and loss of the commands of the samples taken in [a_s, b_s): ``applied_sampled`` and
    ``applied_delay`` are the sample time and achieved delay of every applied command."""
    sel = (applied_sampled >= a_s) & (applied_sampled < b_s)
    expected = int(((sample_times >= a_s) & (sample_times < b_s)).sum()) * n_gens
    applied = int(sel.sum())
    return {"from_s": a_s, "to_s": b_s, "achieved_delay_s": _stats(applied_delay[sel]),
            "commands_expected": expected, "commands_applied": applied,
            "command_loss": (1.0 - applied / expected) if expected else None}


def analyse_windows(windows: list[dict], t: np.ndarray, f: np.ndarray, v: np.ndarray, sample_times: np.ndarray,
                    n_gens: int, applied_sampled: np.ndarray, applied_delay: np.ndarray) -> list[dict]:
    out = []
    end = float(t[-1]) if t.size else 0.0
    for w in windows:
        a, b = w.get("start_s"), w.get("stop_s")
        if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)) or b <= a:
            out.append({**w, "note": "no simulation times for this window"})
            continue
        r = {**w, "impaired": window_figures(a, b, sample_times, n_gens, applied_sampled, applied_delay),
             "before": window_figures(max(0.0, a - (b - a)), a, sample_times, n_gens, applied_sampled, applied_delay)}
        m = t < b
        r["verdict_in_window"] = _short(growth_verdict(t[m], f[m], v[m], a))
        if end > b:
            r["verdict_after"] = _short(growth_verdict(t, f, v, b))
            r["after"] = window_figures(b, end + 1e-9, sample_times, n_gens, applied_sampled, applied_delay)
        out.append(r)
    return out


def _short(v: dict) -> dict:
    return {"verdict": "stable" if v["stable"] else "unstable", "reason": v["reason"], "sigma_per_s": v["sigma_per_s"],
            "window_peaks_pu": v["window_peaks_pu"]}


def run_impairments(run_dir: Path) -> list[dict]:
    """The impairments of a run directory with their figures (empty without ``mgncs impair``)."""
    from microgrid_graph.impair import read_log

    from .graph_results import load_trajectory

    records = read_log(run_dir)
    if not records:
        return []
    tr = load_trajectory(Path(run_dir))
    t, y, names = tr["t_s"], tr["outputs"], tr["output_names"]
    ap = tr["applied"]
    end = float(t[-1]) if t.size else 0.0
    return analyse_windows(windows_from_log(records, end), t, y[:, names.index("f_pcc")], y[:, names.index("v_pcc")],
                           tr["samples"][:, 1], len(tr["generators"]), ap[:, 2], ap[:, 4] - ap[:, 2])


def format_window(w: dict) -> list[str]:
    """Lines for a log or a report."""
    def d(fig: dict) -> str:
        st = fig["achieved_delay_s"]
        delay = "no command applied" if not st["count"] else \
            f"delay p50 {st['p50']:.3f} s, p99 {st['p99']:.3f} s, max {st['max']:.3f} s"
        loss = "n/a" if fig["command_loss"] is None else f"{100 * fig['command_loss']:.0f} %"
        return f"{delay}; commands lost {fig['commands_expected'] - fig['commands_applied']} of " \
               f"{fig['commands_expected']} ({loss})"

    head = f"impairment {w['id']}" + (f" on host {w['host']}" if w.get("host") else "") + f": {w['what']}"
    if "impaired" not in w:
        return [f"{head} ({w.get('note', '')})"]
    lines = [f"{head}, t = {w['start_s']:.2f}-{w['stop_s']:.2f} s: {d(w['impaired'])}; "
             f"verdict {w['verdict_in_window']['verdict']} ({w['verdict_in_window']['reason']})",
             f"    before (t = {w['before']['from_s']:.2f}-{w['before']['to_s']:.2f} s): {d(w['before'])}"]
    if "after" in w:
        lines.append(f"    after (t >= {w['stop_s']:.2f} s): {d(w['after'])}; verdict {w['verdict_after']['verdict']} "
                     f"({w['verdict_after']['reason']})")
    return lines
