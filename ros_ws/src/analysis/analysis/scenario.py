"""Scenario files: what a time-domain run does (case, cyber phases, events, perturbations, length).

YAML, validated on load; errors name the field path and the value. Used by the offline hybrid
simulator (``mgncs simulate``) and by the ROS launcher (``mgncs run``).

``mgc: {deadline_s: S, pi: {kp_f: .., ki_f: .., kp_v: .., ki_v: ..}}``: the MGC's deadline for incomplete
sample sets and its PI gains (all four, >= 0; default: the case's), used alike by the offline simulator
and the graph's MGC, e.g. to reproduce an external MGC's tuning (docs/participant_contract.md §9).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from controllers.control_law import Envelope
from controllers.network_model import DELAY_KINDS, REORDER_POLICIES, DosWindow, LegConfig, LinkConfig
from sim_plant.errors import read_input_text


class ScenarioError(ValueError):
    def __init__(self, path: str, message: str):
        self.path = path
        super().__init__(f"{path}: {message}")


PERTURBATIONS = ("integrator_kick",)
PI_GAINS = ("kp_f", "ki_f", "kp_v", "ki_v")  # mgc.pi: the MGC's PI gains (controllers.control_law.ControlParams)


@dataclass(frozen=True)
class CyberPhase:
    start_s: float
    h_s: float
    link: LinkConfig


@dataclass(frozen=True)
class TimedEvent:
    at_s: float
    event: str


@dataclass(frozen=True)
class Perturbation:
    at_s: float
    kind: str
    delta_f_pu: float = 0.0
    delta_v_pu: float = 0.0


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    case: str
    duration_s: float
    dt_s: float
    record_interval_s: float
    seed: int
    phases: tuple[CyberPhase, ...]
    events: tuple[TimedEvent, ...]
    perturbations: tuple[Perturbation, ...] = ()
    loads: tuple[str, ...] | None = None
    mgc_deadline_s: float | None = None     # compute an incomplete sample set this long after t_k
    # mgc.pi: the MGC's PI gains {kp_f, ki_f, kp_v, ki_v} instead of the case's (None: the case's)
    mgc_pi: dict[str, float] | None = None
    lc_timeout_s: float = math.inf          # LC fallback when commands stop for this long
    envelope: Envelope = Envelope()         # the LCs' physical limits (clamps)
    plant_model: str = "balanced"           # "balanced" or "three_phase" (controllers.closed_loop.PLANT_MODELS)
    # networked microgrids: this many copies of the case joined by tie lines, each with its MGC and LCs
    # (analysis.networked_hybrid); 1: the case's single microgrid
    microgrids: int = 1
    source: str = ""
    raw: dict = field(default_factory=dict, compare=False)

    def phase_at(self, t_s: float) -> CyberPhase:
        current = self.phases[0]
        for ph in self.phases:
            if ph.start_s <= t_s:
                current = ph
        return current

    def with_cyber(self, h_s: float, delay_s: float, name: str | None = None) -> Scenario:
        """The same scenario with one cyber phase: period h and a constant total loop delay on the downlink."""
        link = LinkConfig(up=LegConfig(), down=LegConfig(delay_s=delay_s), seed=self.seed)
        from dataclasses import replace

        return replace(self, name=name or self.name, phases=(CyberPhase(0.0, h_s, link),))


def _num(path: str, value: Any, *, positive=False, nonneg=False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(path, f"expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ScenarioError(path, f"must be finite, got {value!r}")
    if positive and v <= 0:
        raise ScenarioError(path, f"must be > 0, got {value!r}")
    if nonneg and v < 0:
        raise ScenarioError(path, f"must be >= 0, got {value!r}")
    return v


def _mapping(path: str, value: Any, allowed: set[str]) -> dict:
    if not isinstance(value, dict):
        raise ScenarioError(path, f"expected a mapping, got {value!r}")
    unknown = sorted(set(value) - allowed)
    if unknown:
        raise ScenarioError(f"{path}.{unknown[0]}", f"unknown field (allowed: {', '.join(sorted(allowed))})")
    return value


_LEG_KEYS = {"delay_kind", "delay_s", "delay_std_s", "delay_min_s", "delay_max_s", "trace_s", "jitter_s",
             "loss_probability", "dos"}


def _before_end(path: str, t_s: float, duration_s: float | None) -> float:
    """t_s itself; an error when it is at or after the end of the run (it would never act)."""
    if duration_s is not None and t_s >= duration_s:
        raise ScenarioError(path, f"{t_s:.12g} s is at or after the end of the run (duration_s = {duration_s:.12g} s)")
    return t_s


def parse_leg(path: str, data: Any, duration_s: float | None = None) -> LegConfig:
    """One direction of the link. With `duration_s`, DoS windows must start before the end of the run."""
    d = _mapping(path, data or {}, _LEG_KEYS)
    kind = d.get("delay_kind", "constant")
    if kind not in DELAY_KINDS:
        raise ScenarioError(f"{path}.delay_kind", f"unknown delay kind {kind!r} (known: {', '.join(DELAY_KINDS)})")
    kw = {k: _num(f"{path}.{k}", d[k], nonneg=True) for k in
          ("delay_s", "delay_std_s", "delay_min_s", "delay_max_s", "jitter_s") if k in d}
    if "loss_probability" in d:
        p = _num(f"{path}.loss_probability", d["loss_probability"], nonneg=True)
        if p > 1:
            raise ScenarioError(f"{path}.loss_probability", f"must be in [0, 1], got {p}")
        kw["loss_probability"] = p
    if "trace_s" in d:
        if not isinstance(d["trace_s"], list) or not d["trace_s"]:
            raise ScenarioError(f"{path}.trace_s", "expected a non-empty list of delays in s")
        kw["trace_s"] = tuple(_num(f"{path}.trace_s[{i}]", v, nonneg=True) for i, v in enumerate(d["trace_s"]))
    windows = []
    for i, w in enumerate(d.get("dos", []) or []):
        wp = f"{path}.dos[{i}]"
        w = _mapping(wp, w, {"start_s", "end_s", "extra_delay_s", "loss"})
        for key in ("start_s", "end_s"):
            if key not in w:
                raise ScenarioError(f"{wp}.{key}", "missing required field")
        loss = w.get("loss", False)
        if not isinstance(loss, bool):
            raise ScenarioError(f"{wp}.loss", f"expected true or false, got {loss!r}")
        start, end = _num(f"{wp}.start_s", w["start_s"], nonneg=True), _num(f"{wp}.end_s", w["end_s"], nonneg=True)
        if end <= start:
            raise ScenarioError(f"{wp}.end_s", f"must be after start_s = {start} (got {end})")
        _before_end(f"{wp}.start_s", start, duration_s)
        windows.append(DosWindow(start, end, _num(f"{wp}.extra_delay_s", w.get("extra_delay_s", 0.0), nonneg=True),
                                 loss))
    try:
        return LegConfig(delay_kind=kind, dos=tuple(windows), **kw)
    except ValueError as exc:
        raise ScenarioError(path, str(exc)) from None


def parse_scenario(data: Any, source: str = "<dict>") -> Scenario:
    top = _mapping("scenario", data, {"name", "description", "case", "loads", "duration_s", "dt_s",
                                      "record_interval_s", "seed", "cyber", "events", "perturbations", "mgc",
                                      "lc", "plant_model", "microgrids"})
    for key in ("name", "duration_s", "cyber"):
        if key not in top:
            raise ScenarioError(key, "missing required field")
    duration = _num("duration_s", top["duration_s"], positive=True)
    dt = _num("dt_s", top.get("dt_s", 0.02), positive=True)
    seed = top.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError("seed", f"expected a non-negative integer, got {seed!r}")
    phases_raw = top["cyber"]
    if isinstance(phases_raw, dict):
        phases_raw = [phases_raw]
    if not isinstance(phases_raw, list) or not phases_raw:
        raise ScenarioError("cyber", "expected a phase mapping or a non-empty list of phases")
    phases = []
    for i, ph in enumerate(phases_raw):
        pp = f"cyber[{i}]"
        ph = _mapping(pp, ph, {"start_s", "h_s", "up", "down", "reorder"})
        if "h_s" not in ph:
            raise ScenarioError(f"{pp}.h_s", "missing required field")
        reorder = ph.get("reorder", "drop_stale")
        if reorder not in REORDER_POLICIES:
            raise ScenarioError(f"{pp}.reorder", f"unknown policy {reorder!r} (known: {', '.join(REORDER_POLICIES)})")
        start = _num(f"{pp}.start_s", ph.get("start_s", 0.0), nonneg=True)
        if phases and start <= phases[-1].start_s:
            raise ScenarioError(f"{pp}.start_s", f"phases must start in increasing order (got {start})")
        if not phases and start != 0.0:
            raise ScenarioError(f"{pp}.start_s", f"the first phase must start at 0 (got {start})")
        _before_end(f"{pp}.start_s", start, duration)
        h = _num(f"{pp}.h_s", ph["h_s"], positive=True)
        # More than one sample per plant step: the trace (a row per step) cannot show them, and the realtime
        # plant, which runs 2.5 steps ahead of the clock, would publish several samples at once.
        if h < dt:
            raise ScenarioError(f"{pp}.h_s", f"reporting period {h:.12g} s is shorter than the integration step "
                                f"dt_s = {dt:.12g} s")
        link = LinkConfig(parse_leg(f"{pp}.up", ph.get("up"), duration), parse_leg(f"{pp}.down", ph.get("down"),
                          duration), reorder, seed)
        phases.append(CyberPhase(start, h, link))
    events = []
    for i, ev in enumerate(top.get("events", []) or []):
        ep = f"events[{i}]"
        ev = _mapping(ep, ev, {"at_s", "event"})
        if "event" not in ev or not isinstance(ev["event"], str):
            raise ScenarioError(f"{ep}.event", f"expected the name of a case event, got {ev.get('event')!r}")
        at = _before_end(f"{ep}.at_s", _num(f"{ep}.at_s", ev.get("at_s"), nonneg=True), duration)
        events.append(TimedEvent(at, ev["event"]))
    perts = []
    for i, pt in enumerate(top.get("perturbations", []) or []):
        pp = f"perturbations[{i}]"
        pt = _mapping(pp, pt, {"at_s", "kind", "delta_f_pu", "delta_v_pu"})
        if pt.get("kind") not in PERTURBATIONS:
            raise ScenarioError(f"{pp}.kind",
                                f"unknown perturbation {pt.get('kind')!r} (known: {', '.join(PERTURBATIONS)})")
        at = _before_end(f"{pp}.at_s", _num(f"{pp}.at_s", pt.get("at_s"), nonneg=True), duration)
        perts.append(Perturbation(at, pt["kind"],
                                  _num(f"{pp}.delta_f_pu", pt.get("delta_f_pu", 0.0)),
                                  _num(f"{pp}.delta_v_pu", pt.get("delta_v_pu", 0.0))))
    mgc = _mapping("mgc", top.get("mgc", {}) or {}, {"deadline_s", "pi"})
    mgc_pi = None
    if mgc.get("pi") is not None:
        pi = _mapping("mgc.pi", mgc["pi"], set(PI_GAINS))
        missing = [g for g in PI_GAINS if g not in pi]
        if missing:
            raise ScenarioError(f"mgc.pi.{missing[0]}", f"required when mgc.pi is given (gains: {', '.join(PI_GAINS)})")
        mgc_pi = {g: _num(f"mgc.pi.{g}", pi[g], nonneg=True) for g in PI_GAINS}
    lc = _mapping("lc", top.get("lc", {}) or {}, {"command_timeout_s", "envelope"})
    envelope = parse_envelope("lc.envelope", lc.get("envelope"))
    from controllers.closed_loop import PLANT_MODELS

    plant_model = top.get("plant_model", "balanced")
    if plant_model not in PLANT_MODELS:
        raise ScenarioError("plant_model", f"unknown plant model {plant_model!r} (known: {', '.join(PLANT_MODELS)})")
    microgrids = top.get("microgrids", 1)
    if isinstance(microgrids, bool) or not isinstance(microgrids, int) or microgrids < 1:
        raise ScenarioError("microgrids", f"expected an integer >= 1 (the number of networked microgrids), got "
                            f"{microgrids!r}")
    if microgrids > 1 and plant_model != "balanced":
        raise ScenarioError("microgrids", f"networked microgrids ({microgrids}) are built from the balanced plant "
                            f"model only (plant_model is {plant_model!r})")
    loads = top.get("loads")
    if loads is not None and (not isinstance(loads, list) or not all(isinstance(x, str | int) for x in loads)):
        raise ScenarioError("loads", f"expected a list of switchable load names, got {loads!r}")
    return Scenario(
        name=str(top["name"]), description=str(top.get("description", "")).strip(),
        case=str(top.get("case", "ieee13_microgrid")), duration_s=duration, dt_s=dt,
        record_interval_s=_num("record_interval_s", top.get("record_interval_s", dt), positive=True),
        seed=seed, phases=tuple(phases), events=tuple(sorted(events, key=lambda e: e.at_s)),
        perturbations=tuple(perts), loads=None if loads is None else tuple(str(x) for x in loads),
        mgc_deadline_s=(None if mgc.get("deadline_s") is None
                        else _num("mgc.deadline_s", mgc["deadline_s"], positive=True)),
        mgc_pi=mgc_pi,
        lc_timeout_s=_num("lc.command_timeout_s", lc.get("command_timeout_s", math.inf), positive=True)
        if "command_timeout_s" in lc else math.inf,
        envelope=envelope, plant_model=plant_model, microgrids=microgrids,
        source=source, raw=data,
    )


def require_single_microgrid(sc: Scenario, what: str) -> None:
    """Refuse a networked scenario where only the single microgrid is modelled (instead of silently running one)."""
    if sc.microgrids > 1:
        raise ScenarioError("microgrids", f"{what} runs the single microgrid (got microgrids: {sc.microgrids}); "
                            "networked microgrids run in mgncs simulate and mgncs run")


def parse_envelope(path: str, data: Any) -> Envelope:
    """lc.envelope: {omega_ref_pu: [lo, hi], v_ref_pu: [lo, hi], p_frac: [lo, hi], q_frac: [lo, hi]};
    a range not given keeps its default."""
    if data is None:
        return Envelope()
    fields = {f: getattr(Envelope(), f) for f in ("omega_ref_pu", "v_ref_pu", "p_frac", "q_frac")}
    data = _mapping(path, data, set(fields))
    kw = {}
    for name, value in data.items():
        if not isinstance(value, list | tuple) or len(value) != 2:
            raise ScenarioError(f"{path}.{name}", f"expected [lo, hi], got {value!r}")
        lo, hi = (_num(f"{path}.{name}[{j}]", v) for j, v in enumerate(value))
        if not lo < hi:
            raise ScenarioError(f"{path}.{name}", f"expected lo < hi, got [{lo}, {hi}]")
        kw[name] = (lo, hi)
    return Envelope(**kw)


def builtin_scenarios() -> list[str]:
    folder = resources.files("analysis").joinpath("scenarios")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".yaml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    text = str(name_or_path)
    if text in builtin_scenarios():
        res = resources.files("analysis").joinpath(f"scenarios/{text}.yaml")
        return parse_scenario(yaml.safe_load(res.read_text()), source=f"builtin:{text}")
    path = Path(text)
    raw = read_input_text(path, "scenario", "scenario file", f"no built-in scenario or file named {text!r} "
                          f"(built-in: {', '.join(builtin_scenarios())})", ScenarioError)
    try:
        data = yaml.safe_load(raw)
    except yaml.YAMLError as exc:
        raise ScenarioError(str(path), f"cannot parse: {exc}") from None
    if data is None:
        raise ScenarioError("scenario", f"scenario file {text!r} is empty")
    return parse_scenario(data, source=str(path))
