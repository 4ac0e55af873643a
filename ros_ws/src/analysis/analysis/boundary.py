"""The stability boundary traced per reporting period, without a grid (issue 13 item 3), optionally on Dask.

For each h the τ axis [0, τ_max] is scanned at `n_scan` equally spaced delays (a coarse bracket search: it
finds every stable τ interval wider than the scan step; a narrower one can be missed, as by any grid), and each
change of verdict between neighbours is refined by brentq on ρ(h, τ) − 1 to `tol_s`, reusing the scan values as
bracket ends. Several stable intervals at one h are several rows with the same h_s (``interval`` 0, 1, ...);
an h without a stable τ is one row with empty τ values. An interval that starts at τ = 0 has its lower end at
0 (``lower_at_edge``), one that reaches τ_max its upper end there (``upper_at_edge``): not refined.

On the matrix-free path every evaluation starts ARPACK from the previous evaluation's eigenvector (the
previous τ of the same h; the first from a fixed seeded vector, so a result does not depend on which process
computed it or on what it computed before: ARPACK's own random start keeps state between calls). One h is one
task; with `workers`/`scheduler` the tasks run on `analysis.montecarlo.dask_client` (the Monte-Carlo engine)
and the results are put back in h order, so they are identical whatever the number of workers.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .region import _root

__all__ = ["BoundarySettings", "make_evaluator", "boundary_at_h", "trace_boundary", "write_boundary_outputs"]


@dataclass(frozen=True)
class BoundarySettings:
    tau_max_s: float = 1.0
    n_scan: int = 21
    tol_s: float = 1e-4
    seed: int = 0

    def check(self) -> None:
        if not (math.isfinite(self.tau_max_s) and self.tau_max_s > 0):
            raise ValueError(f"--tau-max must be finite and > 0 s (got {self.tau_max_s!r})")
        if self.n_scan < 2:
            raise ValueError(f"--tau-scan must be >= 2 (got {self.n_scan!r})")
        if not (math.isfinite(self.tol_s) and self.tol_s > 0):
            raise ValueError(f"--tol must be finite and > 0 s (got {self.tol_s!r})")


# ----------------------------------------------------------------------------------------------
# evaluators from a small picklable description (built once per process)
# ----------------------------------------------------------------------------------------------

_EVALUATORS: dict[str, object] = {}


def make_evaluator(source: dict):
    """An evaluator with rho(h, τ) (and rho_details on the matrix-free path) from a description:
    {"kind": "case", "case": name, "loads": [...] | None, "controller": "exact" | "paper"},
    {"kind": "model", "path": file, "controller": None | "exact" | "paper"} or
    {"kind": "large", "spec": NetworkSpec field dict, "tie_bias_pu": float | None, "dense_below": int}.
    Cached per process (a Dask worker builds it once for all its tasks)."""
    key = json.dumps(source, sort_keys=True, default=str)
    ev = _EVALUATORS.get(key)
    if ev is not None:
        return ev
    kind = source.get("kind")
    if kind == "case":
        from .microgrid_ncs import build_microgrid_ncs

        mg = build_microgrid_ncs(source.get("case") or "ieee13_microgrid", source.get("loads"))
        ev = mg.evaluator(source.get("controller") or "exact", threads=1)
    elif kind == "model":
        from .model_io import build_evaluator, load_model

        choice = {None: "auto", "exact": "dynamic", "paper": "static"}[source.get("controller")]
        ev = build_evaluator(load_model(source["path"], controller=choice), threads=1)
    elif kind == "large":
        from sim_plant.networked import NetworkSpec

        from .large_ncs import LARGE_DENSE_BELOW, networked_ncs

        spec = dict(source["spec"])
        if spec.get("loads") is not None:
            spec["loads"] = tuple(spec["loads"])
        large = networked_ncs(NetworkSpec(**spec), tie_bias_pu=source.get("tie_bias_pu"))
        ev = large.evaluator(dense_below=int(source.get("dense_below", LARGE_DENSE_BELOW)))
    else:
        raise ValueError(f"unknown evaluator kind {kind!r} (case, model or large)")
    if len(_EVALUATORS) > 4:
        _EVALUATORS.clear()
    _EVALUATORS[key] = ev
    return ev


# ----------------------------------------------------------------------------------------------
# one reporting period
# ----------------------------------------------------------------------------------------------


class _Rho:
    """ρ(h, ·) − 1 at one h with the warm-start chain, the evaluation count and the worst residual."""

    def __init__(self, ev, h: float, seed: int):
        self.ev, self.h = ev, h
        self.matrix_free = getattr(ev, "method", "") == "matrix-free" and hasattr(ev, "rho_details")
        self.v = None
        if self.matrix_free:
            N = ev.lifted_size(h, 0.0)
            self.v = np.random.default_rng(seed).standard_normal(N)
        self.n = 0
        self.max_residual = 0.0
        self.known: dict[float, float] = {}

    def __call__(self, tau: float) -> float:
        tau = float(tau)
        hit = self.known.get(tau)
        if hit is not None:
            return hit
        self.n += 1
        if self.matrix_free:
            d = self.ev.rho_details(self.h, tau, v0=self.v)
            self.v = d.vector
            self.max_residual = max(self.max_residual, d.residual)
            r = d.rho
        else:
            r = float(self.ev.rho(self.h, tau))
        self.known[tau] = r - 1.0
        return r - 1.0


def boundary_at_h(ev, h_s: float, settings: BoundarySettings) -> dict:
    """The stable τ intervals at one h: {"h_s", "intervals": [(lower, upper, lower_at_edge, upper_at_edge)],
    "n_evaluations", "max_residual", "time_s"}."""
    t0 = time.perf_counter()
    h = float(h_s)
    f = _Rho(ev, h, settings.seed)
    taus = np.linspace(0.0, settings.tau_max_s, settings.n_scan)
    stable = np.array([f(t) < 0.0 for t in taus])
    intervals = []
    j, n = 0, taus.size
    while j < n:
        if not stable[j]:
            j += 1
            continue
        k = j
        while k + 1 < n and stable[k + 1]:
            k += 1
        if j == 0:
            low, low_edge = 0.0, True
        else:
            low, low_edge = _root(f, float(taus[j - 1]), float(taus[j]), settings.tol_s), False
        if k == n - 1:
            high, high_edge = float(taus[-1]), True
        else:
            high, high_edge = _root(f, float(taus[k]), float(taus[k + 1]), settings.tol_s), False
        intervals.append((low, high, low_edge, high_edge))
        j = k + 1
    return {"h_s": h, "intervals": intervals, "n_evaluations": f.n,
            "max_residual": f.max_residual if f.matrix_free else None, "time_s": time.perf_counter() - t0}


def describe(source: dict) -> str:
    """A short name of an evaluator description, for titles (the workers' evaluators stay on the workers)."""
    kind = source.get("kind")
    if kind == "large":
        sp = source.get("spec", {})
        return (f"{sp.get('n_microgrids')} networked copies of {sp.get('case') or 'ieee13_microgrid'} "
                f"({sp.get('topology', 'ring')})")
    if kind == "model":
        return str(Path(source.get("path", "")).name)
    return f"{source.get('case') or 'ieee13_microgrid'} ({source.get('controller') or 'exact'} controller)"


def _task(source: dict, h_s: float, settings: dict) -> dict:
    return boundary_at_h(make_evaluator(source), h_s, BoundarySettings(**settings))


# ----------------------------------------------------------------------------------------------
# all reporting periods
# ----------------------------------------------------------------------------------------------


@dataclass
class BoundaryResult:
    source: dict
    h_values: np.ndarray
    settings: BoundarySettings
    rows: list[dict]  # per h, in h order (boundary_at_h's dicts)
    engine: dict
    times_s: dict = field(default_factory=dict)
    model: dict = field(default_factory=dict)

    def table(self) -> list[dict]:
        out = []
        for r in self.rows:
            if not r["intervals"]:
                out.append({"h_s": r["h_s"], "interval": 0, "tau_lower_s": None, "tau_upper_s": None,
                            "lower_at_edge": None, "upper_at_edge": None, "n_evaluations": r["n_evaluations"],
                            "max_residual": r["max_residual"]})
            for i, (lo, hi, le, he) in enumerate(r["intervals"]):
                out.append({"h_s": r["h_s"], "interval": i, "tau_lower_s": lo, "tau_upper_s": hi,
                            "lower_at_edge": le, "upper_at_edge": he, "n_evaluations": r["n_evaluations"],
                            "max_residual": r["max_residual"]})
        return out


class _Progress:
    def __init__(self, total: int, stream=None):
        self.total, self.stream, self.t0 = total, (sys.stderr if stream is None else stream), time.perf_counter()

    def update(self, done: int, evals: int) -> None:
        el = time.perf_counter() - self.t0
        left = f", ~{el / done * (self.total - done):.0f} s left" if 0 < done < self.total else ""
        print(f"boundary: {done}/{self.total} h values, {evals} evaluations, {el:.1f} s{left}", file=self.stream,
              flush=True)


def trace_boundary(source: dict, h_values, settings: BoundarySettings | None = None, *, workers: int | None = None,
                   scheduler: str | None = None, progress: bool = True) -> BoundaryResult:
    """The boundary at every h: in this process (workers and scheduler None) or one task per h on Dask."""
    settings = settings or BoundarySettings()
    settings.check()
    hs = np.asarray(h_values, dtype=float).ravel()
    if hs.size == 0 or not np.all(np.isfinite(hs)) or np.any(hs <= 0):
        raise ValueError("--h: reporting periods must be finite and > 0 s")
    prog = _Progress(hs.size) if progress else None
    t0 = time.perf_counter()
    rows: list[dict | None] = [None] * hs.size
    evals = 0
    sdict = asdict(settings)
    if workers is None and scheduler is None:
        ev = make_evaluator(source)
        t_build = time.perf_counter() - t0
        engine = {"engine": "in-process", "workers": 1}
        for i, h in enumerate(hs):
            rows[i] = boundary_at_h(ev, float(h), settings)
            evals += rows[i]["n_evaluations"]
            if prog:
                prog.update(i + 1, evals)
    else:
        from dask.distributed import as_completed

        from .montecarlo import dask_client, engine_description

        t_build = None
        with dask_client(workers, scheduler) as client:
            engine = engine_description(client)
            futures = [client.submit(_task, source, float(h), sdict, pure=False) for h in hs]
            index = {f.key: i for i, f in enumerate(futures)}
            try:
                for done, fut in enumerate(as_completed(futures, loop=client.loop), start=1):
                    i = index[fut.key]
                    try:
                        rows[i] = fut.result()
                    except Exception as exc:
                        raise RuntimeError(f"boundary at h = {hs[i]:g} s failed on a worker: "
                                           f"{type(exc).__name__}: {exc}") from exc
                    evals += rows[i]["n_evaluations"]
                    if prog:
                        prog.update(done, evals)
            finally:
                for f in futures:
                    if not f.done():
                        f.cancel()
    total = time.perf_counter() - t0
    ev_info = {"name": describe(source)}
    if workers is None and scheduler is None:
        ev_info = {"name": getattr(ev, "name", None) or describe(source), "method": getattr(ev, "method", None),
                   "n": getattr(ev, "n", None)}
    times = {"total": total, "evaluations": int(sum(r["n_evaluations"] for r in rows)),
             "per_h_task_s": [r["time_s"] for r in rows]}
    if t_build is not None:
        times["build_model"] = t_build
    return BoundaryResult(source, hs, settings, rows, engine, times, ev_info)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------------------------
# files
# ----------------------------------------------------------------------------------------------

CSV_FIELDS = ("h_s", "interval", "tau_lower_s", "tau_upper_s", "lower_at_edge", "upper_at_edge", "n_evaluations",
              "max_residual")


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, float):
        return repr(v)  # shortest repr that round-trips: the CSV numbers are the computed ones exactly
    return str(v)


