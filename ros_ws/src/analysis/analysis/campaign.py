"""Test campaigns: a controller run through a matrix of cyber conditions, predicted against observed stability.

A campaign file names base scenarios and a matrix of cyber conditions (reporting period h, loop delay τ and
its jitter, Bernoulli packet loss on a leg, periodic denial of service). Every cell of the product is

* **predicted** by the analyser at the base scenario's initial operating point (its ``loads``; the base's
  own events are not used: a cell tests the stability of one operating point):
  constant delay, no loss -> ρ of the exact lifted map (`analysis.ncs`); jitter and/or loss -> ρ₂, mean-square
  stability (`analysis.mean_square`); periodic DoS at a constant delay -> ρ of the DoS period's map
  (`analysis.dos.periodic_rho`). Stable iff the radius < 1. With it goes the cell's distance to the
  analytic boundary: the smallest relative change of h alone, of τ alone, or of both together that reaches
  it (`analysis.distance`), so that cells near the boundary, where a finite run cannot be expected to agree,
  are marked;
* **observed** in a run of the scenario with that cyber link, after a kick of the MGC integrators at
  ``kick_at_s``: through the ROS 2 graph (``runner: ros``, each run its own `mgncs run` in lockstep and
  recorded to MCAP) or the offline hybrid simulator (``runner: offline``), the verdict by the rule of
  `analysis.verdict` (growth of the PCC deviations after the last disturbance) and the settling time.

The delay is the whole loop delay on the downlink (commands take effect τ after sampling) with an ideal
uplink, as in the analyser's model; loss is Bernoulli on ``loss_leg``; DoS denies ``on_samples`` samples on
both legs every ``on_samples + off_samples`` periods (`analysis.dos.dos_windows`).

Cells run in parallel on the Dask engine of the Monte-Carlo runs (`analysis.montecarlo.dask_client`). A cell
builds its own evaluators (no warm start shared between cells) and lockstep runs are deterministic, so the
table does not depend on the number of workers.
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import yaml

__all__ = ["CampaignError", "CampaignSpec", "Cell", "load_campaign", "parse_campaign", "run_campaign",
           "write_outputs", "builtin_campaigns", "NEAR_BOUNDARY"]

NEAR_BOUNDARY = 0.02  # cells nearer than this relative change to the analytic boundary are marked, not judged
MARGIN_SEARCH = 0.5  # the distance to the boundary is searched up to this relative change ("> 50 %" beyond)
RUNNERS = ("ros", "offline")
LEGS = {"up": "uplink", "down": "downlink", "both": "both"}
TOP_KEYS = {"name", "description", "scenarios", "duration_s", "kick_pu", "kick_at_s", "runner", "matrix",
            "ros", "near_boundary", "cell_timeout_s", "controller", "mgc_pi"}
CONTROLLER_KEYS = {"external", "command", "join_timeout_s"}
MATRIX_KEYS = {"h_s", "delay_s", "jitter_std_s", "loss", "loss_leg", "dos"}
ROS_KEYS = {"rate", "args"}


class CampaignError(ValueError):
    """A problem in a campaign file: names the field and the value."""

    def __init__(self, path: str, message: str):
        super().__init__(f"{path}: {message}")
        self.path = path


@dataclass(frozen=True)
class Dos:
    on_samples: int
    off_samples: int

    def label(self) -> str:
        return f"{self.on_samples}/{self.on_samples + self.off_samples}"


@dataclass(frozen=True)
class Cell:
    index: int
    scenario: str
    h_s: float
    delay_s: float
    jitter_std_s: float
    loss: float
    loss_leg: str
    dos: Dos | None

    @property
    def cell_id(self) -> str:
        return f"c{self.index:03d}"

    def describe(self) -> str:
        parts = [self.scenario, f"h={self.h_s:g}s", f"tau={self.delay_s:g}s"]
        if self.jitter_std_s:
            parts.append(f"sd={self.jitter_std_s:g}s")
        if self.loss:
            parts.append(f"loss={self.loss:g}({self.loss_leg})")
        if self.dos:
            parts.append(f"dos={self.dos.label()}")
        return " ".join(parts)


@dataclass(frozen=True)
class CampaignSpec:
    name: str
    description: str
    scenarios: tuple[str, ...]
    duration_s: float
    kick_pu: float
    kick_at_s: float
    runner: str
    cells: tuple[Cell, ...]
    ros_rate: float | None = None
    ros_args: tuple[str, ...] = ()
    near_boundary: float = NEAR_BOUNDARY
    cell_timeout_s: float = 600.0
    external: tuple[str, ...] = ()  # nodes replaced by the user's implementation (`mgncs run --external`)
    external_command: tuple[str, ...] = ()  # how to start it; "{contract}" is replaced by the run's contract.json
    join_timeout_s: float = 60.0
    mgc_pi: dict | None = None  # the controller's PI tuning (mgc.pi of every cell), for the runs and the analyser
    source: str = "<dict>"
    raw: dict = field(default_factory=dict, compare=False)


# --------------------------------------------------------------------------------------------- parsing
def _num(path: str, v: Any, *, positive=False, nonneg=False, at_most: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise CampaignError(path, f"expected a finite number, got {v!r}")
    v = float(v)
    if positive and not v > 0:
        raise CampaignError(path, f"must be > 0, got {v:g}")
    if nonneg and v < 0:
        raise CampaignError(path, f"must be >= 0, got {v:g}")
    if at_most is not None and v > at_most:
        raise CampaignError(path, f"must be <= {at_most:g}, got {v:g}")
    return v


def _list(path: str, v: Any, default: list | None = None) -> list:
    if v is None and default is not None:
        return default
    if not isinstance(v, list) or not v:
        raise CampaignError(path, f"expected a non-empty list, got {v!r}")
    return v


def _mapping(path: str, v: Any, allowed: set[str]) -> dict:
    if not isinstance(v, dict):
        raise CampaignError(path, f"expected a mapping, got {type(v).__name__}")
    unknown = sorted(set(v) - allowed)
    if unknown:
        raise CampaignError(f"{path}.{unknown[0]}" if path else unknown[0],
                            f"unknown field (known: {', '.join(sorted(allowed))})")
    return v


def _dos(path: str, v: Any) -> Dos | None:
    if v is None:
        return None
    d = _mapping(path, v, {"on_samples", "off_samples"})
    out = []
    for key in ("on_samples", "off_samples"):
        x = d.get(key)
        if isinstance(x, bool) or not isinstance(x, int) or x < (1 if key == "on_samples" else 0):
            raise CampaignError(f"{path}.{key}", f"expected an integer >= {1 if key == 'on_samples' else 0}, got {x!r}")
        out.append(x)
    return Dos(*out)


def parse_campaign(data: Any, source: str = "<dict>") -> CampaignSpec:
    from .scenario import ScenarioError, load_scenario, require_single_microgrid

    top = _mapping("", data, TOP_KEYS)
    if "name" not in top:
        raise CampaignError("name", "missing required field")
    if "matrix" not in top:
        raise CampaignError("matrix", "missing required field")
    scenarios = [str(s) for s in _list("scenarios", top.get("scenarios"), ["restoration"])]
    for i, s in enumerate(scenarios):
        try:
            require_single_microgrid(load_scenario(_resolve(s, source)), "a campaign")
        except (ScenarioError, FileNotFoundError, ValueError) as exc:
            raise CampaignError(f"scenarios[{i}]", f"{s!r}: {exc}") from None
    duration = _num("duration_s", top.get("duration_s", 60.0), positive=True)
    kick_at = _num("kick_at_s", top.get("kick_at_s", 0.0), nonneg=True)
    if kick_at >= duration:
        raise CampaignError("kick_at_s", f"must be before the end of a run (duration_s = {duration:g}), "
                            f"got {kick_at:g}")
    runner = top.get("runner", "ros")
    if runner not in RUNNERS:
        raise CampaignError("runner", f"expected one of {', '.join(RUNNERS)}, got {runner!r}")
    ros = _mapping("ros", top.get("ros", {}) or {}, ROS_KEYS)
    rate = None if ros.get("rate") is None else _num("ros.rate", ros["rate"], positive=True)
    args = ros.get("args", []) or []
    if not isinstance(args, list) or not all(isinstance(a, str) for a in args):
        raise CampaignError("ros.args", f"expected a list of strings (extra `mgncs run` options), got {args!r}")
    m = _mapping("matrix", top["matrix"], MATRIX_KEYS)
    hs = [_num(f"matrix.h_s[{i}]", v, positive=True) for i, v in enumerate(_list("matrix.h_s", m.get("h_s")))]
    taus = [_num(f"matrix.delay_s[{i}]", v, nonneg=True)
            for i, v in enumerate(_list("matrix.delay_s", m.get("delay_s")))]
    sds = [_num(f"matrix.jitter_std_s[{i}]", v, nonneg=True)
           for i, v in enumerate(_list("matrix.jitter_std_s", m.get("jitter_std_s"), [0.0]))]
    losses = [_num(f"matrix.loss[{i}]", v, nonneg=True, at_most=1.0)
              for i, v in enumerate(_list("matrix.loss", m.get("loss"), [0.0]))]
    leg = m.get("loss_leg", "up")
    if leg not in LEGS:
        raise CampaignError("matrix.loss_leg", f"expected one of {', '.join(LEGS)}, got {leg!r}")
    doses = [_dos(f"matrix.dos[{i}]", v) for i, v in enumerate(_list("matrix.dos", m.get("dos"), [None]))]
    cells = []
    for k, (sc, h, tau, sd, p, dos) in enumerate(itertools.product(scenarios, hs, taus, sds, losses, doses)):
        if dos is not None and (sd > 0 or p > 0):
            raise CampaignError("matrix.dos", "periodic DoS is analysed at a constant delay without loss: "
                                "combine it only with jitter_std_s 0 and loss 0 (use separate campaigns)")
        cells.append(Cell(k, sc, h, tau, sd, p, leg, dos))
    external, command, join = _controller(top.get("controller", "ours"), runner)
    mgc_pi = None
    if top.get("mgc_pi") is not None:
        from .scenario import PI_GAINS

        pi = _mapping("mgc_pi", top["mgc_pi"], set(PI_GAINS))
        missing = [g for g in PI_GAINS if g not in pi]
        if missing:
            raise CampaignError(f"mgc_pi.{missing[0]}", f"missing (give all of {', '.join(PI_GAINS)})")
        mgc_pi = {g: _num(f"mgc_pi.{g}", pi[g], nonneg=True) for g in PI_GAINS}
    nb = _num("near_boundary", top.get("near_boundary", NEAR_BOUNDARY), positive=True, at_most=0.5)
    timeout = _num("cell_timeout_s", top.get("cell_timeout_s", 600.0), positive=True)
    return CampaignSpec(name=str(top["name"]), description=str(top.get("description", "")).strip(),
                        scenarios=tuple(scenarios), duration_s=duration,
                        kick_pu=_num("kick_pu", top.get("kick_pu", 1e-3), positive=True), kick_at_s=kick_at,
                        runner=runner, cells=tuple(cells), ros_rate=rate, ros_args=tuple(args), near_boundary=nb,
                        cell_timeout_s=timeout, external=external, external_command=command, join_timeout_s=join,
                        mgc_pi=mgc_pi, source=source, raw=copy.deepcopy(data))


def _controller(v: Any, runner: str) -> tuple[tuple[str, ...], tuple[str, ...], float]:
    """controller: ours (default) or {external: [mgc, ...], command: [...], join_timeout_s: S}."""
    if v in (None, "ours"):
        return (), (), 60.0
    d = _mapping("controller", v, CONTROLLER_KEYS)
    names = d.get("external")
    if isinstance(names, str):
        names = [names]
    if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names):
        raise CampaignError("controller.external", f"expected node names (e.g. [mgc]), got {names!r}")
    cmd = d.get("command")
    if not isinstance(cmd, list) or not cmd or not all(isinstance(a, str) for a in cmd):
        raise CampaignError("controller.command", f"expected the command that starts the external node as a list "
                            f"of strings, got {cmd!r}")
    if runner != "ros":
        raise CampaignError("controller", "an external controller needs runner: ros (the offline simulator runs ours)")
    join = _num("controller.join_timeout_s", d.get("join_timeout_s", 60.0), positive=True)
    return tuple(names), tuple(cmd), join


def _resolve(scenario: str, source: str) -> str:
    """A scenario path relative to the campaign file's folder, else a built-in name or a path as given."""
    if source not in ("<dict>",) and scenario.endswith((".yaml", ".yml")):
        p = Path(source).parent / scenario
        if p.exists():
            return str(p)
    return scenario


