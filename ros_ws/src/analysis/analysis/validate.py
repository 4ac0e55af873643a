"""Time-domain validation of the analytic stability boundary (paper Fig. 6, red points).

For each reporting period h the nonlinear hybrid simulation finds its own boundary crossings in τ,
without looking at the analytic answer: a coarse scan of τ over [0, τ_max] (one run per grid value,
verdict = sign of the growth rate σ of the oscillation envelope after a small kick of the MGC
integrators), then bisection on the verdict between each pair of neighbouring scan values whose
verdicts differ, down to ``tol_s``. Only afterwards are the simulated crossings paired with the
analytic ones (ρ(h, τ) = 1 of the exact controller model, same kind, nearest first) to report the
difference; crossings without a partner are reported on either side. The analytic model may set the
scan's *step* at an h (halved while it is wider than half the narrowest analytic band between two
crossings, so that such a band holds scan values) but never the bracket of a bisection. Runs go in
parallel over the cores.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq, linear_sum_assignment

from .hybrid import run_scenario
from .scenario import CyberPhase, Scenario
from .verdict import VerdictRule, growth_verdict


@dataclass(frozen=True)
class ValidationSettings:
    case: str = "ieee13_microgrid"
    kick_pu: float = 1e-4
    min_duration_s: float = 90.0
    periods_per_run: float = 200.0
    tol_s: float = 1e-3
    scan_step_s: float = 0.05  # coarse scan of τ before the bisections (the analytic model may halve it)
    dt_s: float = 0.02
    plant_model: str = "balanced"  # the nonlinear plant simulated; the analytic model is always the balanced one


NOISE_FLOOR_PU = 1e-8


def growth_rate(h_s: float, tau_s: float, st: ValidationSettings) -> float:
    """sigma (1/s) of the nonlinear closed loop at (h, tau) after a small kick; +inf if it diverged."""
    from controllers.network_model import LegConfig, LinkConfig

    duration = max(st.min_duration_s, st.periods_per_run * h_s)
    link = LinkConfig(up=LegConfig(), down=LegConfig(delay_s=tau_s))
    from .scenario import Perturbation

    sc = Scenario(name=f"validate h={h_s:.4f} tau={tau_s:.4f}", description="", case=st.case,
                  duration_s=duration, dt_s=st.dt_s, record_interval_s=st.dt_s, seed=0,
                  phases=(CyberPhase(0.0, h_s, link),), events=(),
                  perturbations=(Perturbation(0.0, "integrator_kick", st.kick_pu, st.kick_pu),),
                  plant_model=st.plant_model)
    r = run_scenario(sc)
    if r.diverged:
        return float("inf")
    f, v = r.outputs[:, 0], r.outputs[:, 1]
    # Fit the envelope over the second half of the run: by then the faster modes the kick excited
    # have died out and the slowest (the one that decides stability) is left. A response that has
    # sunk to the solver's noise floor (~1e-9 p.u.) has decayed: fit where it was above the floor.
    rule = VerdictRule(window_s=max(5.0, 10.0 * h_s), floor_pu=0.0)
    full = growth_verdict(r.t_s, f, v, 0.0, None, rule)
    peaks = np.array(full["window_peaks_pu"])
    if peaks.size and peaks[-1] < NOISE_FLOOR_PU:
        above = np.flatnonzero(peaks >= NOISE_FLOOR_PU)
        if above.size >= 2:
            return float(np.polyfit(above, np.log(peaks[above]), 1)[0] / rule.window_s)
        return -np.inf
    top = int(np.argmax(peaks))
    if peaks[top] > 10.0 * peaks[0]:
        # Grew until the limits caught it (a limit cycle has no growth left to measure).
        return float(np.log(peaks[top] / peaks[0]) / (top * rule.window_s))
    return growth_verdict(r.t_s, f, v, 0.5 * duration, None, rule)["sigma_per_s"]


def analytic_crossings(evaluator, h_s: float, tau_max_s: float, n: int = 121, tol: float = 1e-6) -> list[dict]:
    """tau values in [0, tau_max] where rho(h, tau) crosses 1, refined by brentq, with direction."""
    taus = np.linspace(0.0, tau_max_s, n)
    rho = evaluator.rho_row(h_s, taus)
    out = []
    for i in range(n - 1):
        if (rho[i] < 1) != (rho[i + 1] < 1):
            t = brentq(lambda tt: evaluator.rho(h_s, tt) - 1.0, taus[i], taus[i + 1], xtol=tol)
            out.append({"tau_s": float(t), "kind": "upper" if rho[i] < 1 else "lower"})
    return out


def _unstable(h_s: float, tau_s: float, st: ValidationSettings) -> bool:
    return bool(growth_rate(h_s, tau_s, st) > 0.0)


def _scan_task(args) -> tuple[float, float]:
    h, tau, st = args
    return h, float(growth_rate(h, tau, st))


def _bisect_task(args) -> dict:
    """Bisection on the simulated verdict between two scan values whose verdicts differ."""
    h, lo, hi, lo_unstable, st = args
    runs = 0
    while hi - lo > st.tol_s:
        mid = 0.5 * (lo + hi)
        runs += 1
        if _unstable(h, mid, st) == lo_unstable:
            lo = mid
        else:
            hi = mid
    # stable below and unstable above: the top of a stable interval (upper boundary), else a lower one
    return {"h_s": h, "kind": "lower" if lo_unstable else "upper", "tau_sim_s": 0.5 * (lo + hi),
            "tau_sim_bracket_s": [lo, hi], "runs": runs}


def scan_grid(tau_max_s: float, step_s: float) -> np.ndarray:
    """τ values of the coarse scan: [0, τ_max] in equal steps of at most step_s (both ends included)."""
    return np.linspace(0.0, tau_max_s, int(math.ceil(tau_max_s / step_s - 1e-9)) + 1)


def scan_step_for(crossings: list[dict], step_s: float, tol_s: float) -> float:
    """The scan step at one h: step_s, halved while it exceeds half the narrowest band between two
    neighbouring analytic crossings (not below 4·tol_s). Sets the resolution only, never a bracket."""
    taus = sorted(c["tau_s"] for c in crossings)
    narrowest = min(np.diff(taus), default=math.inf)
    step = step_s
    while step > 0.5 * narrowest and step / 2 >= 4 * tol_s:
        step /= 2
    return step


def simulated_crossings(h_s: float, taus: np.ndarray, sigma: np.ndarray) -> list[tuple[float, float, bool]]:
    """(τ_lo, τ_hi, unstable at τ_lo) for each pair of neighbouring scan values with differing verdicts."""
    unstable = np.asarray(sigma) > 0.0
    return [(float(taus[i]), float(taus[i + 1]), bool(unstable[i])) for i in range(len(taus) - 1)
            if unstable[i] != unstable[i + 1]]


def pair_crossings(h_s: float, simulated: list[dict], analytic: list[dict]) -> list[dict]:
    """Rows of the validation table for one h: each simulated crossing paired with an analytic crossing of
    the same kind (least total distance), plus the unpaired ones of either side."""
    rows = []
    for kind in ("lower", "upper"):
        sim = [r for r in simulated if r["kind"] == kind]
        ana = [c for c in analytic if c["kind"] == kind]
        pairs: list[tuple[int, int]] = []
        if sim and ana:
            t_sim = np.array([r["tau_sim_s"] for r in sim])
            cost = np.abs(t_sim[:, None] - np.array([c["tau_s"] for c in ana])[None, :])
            pairs = list(zip(*linear_sum_assignment(cost), strict=True))
        for i, j in pairs:
            r = dict(sim[i], tau_analytic_s=ana[j]["tau_s"])
            r["difference_ms"] = (r["tau_sim_s"] - r["tau_analytic_s"]) * 1e3
            rows.append(r)
        paired_sim = {i for i, _ in pairs}
        paired_ana = {j for _, j in pairs}
        for i, r in enumerate(sim):
            if i not in paired_sim:
                rows.append(dict(r, tau_analytic_s=None, difference_ms=None,
                                 note=f"simulated {kind} crossing without an analytic one"))
        for j, c in enumerate(ana):
            if j not in paired_ana:
                rows.append({"h_s": h_s, "kind": kind, "tau_analytic_s": c["tau_s"], "tau_sim_s": None,
                             "difference_ms": None, "runs": 0,
                             "note": f"analytic {kind} crossing not found by the simulation scan"})
    return sorted(rows, key=lambda r: r["tau_sim_s"] if r["tau_sim_s"] is not None else r["tau_analytic_s"])


def validate_boundary(h_values, settings: ValidationSettings = ValidationSettings(), tau_max_s: float = 0.6,
                      workers: int | None = None, progress: bool = True, evaluator=None) -> dict:
    """Simulated against analytic boundary crossings in τ at each h (see the module docstring).

    `evaluator` is the analytic model compared with (anything with rho and rho_row; default the exact
    controller model of settings.case). It is used to compute the analytic crossings and, at most, to
    refine the scan step; the simulation's crossings do not depend on it. ``workers=1`` runs everything
    in this process."""
    from .microgrid_ncs import build_microgrid_ncs

    hs = [float(h) for h in h_values]
    short = [h for h in hs if h < settings.dt_s]
    if short:  # as a scenario file's h_s: no more than one sample per plant step
        raise ValueError(f"h_values: {short[0]:.12g} s is shorter than the integration step "
                         f"dt_s = {settings.dt_s:.12g} s")
    if not (math.isfinite(tau_max_s) and tau_max_s > 0):
        raise ValueError(f"tau_max_s must be > 0 (got {tau_max_s!r})")
    if not (math.isfinite(settings.scan_step_s) and settings.scan_step_s > 0):
        raise ValueError(f"scan_step_s must be > 0 (got {settings.scan_step_s!r})")
    if evaluator is None:
        mg = build_microgrid_ncs(settings.case)
        evaluator, model = mg.evaluator("exact"), mg.name
    else:
        model = getattr(evaluator, "name", None) or "user evaluator"
    analytic, scans = [], {}
    for h in hs:
        cr = analytic_crossings(evaluator, h, tau_max_s)
        step = scan_step_for(cr, settings.scan_step_s, settings.tol_s)
        analytic.append({"h_s": h, "crossings": cr, "stable_at_tau0": bool(evaluator.rho(h, 0.0) < 1)})
        scans[h] = {"h_s": h, "step_s": step, "tau_s": scan_grid(tau_max_s, step)}
    # longest runs first (duration grows with h) for an even load over the workers
    scan_tasks = sorted(((h, float(t), settings) for h in hs for t in scans[h]["tau_s"]), key=lambda a: -a[0])
    workers = workers or os.cpu_count() or 1
    pool = ProcessPoolExecutor(max_workers=workers) if workers > 1 else None
    mapper = pool.map if pool is not None else map
    try:
        sigma = {}
        for i, ((h, t, _), (_, s)) in enumerate(zip(scan_tasks, mapper(_scan_task, scan_tasks), strict=True)):
            sigma[(h, t)] = s
            if progress and ((i + 1) % 10 == 0 or i + 1 == len(scan_tasks)):
                print(f"  scan: {i + 1}/{len(scan_tasks)} simulations", flush=True)
        bisect_tasks = []
        for h in hs:
            sc = scans[h]
            sc["sigma_per_s"] = [sigma[(h, float(t))] for t in sc["tau_s"]]
            sc["tau_s"] = [float(t) for t in sc["tau_s"]]
            for lo, hi, lo_unstable in simulated_crossings(h, np.array(sc["tau_s"]), np.array(sc["sigma_per_s"])):
                bisect_tasks.append((h, lo, hi, lo_unstable, settings))
        found: dict[float, list[dict]] = {h: [] for h in hs}
        for i, res in enumerate(mapper(_bisect_task, bisect_tasks)):
            found[res["h_s"]].append(res)
            if progress:
                print(f"  [{i + 1}/{len(bisect_tasks)}] h = {res['h_s']:.3f} s {res['kind']:<5} crossing: simulated "
                      f"{res['tau_sim_s']:.4f} s", flush=True)
    finally:
        if pool is not None:
            pool.shutdown()
    results = []
    for a in analytic:
        rows = pair_crossings(a["h_s"], found[a["h_s"]], a["crossings"])
        results.extend(rows)
        if progress:
            for r in rows:
                d = r.get("difference_ms")
                ta, tsim = r["tau_analytic_s"], r["tau_sim_s"]
                print(f"  h = {r['h_s']:.3f} s {r['kind']:<5} boundary: analytic "
                      f"{'-' if ta is None else f'{ta:.4f} s'}, simulated {'-' if tsim is None else f'{tsim:.4f} s'}"
                      f"{'' if d is None else f' ({d:+.1f} ms)'}{'; ' + r['note'] if r.get('note') else ''}",
                      flush=True)
    n_runs = len(scan_tasks) + sum(r["runs"] for r in results)
    return {"analytic": analytic, "boundaries": results, "scans": [scans[h] for h in hs],
            "settings": settings.__dict__, "tau_max_s": tau_max_s, "model": model, "simulations": n_runs}


# The paper's reported gap between its time-domain (unbalanced, nonlinear) boundary and its analytic
# (balanced, linear) one: under 10 ms on the lower boundary, under 35 ms on the upper.
PAPER_MAX_DIFFERENCE_MS = {"lower": 10.0, "upper": 35.0}


def validation_report_md(res: dict, compare: dict | None = None) -> str:
    """Markdown: the differences (simulated - analytic) per h and boundary, beside ``compare``'s (another plant's
    run) and the paper's bounds."""
    plant = res.get("settings", {}).get("plant_model", "balanced")
    other = None if compare is None else compare.get("settings", {}).get("plant_model", "balanced")

    def table(r):
        return {(round(b["h_s"], 6), b["kind"], i): b for i, b in enumerate(sorted(
            r["boundaries"], key=lambda b: (b["h_s"], b["kind"], b["tau_analytic_s"] or b["tau_sim_s"])))}

    def fmt(v, f):
        return "-" if v is None else format(v, f)

    lines = [f"# Boundary validation: {plant} nonlinear plant against the balanced linear model's region", "",
             f"Analytic model: {res.get('model', '')}. {res.get('simulations', '?')} simulations"
             + (f" in {res['wall_s']:.0f} s" if "wall_s" in res else "") + ".", ""]
    head = f"| h (s) | boundary | tau analytic (s) | tau simulated, {plant} (s) | difference {plant} (ms) |"
    sep = "|---|---|---|---|---|"
    cmp_rows: dict = {}
    if compare is not None:
        head += f" tau simulated, {other} (s) | difference {other} (ms) |"
        sep += "---|---|"
        for b in compare["boundaries"]:
            cmp_rows.setdefault((round(b["h_s"], 6), b["kind"]), []).append(b)
    head += " paper's bound (ms) |"
    sep += "---|"
    lines += [head, sep]
    for (h, kind, _), b in table(res).items():
        row = (f"| {h:.3f} | {kind} | {fmt(b['tau_analytic_s'], '.4f')} | {fmt(b['tau_sim_s'], '.4f')} | "
               f"{fmt(b.get('difference_ms'), '+.2f')} |")
        if compare is not None:
            cands = cmp_rows.get((h, kind), [])
            ta = b["tau_analytic_s"]
            # the other run's row for the same analytic crossing (an unpaired row has no counterpart)
            c = None if ta is None else min((x for x in cands if x["tau_analytic_s"] is not None),
                                            key=lambda x: abs(x["tau_analytic_s"] - ta), default=None)
            row += f" {fmt(c and c['tau_sim_s'], '.4f')} | {fmt(c and c.get('difference_ms'), '+.2f')} |"
        row += f" < {PAPER_MAX_DIFFERENCE_MS[kind]:g} |"
        lines.append(row)
    lines.append("")
    for kind in ("lower", "upper"):
        d = [abs(b["difference_ms"]) for b in res["boundaries"] if b["kind"] == kind and b.get("difference_ms")
             is not None]
        s = f"- {kind}: max |difference| {plant} {fmt(max(d) if d else None, '.2f')} ms over {len(d)} values of h"
        if compare is not None:
            dc = [abs(b["difference_ms"]) for b in compare["boundaries"] if b["kind"] == kind
                  and b.get("difference_ms") is not None]
            s += f"; {other} {fmt(max(dc) if dc else None, '.2f')} ms over {len(dc)}"
        lines.append(s + f"; the paper: under {PAPER_MAX_DIFFERENCE_MS[kind]:g} ms.")
    return "\n".join(lines) + "\n"