def write_boundary_outputs(result: BoundaryResult, out_dir, plot: bool = True) -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"csv": out / "boundary.csv", "json": out / "boundary.json"}
    with paths["csv"].open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_FIELDS)
        for row in result.table():
            w.writerow([_fmt(row[k]) for k in CSV_FIELDS])
    doc = {"source": result.source, "settings": asdict(result.settings), "h_values_s": result.h_values.tolist(),
           "engine": result.engine, "times_s": result.times_s, "model": result.model,
           "n_evaluations": result.times_s.get("evaluations"),
           "max_residual": max((r["max_residual"] or 0.0 for r in result.rows), default=None),
           "intervals_per_h": [len(r["intervals"]) for r in result.rows]}
    paths["json"].write_text(json.dumps(doc, indent=1, default=str))
    if plot:
        paths["png"] = out / "boundary.png"
        _plot(result, paths["png"])
    return paths


def _plot(result: BoundaryResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 5))
    hs = result.h_values
    dh = (hs[-1] - hs[0]) / max(1, hs.size - 1) if hs.size > 1 else 0.02
    for r in result.rows:
        for lo, hi, _le, _he in r["intervals"]:
            ax.fill_between([r["h_s"] - dh / 2, r["h_s"] + dh / 2], [lo, lo], [hi, hi], color="tab:green",
                            alpha=0.35, lw=0)
    # the boundary curves of the interval that starts lowest at each h
    for which, style in ((0, "-"), (1, "--")):
        pts = [(r["h_s"], r["intervals"][0][which]) for r in result.rows
               if r["intervals"] and not r["intervals"][0][2 + which]]
        if pts:
            x, y = zip(*pts, strict=True)
            ax.plot(x, y, "k" + style, marker=".", label=("lower" if which == 0 else "upper") + " τ boundary")
    ax.set_xlabel("reporting period h (s)")
    ax.set_ylabel("delay τ (s)")
    ax.set_ylim(0, result.settings.tau_max_s)
    name = result.model.get("name") or result.source.get("kind")
    ax.set_title(f"stable region (green), traced boundary: {name}", fontsize=9)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