def builtin_campaigns() -> list[str]:
    from importlib import resources

    folder = resources.files("analysis").joinpath("campaigns")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def load_campaign(name_or_path: str | Path) -> CampaignSpec:
    from importlib import resources

    p = Path(name_or_path)
    if not p.exists() and str(name_or_path) in builtin_campaigns():
        p = Path(str(resources.files("analysis").joinpath("campaigns", f"{name_or_path}.yaml")))
    if not p.exists():
        raise CampaignError("campaign", f"no such file or built-in campaign {str(name_or_path)!r} "
                            f"(built-in: {', '.join(builtin_campaigns())})")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise CampaignError(str(p), f"not valid YAML ({exc})") from None
    return parse_campaign(data, str(p))


# --------------------------------------------------------------------------------------------- one cell
def cell_scenario(spec: CampaignSpec, cell: Cell) -> dict:
    """The scenario (as its YAML mapping) a cell runs: the base's case and loads, the cell's link, a kick."""
    from .scenario import load_scenario

    base = load_scenario(_resolve(cell.scenario, spec.source))
    raw = copy.deepcopy(base.raw) if isinstance(base.raw, dict) else {}
    down: dict = {"delay_s": cell.delay_s}
    if cell.jitter_std_s > 0:
        down.update(delay_kind="normal", delay_std_s=cell.jitter_std_s)
    up: dict = {"delay_s": 0.0}
    if cell.loss > 0:
        for leg, d in (("up", up), ("down", down)):
            if cell.loss_leg in (leg, "both"):
                d["loss_probability"] = cell.loss
    if cell.dos is not None:
        from .dos import dos_windows

        wins = [{"start_s": w.start_s, "end_s": w.end_s, "loss": True}
                for w in dos_windows(cell.h_s, cell.dos.off_samples, cell.dos.on_samples, spec.duration_s)
                if w.start_s < spec.duration_s]
        up["dos"], down["dos"] = wins, copy.deepcopy(wins)
    keep = {k: copy.deepcopy(raw[k]) for k in ("case", "loads", "dt_s", "mgc", "lc", "plant_model") if k in raw}
    if spec.mgc_pi is not None:
        keep["mgc"] = {**(keep.get("mgc") or {}), "pi": dict(spec.mgc_pi)}
    return {"name": f"{spec.name}_{cell.cell_id}", "description": f"campaign {spec.name}: {cell.describe()}",
            **keep, "duration_s": spec.duration_s, "record_interval_s": raw.get("dt_s", 0.02),
            "seed": int(base.seed) + cell.index,
            "cyber": {"h_s": cell.h_s, "up": up, "down": down, "reorder": "drop_stale"},
            "events": [],
            "perturbations": [{"at_s": spec.kick_at_s, "kind": "integrator_kick", "delta_f_pu": spec.kick_pu,
                               "delta_v_pu": spec.kick_pu}]}