def write_validation_outputs(res: dict, out_dir, h_grid=None, tau_grid=None, plot: bool = True,
                             compare: dict | None = None) -> dict:
    import csv
    from pathlib import Path

    from .run_outputs import write_json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"table": out / "boundary_validation.csv", "summary": out / "validation.json"}
    rows = sorted(res["boundaries"], key=lambda r: (r["h_s"], r["kind"]))

    def num(v, fmt):
        return "" if v is None else format(v, fmt)

    with open(paths["table"], "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["h_s", "boundary", "tau_analytic_s", "tau_simulated_s", "difference_ms", "simulations", "note"])
        for r in rows:
            w.writerow([f"{r['h_s']:.4f}", r["kind"], num(r["tau_analytic_s"], ".5f"), num(r["tau_sim_s"], ".5f"),
                        num(r.get("difference_ms"), ".2f"), r["runs"], r.get("note", "")])
    diffs = {k: [abs(r["difference_ms"]) for r in rows if r["kind"] == k and r.get("difference_ms") is not None]
             for k in ("lower", "upper")}
    res = dict(res, max_abs_difference_ms={k: (max(v) if v else None) for k, v in diffs.items()},
               n_validated={k: len(v) for k, v in diffs.items()},
               n_unpaired={"simulated": sum(r["tau_analytic_s"] is None for r in rows),
                           "analytic": sum(r["tau_sim_s"] is None for r in rows)})
    write_json(paths["summary"], res)
    paths["report"] = out / "report.md"
    paths["report"].write_text(validation_report_md(res, compare))
    if plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from .microgrid_ncs import build_microgrid_ncs

        ev = build_microgrid_ncs(res["settings"]["case"]).evaluator("exact")
        h_top = max([r["h_s"] for r in rows] + [0.5]) * 1.08
        t_top = max([t for r in rows for t in (r["tau_analytic_s"], r["tau_sim_s"]) if t is not None] + [0.3]) * 1.15
        hs = np.asarray(h_grid if h_grid is not None else np.linspace(0.02, h_top, 80))
        ts = np.asarray(tau_grid if tau_grid is not None else np.linspace(0.0, t_top, 81))
        rho = np.array([ev.rho_row(h, ts) for h in hs])
        fig, ax = plt.subplots(figsize=(7, 5))
        ax.contourf(hs, ts, (rho < 1).T.astype(float), levels=[0.5, 1.5], colors=["#9ecae1"])
        ax.contour(hs, ts, rho.T, levels=[1.0], colors="tab:blue", linewidths=1.2)
        ax.plot([], [], color="tab:blue", lw=1.2, label="analytic boundary (rho = 1)")
        for kind, marker in (("lower", "v"), ("upper", "^")):
            pts = [(r["h_s"], r["tau_sim_s"]) for r in rows if r["kind"] == kind and r["tau_sim_s"] is not None]
            if pts:
                a = np.array(pts)
                ax.plot(a[:, 0], a[:, 1], marker, color="tab:red", ms=6, ls="none", label=f"simulated {kind} boundary")
        ax.set_xlabel("reporting period h (s)")
        ax.set_ylabel("communication delay tau (s)")
        ax.set_title(f"Stability region (shaded: analytic, exact controller)\n{res['model']}", fontsize=10)
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        paths["plot"] = out / "boundary_validation.png"
        fig.savefig(paths["plot"], dpi=120)
        plt.close(fig)
    return paths
