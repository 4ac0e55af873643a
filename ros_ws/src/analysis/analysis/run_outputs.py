"""Files a time-domain run leaves behind: time series CSV, sample log CSV, summary JSON, PNG plots."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _clean(o):
    """JSON has no inf/nan: write them as null."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(_clean(json.loads(json.dumps(data, default=_json_default))), indent=2))
    tmp.replace(path)  # never leave a half-written summary behind


def write_timeseries(path: Path, t, outputs, inputs, output_names, input_names) -> None:
    cols = ["t_s"]
    for n in output_names:
        cols.append(f"{n}_kw" if n.startswith("p_") else f"{n}_kvar" if n.startswith("q_") else
                    f"{n}_pct" if n.startswith("vuf_") else f"{n}_pu")
    cols += [f"{n}_pu" for n in input_names]
    scale = np.array([1000.0 if n[:2] in ("p_", "q_") else 1.0 for n in output_names])
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i in range(len(t)):
            w.writerow([f"{t[i]:.6f}", *(f"{x:.9g}" for x in outputs[i] * scale), *(f"{x:.9g}" for x in inputs[i])])


def write_samples(path: Path, samples, generators) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["k", "h_s", "sampled_s", "computed_s", "complete",
                    *[f"applied_{g}_s" for g in generators], *[f"delay_{g}_s" for g in generators]])
        for s in samples:
            applied = [s.applied_s.get(g) for g in generators]
            w.writerow([s.k, s.h_s, f"{s.sampled_s:.6f}", "" if s.computed_s is None else f"{s.computed_s:.6f}",
                        int(s.complete), *["" if a is None else f"{a:.6f}" for a in applied],
                        *["" if a is None else f"{a - s.sampled_s:.6f}" for a in applied]])


def plot_run(out_dir: Path, t, outputs, output_names, events, title: str, generators,
             band_pu: float = 1e-3) -> list[Path]:
    """pcc.png (f and V at the PCC) and powers.png (P and Q of each generator): the whole run and a zoomed
    panel around each event (``analysis.event_plots``), the settling band of `band_pu` on f and V."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .event_plots import Row, Run, plot_event_figure
    from .verdict import settling_by_event

    out_dir = Path(out_dir)
    t = np.asarray(t, float)
    outputs = np.asarray(outputs, float)
    idx = {n: i for i, n in enumerate(output_names)}
    series = {n: outputs[:, i] for n, i in idx.items()}
    for g in generators:
        series[f"p_{g}_kw"] = outputs[:, idx[f"p_{g}"]] * 1000
        series[f"q_{g}_kvar"] = outputs[:, idx[f"q_{g}"]] * 1000
    f, v = series["f_pcc"], series["v_pcc"]
    settling = settling_by_event(t, f, v, [te for te, _ in events], band_pu) if len(t) else {}
    run = Run(None, t, series, settling_s=settling)
    paths = []
    rows = [Row("f_pcc", "frequency at PCC [p.u.]", band=True, color="tab:blue"),
            Row("v_pcc", "voltage at PCC [p.u.]", band=True, color="tab:red")]
    fig = plot_event_figure(rows, [run], events, title=title, band_pu=band_pu)
    paths.append(out_dir / "pcc.png")
    fig.savefig(paths[-1], dpi=130)
    plt.close(fig)

    rows = [Row([f"p_{g}_kw" for g in generators], "active power P [kW]", labels=list(generators)),
            Row([f"q_{g}_kvar" for g in generators], "reactive power Q [kvar]", labels=list(generators))]
    fig = plot_event_figure(rows, [run], events, title=f"{title}: generator powers", band_pu=band_pu)
    paths.append(out_dir / "powers.png")
    fig.savefig(paths[-1], dpi=130)
    plt.close(fig)
    return paths


def write_run_outputs(result, metrics: dict, out_dir, plot: bool = True) -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    gens = [n[2:] for n in result.output_names if n.startswith("p_")]
    paths = {"timeseries": out / "timeseries.csv", "samples": out / "samples.csv", "summary": out / "summary.json"}
    write_timeseries(paths["timeseries"], result.t_s, result.outputs, result.inputs, result.output_names,
                     result.input_names)
    write_samples(paths["samples"], result.samples, gens)
    (out / "scenario.json").write_text(json.dumps(result.scenario.raw, indent=2, default=str))
    write_json(paths["summary"], metrics)
    if plot and len(result.t_s):
        for p in plot_run(out, result.t_s, result.outputs, result.output_names, result.plant_events,
                          f"{result.scenario.name}: {metrics['verdict']}", gens):
            paths[p.stem] = p
    return paths
