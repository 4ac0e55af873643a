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
        cols.append(f"{n}_kw" if n.startswith("p_") else f"{n}_kvar" if n.startswith("q_") else f"{n}_pu")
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


def plot_run(out_dir: Path, t, outputs, output_names, events, title: str, generators) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    idx = {n: i for i, n in enumerate(output_names)}

    def mark(ax):
        for te, name in events:
            ax.axvline(te, color="0.6", lw=0.8, ls="--")
            ax.annotate(name, (te, 1.0), xycoords=("data", "axes fraction"), rotation=90, fontsize=7,
                        va="top", ha="right", color="0.35")

    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    axes[0].plot(t, outputs[:, idx["f_pcc"]], lw=1.0, color="tab:blue")
    axes[0].set_ylabel("f at PCC (p.u.)")
    axes[1].plot(t, outputs[:, idx["v_pcc"]], lw=1.0, color="tab:red")
    axes[1].set_ylabel("V at PCC (p.u.)")
    axes[1].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.ticklabel_format(useOffset=False, axis="y")
        mark(ax)
    axes[0].set_title(title)
    fig.tight_layout()
    paths.append(out_dir / "pcc.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for g in generators:
        axes[0].plot(t, outputs[:, idx[f"p_{g}"]] * 1000, lw=1.0, label=g)
        axes[1].plot(t, outputs[:, idx[f"q_{g}"]] * 1000, lw=1.0, label=g)
    axes[0].set_ylabel("P (kW)")
    axes[1].set_ylabel("Q (kvar)")
    axes[1].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        mark(ax)
    axes[0].set_title(title + ": generator powers")
    fig.tight_layout()
    paths.append(out_dir / "powers.png")
    fig.savefig(paths[-1], dpi=120)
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