@lru_cache(maxsize=8)
def _ncs(case: str, loads: tuple[str, ...] | None):
    """The linearised closed loop of a base scenario's initial point (per process: dask workers reuse it)."""
    from .microgrid_ncs import build_microgrid_ncs

    return build_microgrid_ncs(case, None if loads is None else list(loads))


def _radius_function(spec: CampaignSpec, cell: Cell):
    """(method, analyser) for a cell (module docstring): an evaluator with ``rho(h, tau)`` or that function."""
    from dataclasses import replace

    from .scenario import load_scenario

    base = load_scenario(_resolve(cell.scenario, spec.source))
    ncs = _ncs(base.case, None if base.loads is None else tuple(base.loads))
    pi = spec.mgc_pi if spec.mgc_pi is not None else base.mgc_pi
    if pi is not None:  # the tuning the runs use (the campaign's, else the base scenario's mgc.pi)
        ncs = replace(ncs, params=replace(ncs.params, **pi))
    ev = ncs.evaluator("exact")
    if cell.dos is not None:
        from .dos import dos_maps, periodic_rho

        dos = cell.dos
        return "periodic DoS (exact)", lambda h, t: periodic_rho(dos_maps(ev, h, t), dos.off_samples, dos.on_samples)
    if cell.jitter_std_s > 0 or cell.loss > 0:
        from .mean_square import LossModel, MeanSquareEvaluator

        loss = LossModel.bernoulli(cell.loss, LEGS[cell.loss_leg]) if cell.loss > 0 else None
        jitter = "constant" if cell.jitter_std_s == 0 else f"normal:{cell.jitter_std_s!r}"
        # A fresh evaluator per point, with ARPACK at 1e-10 (values within 1e-3 of 1 are refined to machine
        # precision): the warm start from a neighbouring point made some ARPACK runs take minutes.
        return "mean square", lambda h, t: MeanSquareEvaluator(ev, jitter, loss, tol=1e-10).rho(h, t)
    return "constant delay (exact)", ev


