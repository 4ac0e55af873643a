"""Verdicts and metrics of time-domain runs.

Stability rule (stated so it can be checked): after the last disturbance t0 (event, perturbation or
change of cyber phase), the run is cut into windows of ``window_s``; in each window the peak
deviation of f_PCC and of V_PCC from 1 p.u. is taken, p_1..p_N. The run is
* unstable if it diverged, or if the log-peaks of windows 2..N grow at a rate sigma > sigma_tol
  (least-squares slope), or if p_N > growth_ratio * p_1 (an oscillation that grew and saturated
  into a limit cycle), or if p_N > sustained_pu and p_N > p_1 / 2 (a large oscillation that has not
  died down by the end of the run, e.g. a limit cycle reached within the first window);
* stable otherwise (including when every p_j after the first is below ``floor_pu``).
The growth rate sigma (1/s) is reported: near the boundary it crosses zero, which is what a
bisection on the delay looks for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class VerdictRule:
    window_s: float = 10.0
    sigma_tol_per_s: float = 2e-3
    growth_ratio: float = 2.0
    floor_pu: float = 1e-6
    sustained_pu: float = 1e-3  # the regulation band of the scenarios


def growth_verdict(t: np.ndarray, f: np.ndarray, v: np.ndarray, t0: float, diverged_at_s: float | None = None,
                   rule: VerdictRule = VerdictRule()) -> dict:
    if diverged_at_s is not None:
        return {"stable": False, "reason": f"diverged at t = {diverged_at_s:.3f} s", "sigma_per_s": math.inf,
                "window_peaks_pu": []}
    sel = t >= t0
    ts, dev = t[sel], np.maximum(np.abs(f[sel] - 1.0), np.abs(v[sel] - 1.0))
    if ts.size < 2:
        return {"stable": True, "reason": "no data after the last disturbance", "sigma_per_s": 0.0,
                "window_peaks_pu": []}
    n = max(3, int((ts[-1] - t0) // rule.window_s))
    edges = np.linspace(t0, ts[-1], n + 1)
    peaks, mids = [], []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        m = (ts >= a) & (ts <= b)
        if m.any():
            peaks.append(float(dev[m].max()))
            mids.append(0.5 * (a + b))
    peaks_a, mids_a = np.array(peaks), np.array(mids)
    tail_p, tail_t = peaks_a[1:], mids_a[1:]
    if tail_p.size == 0 or tail_p.max() < rule.floor_pu:
        return {"stable": True, "reason": f"deviation below {rule.floor_pu:g} p.u.", "sigma_per_s": 0.0,
                "window_peaks_pu": peaks}
    logp = np.log(np.maximum(tail_p, 1e-300))
    sigma = float(np.polyfit(tail_t, logp, 1)[0]) if tail_p.size >= 2 else 0.0
    grew = peaks_a[-1] > rule.growth_ratio * peaks_a[0]
    sustained = peaks_a[-1] > rule.sustained_pu and peaks_a[-1] > 0.5 * peaks_a[0]
    unstable = sigma > rule.sigma_tol_per_s or grew or sustained
    if unstable:
        if sigma > rule.sigma_tol_per_s:
            reason = f"oscillation envelope grows: sigma = {sigma:.4g} 1/s"
        elif grew:
            reason = f"oscillation grew from {peaks_a[0]:.3g} to {peaks_a[-1]:.3g} p.u."
        else:
            reason = f"sustained oscillation of {peaks_a[-1]:.3g} p.u. (sigma = {sigma:.3g} 1/s)"
    else:
        reason = f"oscillation envelope decays or holds: sigma = {sigma:.4g} 1/s"
    return {"stable": not unstable, "reason": reason, "sigma_per_s": sigma, "window_peaks_pu": peaks}


def settling_time_s(t: np.ndarray, f: np.ndarray, v: np.ndarray, t_event: float, t_next: float,
                    band_pu: float = 1e-3) -> float | None:
    """Time after t_event from which |f - 1| and |V - 1| stay within band until t_next (None: never)."""
    sel = (t >= t_event) & (t < t_next)
    ts = t[sel]
    outside = (np.abs(f[sel] - 1.0) > band_pu) | (np.abs(v[sel] - 1.0) > band_pu)
    if ts.size == 0:
        return None
    if not outside.any():
        return 0.0
    last = int(np.flatnonzero(outside)[-1])
    if last == ts.size - 1:
        return None
    return float(ts[last + 1] - t_event)


def settling_by_event(t: np.ndarray, f: np.ndarray, v: np.ndarray, event_times, band_pu: float = 1e-3
                      ) -> dict[float, float | None]:
    """Settling time after each distinct event time, until the next one (or the end of the run), as in
    `run_metrics`' per-event entries."""
    times = sorted({float(x) for x in event_times})
    end = float(t[-1]) if len(t) else 0.0
    out: dict[float, float | None] = {}
    for i, te in enumerate(times):
        tn = times[i + 1] if i + 1 < len(times) else end + 1e-9
        if ((t >= te) & (t < tn)).any():
            out[te] = settling_time_s(t, f, v, te, tn, band_pu)
    return out


