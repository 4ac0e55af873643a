"""The run configuration: what the launcher writes (run_config.json) and every node reads, as one typed,
validated schema. A field that is missing, of the wrong type or out of range is refused on load with its
path and value, so a node never starts on a configuration it would misread."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from controllers.control_law import Envelope
from controllers.network_model import DosWindow, LegConfig, LinkConfig

FORMAT = "mgncs-run-config/2"

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Phase(_Strict):
    """A cyber phase: from start_s on, reporting period h_s and these link legs."""

    start_s: NonNegFloat
    h_s: PositiveFloat
    reorder: Literal["drop_stale", "deliver_all"]
    up: LegConfig
    down: LegConfig

    @field_validator("up", "down", mode="before")
    @classmethod
    def _leg(cls, v):
        if isinstance(v, dict):
            v = dict(v)
            v["dos"] = tuple(DosWindow(**w) if isinstance(w, dict) else w for w in v.get("dos", ()))
            v["trace_s"] = tuple(v.get("trace_s", ()))
            return LegConfig(**v)
        return v

    def link(self, seed: int) -> LinkConfig:
        return LinkConfig(self.up, self.down, self.reorder, seed)


class EventAt(_Strict):
    at_s: NonNegFloat
    event: str


class PerturbationAt(_Strict):
    at_s: NonNegFloat
    kind: str
    delta_f_pu: FiniteFloat
    delta_v_pu: FiniteFloat


class ScenarioSpec(_Strict):
    name: str
    description: str = ""
    source: str = ""
    case: str
    loads: list[str] | None = None
    duration_s: PositiveFloat
    dt_s: PositiveFloat
    record_interval_s: PositiveFloat
    seed: int
    phases: list[Phase] = Field(min_length=1)
    events: list[EventAt] = []
    perturbations: list[PerturbationAt] = []
    mgc_deadline_s: PositiveFloat | None = None
    mgc_pi: dict[Literal["kp_f", "ki_f", "kp_v", "ki_v"], NonNegFloat] | None = None  # the MGC's PI gains
    lc_timeout_s: PositiveFloat | None = None
    envelope: Envelope = Envelope()
    plant_model: Literal["balanced", "three_phase"] = "balanced"  # controllers.closed_loop.PLANT_MODELS
    # networked microgrids (microgrid_graph.areas): this many copies of the case joined by tie lines
    microgrids: Annotated[int, Field(ge=1)] = 1

    @field_validator("envelope", mode="before")
    @classmethod
    def _envelope(cls, v):
        return Envelope(**{k: tuple(x) for k, x in v.items()}) if isinstance(v, dict) else v

    @model_validator(mode="after")
    def _times(self):
        if self.phases[0].start_s != 0.0:
            raise ValueError(f"phases[0].start_s must be 0 (got {self.phases[0].start_s})")
        for i, ph in enumerate(self.phases[1:], 1):
            if ph.start_s <= self.phases[i - 1].start_s:
                raise ValueError(f"phases[{i}].start_s must increase (got {ph.start_s})")
        if self.microgrids > 1 and self.plant_model != "balanced":
            raise ValueError(f"microgrids = {self.microgrids} needs plant_model balanced (got {self.plant_model!r})")
        return self


class ClockSpec(_Strict):
    mode: Literal["lockstep", "realtime"] = "lockstep"
    rate: PositiveFloat = 1.0  # realtime: simulation seconds per wall second
    # lockstep: at most this many simulation seconds per wall second (None: as fast as computation allows)
    max_rate: PositiveFloat | None = None


class Timeouts(_Strict):
    """Wall-clock seconds the graph waits before it calls something stuck."""

    startup_s: PositiveFloat = 60.0           # plant: every participant READY
    match_s: PositiveFloat = 20.0             # a node: its publishers matched by every reader
    round_s: PositiveFloat = 60.0             # plant (lockstep): one round complete
    end_ack_s: PositiveFloat = 5.0            # plant: participants acknowledge the end
    participant_idle_s: PositiveFloat = 600.0  # a participant: nothing from the plant


class AuthSpec(_Strict):
    """Application-layer message authentication (the DDS wheels have no DDS Security)."""

    enabled: bool = True
    key_file: str | None = None   # hex key, mode 0600; required when enabled; relative: to run_config.json


class RunConfig(_Strict):
    """The resolved run."""

    format: Literal["mgncs-run-config/2"] = FORMAT
    scenario: ScenarioSpec
    generators: list[str] = Field(min_length=1)
    participants: list[str] = Field(min_length=1)
    # participants started outside the launcher (mgncs run --external): in realtime the plant ends the run
    # when one of them has not answered a step for timeouts.round_s (the launcher cannot watch their process)
    external: list[str] = []
    clock: ClockSpec = ClockSpec()
    output_dir: str | None = None
    timeouts: Timeouts = Timeouts()
    recorder: bool = False
    auth: AuthSpec = AuthSpec(enabled=False)
    # Realtime: an LC without commands for this long (simulation s) falls back to local droop even when
    # the scenario sets no timeout, so that a dead MGC never leaves the generators on stale references.
    realtime_lc_timeout_s: PositiveFloat = 2.0

    @model_validator(mode="after")
    def _auth_key(self):
        if self.auth.enabled and not self.auth.key_file:
            raise ValueError("auth.key_file is required when auth.enabled is true")
        return self

    # --- loading ---------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> RunConfig:
        """Read and validate run_config.json; SystemExit with a one-line reason naming the field."""
        p = Path(path)
        try:
            text = p.read_text()
        except FileNotFoundError:
            raise SystemExit(f"run configuration {p} does not exist (parameter config:=...)") from None
        except (PermissionError, IsADirectoryError) as exc:
            raise SystemExit(f"run configuration {p}: {exc.strerror}") from None
        try:
            cfg = cls.model_validate_json(text)
        except ValidationError as exc:
            raise SystemExit(f"run configuration {p}: {describe_validation_error(exc)}") from None
        if cfg.auth.key_file and not Path(cfg.auth.key_file).is_absolute():
            # beside the configuration: the run directory is mounted elsewhere in containers and on hosts
            key = str(p.resolve().parent / cfg.auth.key_file)
            cfg = cfg.model_copy(update={"auth": cfg.auth.model_copy(update={"key_file": key})})
        return cfg

    def dump(self, path: str | Path) -> None:
        p = Path(path)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(self.model_dump_json(indent=2))
        tmp.replace(p)

    # --- derived ---------------------------------------------------------------------------------
    @property
    def phases(self) -> list[Phase]:
        return self.scenario.phases

    def phase_index_at(self, t_s: float) -> int:
        """Index of the cyber phase in force at t (the last one with start_s <= t)."""
        idx = 0
        for i, ph in enumerate(self.phases):
            if ph.start_s <= t_s:
                idx = i
        return idx

    def timeout(self, name: str) -> float:
        return float(getattr(self.timeouts, name))

    @property
    def sources(self) -> list[str]:
        return ["PCC", *self.generators]

    @property
    def clock_mode(self) -> str:
        return self.clock.mode

    @property
    def rate(self) -> float:
        return self.clock.rate

    @property
    def lc_timeout_s(self) -> float:
        """The LCs' command timeout (simulation s): the scenario's; in realtime at most
        realtime_lc_timeout_s (a dead MGC must not leave the generators on stale references)."""
        v = math.inf if self.scenario.lc_timeout_s is None else self.scenario.lc_timeout_s
        return min(v, self.realtime_lc_timeout_s) if self.clock.mode == "realtime" else v


def describe_validation_error(exc: ValidationError) -> str:
    """'scenario.phases.0.h_s: Input should be greater than 0 (got -1)' for the first errors."""
    parts = []
    for err in exc.errors()[:3]:
        loc = ".".join(str(x) for x in err["loc"]) or "(top level)"
        got = err.get("input")
        shown = repr(got) if not isinstance(got, dict | list) else type(got).__name__
        parts.append(f"{loc}: {err['msg']} (got {shown[:80]})")
    more = len(exc.errors()) - len(parts)
    return "; ".join(parts) + (f"; and {more} more" if more > 0 else "")