def predict(spec: CampaignSpec, cell: Cell) -> dict:
    """The analyser's verdict for a cell, and whether the analytic boundary passes within ``near_boundary``.

    Near the boundary: the verdict changes at one of the six points h(1 ± r), τ(1 ± r) and (1 ± r)(h, τ),
    r = near_boundary (the three lines of `analysis.distance`; a boundary that enters and leaves the
    neighbourhood between them is not seen). For constant-delay cells the distance itself is given too
    (`analysis.distance`, searched up to ±MARGIN_SEARCH): cheap there, while a mean-square search would cost
    minutes per cell and is not needed for the judgement."""
    method, fun = _radius_function(spec, cell)
    rho = getattr(fun, "rho", fun)
    h, tau, r = cell.h_s, cell.delay_s, spec.near_boundary
    rho0 = float(rho(h, tau))
    stable = rho0 < 1.0
    pts = [(h * (1 + s), tau) for s in (r, -r)] + [(h, tau * (1 + s)) for s in (r, -r)]
    pts += [(h * (1 + s), tau * (1 + s)) for s in (r, -r)]
    around = [(ph, pt, float(rho(ph, pt))) for ph, pt in pts if tau > 0 or pt == tau]
    near = any((v < 1.0) != stable for _, _, v in around)
    out = {"method": method, "radius": rho0, "stable": bool(stable), "near": near,
           "neighbours": [{"h_s": a, "tau_s": b, "radius": v} for a, b, v in around],
           "margin": None, "margin_line": None}
    if method.startswith("constant delay"):
        from .distance import distance_to_instability

        dist = distance_to_instability(fun, h, tau, factor_min=1 - MARGIN_SEARCH, factor_max=1 + MARGIN_SEARCH,
                                       n_scan=8, rel_tol=1e-4)
        nearest = dist.get("nearest")
        out["margin"] = MARGIN_SEARCH if nearest is None else abs(float(nearest["relative_change"]))
        out["margin_line"] = ">" if nearest is None else nearest["line"]
    return out