def run_metrics(result, band_pu: float = 1e-3, rule: VerdictRule = VerdictRule()) -> dict:
    """Verdict, per-event settling and extremes, sharing by rating, and the achieved cyber figures."""
    sc = result.scenario
    t, y = result.t_s, result.outputs
    names = result.output_names
    f, v = y[:, names.index("f_pcc")], y[:, names.index("v_pcc")]
    ng = sum(n.startswith("p_") for n in names)  # outputs f, v, p_*, q_* (then the three-phase plant's vuf_*)
    disturbances = sorted({e.at_s for e in sc.events} | {p.at_s for p in sc.perturbations} |
                          {ph.start_s for ph in sc.phases})
    t0 = disturbances[-1] if disturbances else 0.0
    diverged_at = result.diverged["t_s"] if result.diverged else None
    verdict = growth_verdict(t, f, v, t0, diverged_at, rule)
    end = float(t[-1]) if t.size else 0.0
    events = []
    times = sorted({e.at_s for e in sc.events})
    settling = settling_by_event(t, f, v, times, band_pu)
    for i, te in enumerate(times):
        tn = times[i + 1] if i + 1 < len(times) else end + 1e-9
        sel = (t >= te) & (t < tn)
        if not sel.any():
            continue
        pre = t < te
        events.append({
            "at_s": te, "events": [e.event for e in sc.events if e.at_s == te],
            "settling_time_s": settling[float(te)],
            "f_min_pu": float(f[sel].min()), "f_max_pu": float(f[sel].max()),
            "v_min_pu": float(v[sel].min()), "v_max_pu": float(v[sel].max()),
            "f_before_pu": float(f[pre][-1]) if pre.any() else None,
            "v_before_pu": float(v[pre][-1]) if pre.any() else None,
        })
    stages = []
    stage_ends = [*times, end + 1e-9]
    s_gen = None
    if getattr(result, "s_ratio", None) is not None:
        s_gen = np.asarray(result.s_ratio)
    for te in stage_ends:
        sel = t < te
        if not sel.any():
            continue
        k = int(np.flatnonzero(sel)[-1])
        p, q = y[k, 2:2 + ng], y[k, 2 + ng:2 + 2 * ng]
        st = {"until_s": float(min(te, end)), "p_kw": (p * 1000).tolist(), "q_kvar": (q * 1000).tolist(),
              "f_pu": float(f[k]), "v_pu": float(v[k])}
        if s_gen is not None:
            pr, qr = p / s_gen, q / s_gen
            st["p_over_s"], st["q_over_s"] = pr.tolist(), qr.tolist()
            st["p_share_spread"] = float((pr.max() - pr.min()) / max(abs(pr.mean()), 1e-12))
            st["q_share_spread"] = float((qr.max() - qr.min()) / max(abs(qr.mean()), 1e-12))
        stages.append(st)
    delays = result.achieved_delays_s()
    return {
        "scenario": sc.name, "verdict": "stable" if verdict["stable"] else "unstable", "verdict_detail": verdict,
        "diverged": result.diverged, "events": events, "stages": stages,
        "extremes": {"f_min_pu": float(f.min()), "f_max_pu": float(f.max()), "v_min_pu": float(v.min()),
                     "v_max_pu": float(v.max())} if t.size else {},
        "cyber": {
            "phases": [{"start_s": ph.start_s, "h_s": ph.h_s,
                        "nominal_delay_s": ph.link.nominal_total_delay_s} for ph in sc.phases],
            "achieved_delay_s": _stats(delays), "link": result.link_stats, "counters": result.counters,
        },
        "band_pu": band_pu, "wall_s": result.wall_s, "simulated_s": end,
    }


def _stats(a: np.ndarray) -> dict:
    if a.size == 0:
        return {"count": 0}
    return {"count": int(a.size), "mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()),
            "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}