def _observe_offline(sc_dict: dict, cell_dir: Path) -> dict:
    from .hybrid import run_scenario
    from .run_outputs import write_run_outputs
    from .scenario import parse_scenario
    from .verdict import run_metrics

    sc = parse_scenario(sc_dict, f"campaign cell {sc_dict['name']}")
    res = run_scenario(sc)
    metrics = run_metrics(res)
    write_run_outputs(res, metrics, cell_dir, plot=False)
    return metrics


def _observe_ros(spec: CampaignSpec, sc_dict: dict, cell_dir: Path) -> dict:
    """`mgncs run` of the cell (lockstep, recorded); with an external controller, the user's command is started
    once the run has written its contract.json, in the run's domain (docs/participant_contract.md)."""
    cell_dir.mkdir(parents=True, exist_ok=True)
    sc_path = cell_dir.parent / f"{cell_dir.name}.yaml"
    sc_path.write_text(yaml.safe_dump(sc_dict, sort_keys=False))
    cmd = [sys.executable, "-m", "analysis.cli", "run", str(sc_path), "--out", str(cell_dir), "--no-plot",
           *(["--rate", f"{spec.ros_rate:g}"] if spec.ros_rate else []), *spec.ros_args]
    if spec.external:
        cmd += ["--external", ",".join(spec.external), "--join-timeout-s", f"{spec.join_timeout_s:g}"]
    log = cell_dir.parent / f"{cell_dir.name}.log"
    ext = None
    t0 = time.monotonic()
    with open(log, "w") as fh:
        run = subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            if spec.external:
                ext = _start_external(spec, cell_dir, run, t0)
            run.wait(timeout=max(1.0, spec.cell_timeout_s - (time.monotonic() - t0)))
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"`mgncs run` did not finish within cell_timeout_s = {spec.cell_timeout_s:g} s "
                               f"(log: {log})") from None
        finally:
            for p in (run, ext):
                if p is not None and p.poll() is None:
                    p.terminate()
                    try:
                        p.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        p.kill()
    summary = cell_dir / "summary.json"
    if not summary.exists():
        raise RuntimeError(f"`mgncs run` exited {run.returncode} without a summary (log: {log})")
    metrics = json.loads(summary.read_text())
    status = metrics.get("ros", {}).get("status")
    if status not in ("completed", "diverged"):
        raise RuntimeError(f"`mgncs run` ended {status!r}: {metrics.get('ros', {}).get('message')} (log: {log})")
    return metrics


def _start_external(spec: CampaignSpec, cell_dir: Path, run: subprocess.Popen, t0: float) -> subprocess.Popen:
    contract = cell_dir / "contract.json"
    while not contract.exists():
        if run.poll() is not None:
            raise RuntimeError(f"`mgncs run` ended (exit {run.returncode}) before writing {contract}")
        if time.monotonic() - t0 > spec.join_timeout_s:
            raise RuntimeError(f"no {contract} after {spec.join_timeout_s:g} s")
        time.sleep(0.1)
    data = json.loads(contract.read_text())
    ros = data["ros"]
    env = {**os.environ, "ROS_DOMAIN_ID": str(ros["domain_id"]),
           "RMW_IMPLEMENTATION": ros.get("rmw_implementation") or "rmw_fastrtps_cpp"}
    if ros.get("automatic_discovery_range"):
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = ros["automatic_discovery_range"]
    # "{python}": this Python; "{contract}": the run's contract.json; a relative path that exists beside the
    # campaign file is taken from there (else from the current directory)
    here = Path(spec.source).parent if spec.source != "<dict>" else None
    argv = []
    for a in spec.external_command:
        a = sys.executable if a == "{python}" else a.replace("{contract}", str(contract))
        if here is not None and not Path(a).is_absolute() and (here / a).exists():
            a = str(here / a)
        argv.append(a)
    with open(cell_dir.parent / f"{cell_dir.name}.external.log", "w") as fh:
        return subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)


def run_cell(spec: CampaignSpec, cell: Cell, out_dir: str) -> dict:
    """Predict and observe one cell; returns its table row (JSON-ready)."""
    t0 = time.perf_counter()
    pred = predict(spec, cell)
    t_pred = time.perf_counter() - t0
    sc_dict = cell_scenario(spec, cell)
    cell_dir = Path(out_dir) / "cells" / cell.cell_id
    t1 = time.perf_counter()
    metrics = _observe_offline(sc_dict, cell_dir) if spec.runner == "offline" else _observe_ros(spec, sc_dict,
                                                                                                cell_dir)
    t_run = time.perf_counter() - t1
    detail = metrics.get("verdict_detail", {})
    observed_stable = metrics["verdict"] == "stable"
    settle = _settling_after_kick(cell_dir, spec)
    margin, near = pred["margin"], pred["near"]
    ros = metrics.get("ros", {})
    tau_stats = (ros.get("achieved_tau_s") or metrics.get("cyber", {}).get("achieved_delay_s") or {})
    losses = ros.get("losses") or {}
    return {
        "cell": cell.cell_id, "scenario": cell.scenario, "h_s": cell.h_s, "delay_s": cell.delay_s,
        "jitter_std_s": cell.jitter_std_s, "loss": cell.loss, "loss_leg": cell.loss_leg,
        "dos": None if cell.dos is None else cell.dos.label(),
        "predicted_method": pred["method"], "predicted_radius": pred["radius"],
        "predicted": "stable" if pred["stable"] else "unstable",
        "margin": margin, "margin_line": pred["margin_line"],
        "observed": "stable" if observed_stable else "unstable",
        "sigma_per_s": detail.get("sigma_per_s"), "observed_reason": detail.get("reason"),
        "settling_s": settle,
        "achieved_tau_mean_s": tau_stats.get("mean"), "lost_up": losses.get("up"), "lost_down": losses.get("down"),
        "agree": pred["stable"] == observed_stable, "near_boundary": near,
        "judged": not near,
        "run_dir": str(Path("cells") / cell.cell_id),
        "recording": str(Path("cells") / cell.cell_id / "run.mcap") if (cell_dir / "run.mcap").exists() else None,
        "predict_wall_s": t_pred, "run_wall_s": t_run,
    }


SETTLING_FRACTION = 0.05  # settling: the PCC deviation stays within 5 % of its peak after the kick


def _settling_after_kick(cell_dir: Path, spec: CampaignSpec) -> float | None:
    """Time after the kick from which max(|f - 1|, |V - 1|) at the PCC stays within SETTLING_FRACTION of its peak
    after the kick (None: not by the end of the run). Relative, because the kick is small: a fixed band of
    0.001 p.u. would call every response settled at once."""
    ts = cell_dir / "timeseries.csv"
    if not ts.exists():
        return None
    with open(ts) as fh:
        header = fh.readline().strip().split(",")
    data = np.loadtxt(ts, delimiter=",", skiprows=1, ndmin=2)
    cols = {n: i for i, n in enumerate(header)}
    t = data[:, cols["t_s"]]
    dev = np.maximum(np.abs(data[:, cols["f_pcc_pu"]] - 1.0), np.abs(data[:, cols["v_pcc_pu"]] - 1.0))
    sel = t >= spec.kick_at_s
    t, dev = t[sel], dev[sel]
    if t.size == 0 or not np.all(np.isfinite(dev)):
        return None
    outside = np.flatnonzero(dev > SETTLING_FRACTION * dev.max())
    if outside.size == 0 or outside[-1] == t.size - 1:
        return None if outside.size else 0.0
    return float(t[outside[-1] + 1] - spec.kick_at_s)


# --------------------------------------------------------------------------------------------- the campaign
def run_campaign(spec: CampaignSpec, out_dir: str | Path, *, workers: int | None = None, scheduler: str | None = None,
                 connect_timeout_s: float | None = None, progress: bool = True) -> dict:
    """Every cell on the Dask engine; the rows in cell order, with the engine and the wall time."""
    from dask.distributed import as_completed

    from .montecarlo import DEFAULT_CONNECT_TIMEOUT_S, Progress, dask_client, engine_description

    out = Path(out_dir)
    (out / "cells").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows: list[dict | None] = [None] * len(spec.cells)
    timeout = DEFAULT_CONNECT_TIMEOUT_S if connect_timeout_s is None else connect_timeout_s
    with dask_client(workers, scheduler, timeout) as client:
        engine = engine_description(client)
        bar = Progress(len(spec.cells), label="cells", prefix="campaign") if progress else None
        futures = [client.submit(run_cell, spec, c, str(out), pure=False) for c in spec.cells]
        index = {f.key: i for i, f in enumerate(futures)}
        done = 0
        try:
            for fut in as_completed(futures, loop=client.loop):
                i = index[fut.key]
                try:
                    rows[i] = fut.result()
                except Exception as exc:
                    c = spec.cells[i]
                    raise RuntimeError(f"cell {c.cell_id} ({c.describe()}) failed: {type(exc).__name__}: {exc}"
                                       ) from exc
                done += 1
                if bar is not None:
                    bar.update(done)
        finally:
            for f in futures:
                if not f.done():
                    f.cancel()
    wall = time.perf_counter() - t0
    judged = [r for r in rows if r["judged"]]
    return {"campaign": spec.name, "description": spec.description, "source": spec.source, "runner": spec.runner,
            "duration_s": spec.duration_s, "kick_pu": spec.kick_pu, "near_boundary": spec.near_boundary,
            "engine": engine, "wall_s": wall, "cells": rows,
            "counts": {"cells": len(rows), "judged": len(judged),
                       "agree_judged": sum(r["agree"] for r in judged),
                       "near_boundary": sum(r["near_boundary"] for r in rows),
                       "agree_all": sum(r["agree"] for r in rows)}}


TABLE_COLUMNS = ("cell", "scenario", "h_s", "delay_s", "jitter_std_s", "loss", "loss_leg", "dos", "predicted_method",
                 "predicted_radius", "predicted", "margin", "margin_line", "observed", "sigma_per_s", "settling_s",
                 "achieved_tau_mean_s", "lost_up", "lost_down", "agree", "near_boundary", "judged", "recording")


def table_rows(result: dict) -> list[list[str]]:
    """The table as strings (what campaign.csv holds; equal for equal campaigns whatever the engine)."""
    def fmt(v) -> str:
        if v is None:
            return ""
        if isinstance(v, bool):
            return "yes" if v else "no"
        if isinstance(v, float):
            return repr(v)
        return str(v)

    return [[fmt(r[c]) for c in TABLE_COLUMNS] for r in result["cells"]]


def write_outputs(result: dict, out_dir: str | Path, plot: bool = True) -> dict[str, Path]:
    import csv

    out = Path(out_dir)
    paths = {"table": out / "campaign.csv", "json": out / "campaign.json", "html": out / "index.html"}
    with open(paths["table"], "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TABLE_COLUMNS)
        w.writerows(table_rows(result))
    paths["json"].write_text(json.dumps(result, indent=2, default=_json_default))
    if plot:
        paths["plot"] = out / "campaign.png"
        plot_campaign(result, paths["plot"])
    paths["html"].write_text(html_page(result, "campaign.png" if plot else None))
    return paths


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return str(o)
    raise TypeError(type(o).__name__)


def _panels(rows: list[dict]) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = {}
    for r in rows:
        out.setdefault((r["scenario"], r["jitter_std_s"], r["loss"], r["dos"]), []).append(r)
    return out


def plot_campaign(result: dict, path: Path) -> None:
    """One panel per (scenario, jitter, loss, DoS): the cells in the (h, τ) plane, marker = observed verdict,
    colour = agreement with the prediction (grey: within the near-boundary band, not judged)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = _panels(result["cells"])
    n = len(panels)
    cols = min(n, 3)
    nrows = math.ceil(n / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.6 * cols, 3.9 * nrows), squeeze=False)
    for ax, ((sc, sd, p, dos), rows) in zip(axes.flat, panels.items(), strict=False):
        for r in rows:
            colour = "0.6" if not r["judged"] else ("tab:green" if r["agree"] else "tab:red")
            marker = "o" if r["observed"] == "stable" else "X"
            ax.scatter(r["h_s"], r["delay_s"], s=110, marker=marker, c=colour, edgecolors="k", linewidths=0.6,
                       zorder=3)
            ax.annotate(f"{r['predicted_radius']:.3f}", (r["h_s"], r["delay_s"]), textcoords="offset points",
                        xytext=(0, 9), ha="center", fontsize=7)
        title = f"{sc}: sd {sd:g} s, loss {p:g}" + (f", DoS {dos}" if dos else "")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("reporting period h (s)")
        ax.set_ylabel("loop delay tau (s)")
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], marker="o", ls="", mfc="w", mec="k", label="observed stable"),
               Line2D([], [], marker="X", ls="", mfc="w", mec="k", label="observed unstable"),
               Line2D([], [], marker="s", ls="", mfc="tab:green", mec="k", label="agrees with prediction"),
               Line2D([], [], marker="s", ls="", mfc="tab:red", mec="k", label="disagrees"),
               Line2D([], [], marker="s", ls="", mfc="0.6", mec="k", label="near the boundary (not judged)")]
    fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=8, frameon=False)
    c = result["counts"]
    fig.suptitle(f"campaign {result['campaign']}: {c['agree_judged']}/{c['judged']} judged cells agree "
                 f"(numbers: predicted radius)", fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def html_page(result: dict, plot_name: str | None) -> str:
    import html

    c = result["counts"]
    eng = result["engine"]
    head = ("<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in TABLE_COLUMNS if h != "recording")
            + "<th>run</th></tr>")
    body = []
    for r, row in zip(result["cells"], table_rows(result), strict=True):
        cls = "near" if not r["judged"] else ("ok" if r["agree"] else "bad")
        cells = "".join(f"<td>{html.escape(v)}</td>" for h, v in zip(TABLE_COLUMNS, row, strict=True)
                        if h != "recording")
        link = f"<a href='{html.escape(r['run_dir'])}/summary.json'>summary</a>"
        if r["recording"]:
            link += f" <a href='{html.escape(r['recording'])}'>mcap</a>"
        body.append(f"<tr class='{cls}'>{cells}<td>{link}</td></tr>")
    img = f"<p><img src='{plot_name}' alt='cells in the (h, tau) plane'></p>" if plot_name else ""
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>campaign {html.escape(result['campaign'])}</title>
<style>body{{font-family:sans-serif;margin:1.5em}} table{{border-collapse:collapse;font-size:12px}}
td,th{{border:1px solid #ccc;padding:2px 6px;text-align:right}} tr.ok td{{background:#e7f6e7}}
tr.bad td{{background:#f9d6d5}} tr.near td{{background:#eee}} img{{max-width:100%}}</style></head><body>
<h1>Campaign {html.escape(result['campaign'])}</h1>
<p>{html.escape(result.get('description', ''))}</p>
<p><b>{c['agree_judged']} of {c['judged']}</b> cells at least {result['near_boundary'] * 100:g} % from the analytic
boundary agree (predicted against observed); {c['near_boundary']} cells are nearer (grey, not judged).
{c['cells']} cells, runner {html.escape(result['runner'])},
{result['duration_s']:g} s per run, {eng['workers']} Dask worker(s), {result['wall_s']:.1f} s wall.</p>
{img}
<table>{head}{''.join(body)}</table>
<p>radius: rho (constant delay, DoS period) or rho2 (mean square); near_boundary: the verdict changes within
{result['near_boundary'] * 100:g} % of h, tau or both; margin (constant-delay cells): the smallest relative change of h,
tau or both that reaches the boundary (analysis.distance; 0.5 with line "&gt;": none within 50 %).</p>
</body></html>
"""


OUT_MARKERS = ("campaign.yaml", "campaign.json")


def prepare_out_dir(out: Path, log=print) -> None:
    """An existing campaign directory is moved aside to ``<out>.previous`` (replacing an older one), as `mgncs
    run` does with run directories; a non-empty directory that holds no campaign is never touched."""
    import shutil

    if out.exists() and not out.is_dir():
        raise CampaignError("--out", f"{out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not any((out / m).exists() for m in OUT_MARKERS):
            raise CampaignError("--out", f"{out} is not empty and holds no campaign ({', '.join(OUT_MARKERS)}); "
                                "choose an empty or new directory")
        aside = out.with_name(out.name + ".previous")
        if aside.exists():
            shutil.rmtree(aside)
        out.rename(aside)
        log(f"mgncs campaign: {out} held a campaign: moved it to {aside}")
    out.mkdir(parents=True, exist_ok=True)


def run_and_write(spec: CampaignSpec, out_dir: str | Path, *, workers=None, scheduler=None, connect_timeout_s=None,
                  progress=True, plot=True, log=print) -> tuple[dict, dict[str, Path]]:
    out = Path(out_dir)
    prepare_out_dir(out, log)
    (out / "campaign.yaml").write_text(yaml.safe_dump(spec.raw, sort_keys=False))
    result = run_campaign(spec, out, workers=workers, scheduler=scheduler, connect_timeout_s=connect_timeout_s,
                          progress=progress)
    return result, write_outputs(result, out, plot=plot)

