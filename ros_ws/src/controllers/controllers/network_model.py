"""The cyber link between the field and the MGC: per-leg delay, jitter, loss and DoS windows.

One implementation, used by the offline hybrid simulator and by the cyber-link ROS node. Every
message gets a delivery time or is lost, and each outcome is counted: nothing disappears silently.
Each leg has its own random stream (numpy SeedSequence spawned from the scenario seed and the leg's
name), so results are deterministic for a seed whatever order the legs are used in.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field, replace

import numpy as np

DELAY_KINDS = ("constant", "normal", "uniform", "trace")
REORDER_POLICIES = ("drop_stale", "deliver_all")


@dataclass(frozen=True)
class DosWindow:
    """From start_s to end_s every message sent on the leg gets extra_delay_s, or is lost if loss."""

    start_s: float
    end_s: float
    extra_delay_s: float = 0.0
    loss: bool = False

    def __post_init__(self):
        if not (math.isfinite(self.start_s) and math.isfinite(self.end_s)) or self.end_s <= self.start_s:
            raise ValueError(f"DoS window needs start_s < end_s (got {self.start_s}, {self.end_s})")
        if not self.extra_delay_s >= 0:
            raise ValueError(f"DoS window extra_delay_s must be >= 0 (got {self.extra_delay_s})")

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.end_s


@dataclass(frozen=True)
class LegConfig:
    """One direction of the link (uplink: field -> MGC, downlink: MGC -> field)."""

    delay_kind: str = "constant"
    delay_s: float = 0.0          # constant value, or mean of normal
    delay_std_s: float = 0.0      # normal: standard deviation (truncated at zero)
    delay_min_s: float = 0.0      # uniform bounds
    delay_max_s: float = 0.0
    trace_s: tuple[float, ...] = ()  # recorded delays, used in order and cycled
    jitter_s: float = 0.0         # extra uniform jitter in [0, jitter_s]
    loss_probability: float = 0.0
    dos: tuple[DosWindow, ...] = ()

    def __post_init__(self):
        if self.delay_kind not in DELAY_KINDS:
            raise ValueError(f"delay kind must be one of {DELAY_KINDS} (got {self.delay_kind!r})")
        for name in ("delay_s", "delay_std_s", "delay_min_s", "delay_max_s", "jitter_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0 (got {v!r})")
        if not 0.0 <= self.loss_probability <= 1.0:
            raise ValueError(f"loss_probability must be in [0, 1] (got {self.loss_probability!r})")
        if self.delay_kind == "uniform" and self.delay_max_s < self.delay_min_s:
            raise ValueError(f"uniform delay needs delay_min_s <= delay_max_s "
                             f"(got {self.delay_min_s}, {self.delay_max_s})")
        if self.delay_kind == "trace" and (not self.trace_s or any(not (math.isfinite(d) and d >= 0)
                                                                   for d in self.trace_s)):
            raise ValueError("trace delay needs a non-empty list of finite delays >= 0")

    def with_changes(self, **kw) -> LegConfig:
        return replace(self, **kw)

    @property
    def nominal_delay_s(self) -> float:
        """The delay the linear analysis sees (the mean, without jitter or DoS)."""
        if self.delay_kind == "uniform":
            return 0.5 * (self.delay_min_s + self.delay_max_s)
        if self.delay_kind == "trace":
            return float(np.mean(self.trace_s))
        return self.delay_s


def _seed_for(seed: int, name: str) -> np.random.SeedSequence:
    digest = int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little")
    return np.random.SeedSequence([int(seed) & 0xFFFFFFFF, digest])


@dataclass
class LegStats:
    sent: int = 0
    delivered: int = 0
    lost: int = 0
    lost_dos: int = 0
    delays_s: list[float] = field(default_factory=list)


class Leg:
    """A leg with its own random stream; ``transit`` gives a delivery time or None (lost)."""

    def __init__(self, name: str, config: LegConfig, seed: int = 0):
        self.name, self.config = name, config
        self._rng = np.random.default_rng(_seed_for(seed, name))
        self._trace_pos = 0
        self.stats = LegStats()

    def reconfigure(self, config: LegConfig) -> None:
        self.config = config
        self._trace_pos = 0

    def _base_delay(self) -> float:
        c = self.config
        if c.delay_kind == "constant":
            return c.delay_s
        if c.delay_kind == "normal":
            return max(0.0, float(self._rng.normal(c.delay_s, c.delay_std_s)))
        if c.delay_kind == "uniform":
            return float(self._rng.uniform(c.delay_min_s, c.delay_max_s))
        d = c.trace_s[self._trace_pos % len(c.trace_s)]
        self._trace_pos += 1
        return float(d)

    def transit(self, t_send_s: float) -> float | None:
        """Delivery time of a message sent at ``t_send_s``, or None if it is lost (counted)."""
        c = self.config
        self.stats.sent += 1
        # Draw every random number whatever the outcome, so one message's fate never shifts the
        # stream of the next ones (a seed gives the same delays with and without losses).
        delay = self._base_delay()
        jitter = float(self._rng.uniform(0.0, c.jitter_s)) if c.jitter_s > 0 else 0.0
        lost = c.loss_probability > 0 and float(self._rng.random()) < c.loss_probability
        for w in c.dos:
            if w.active(t_send_s):
                if w.loss:
                    self.stats.lost += 1
                    self.stats.lost_dos += 1
                    return None
                delay += w.extra_delay_s
        if lost:
            self.stats.lost += 1
            return None
        total = delay + jitter
        self.stats.delivered += 1
        self.stats.delays_s.append(total)
        return t_send_s + total


@dataclass(frozen=True)
class LinkConfig:
    up: LegConfig = LegConfig()
    down: LegConfig = LegConfig()
    reorder: str = "drop_stale"
    seed: int = 0

    def __post_init__(self):
        if self.reorder not in REORDER_POLICIES:
            raise ValueError(f"reorder policy must be one of {REORDER_POLICIES} (got {self.reorder!r})")

    @property
    def nominal_total_delay_s(self) -> float:
        return self.up.nominal_delay_s + self.down.nominal_delay_s


class CyberLink:
    """Uplink and downlink legs, one per endpoint (each reporter, each LC)."""

    def __init__(self, config: LinkConfig, endpoints: list[str]):
        self.config = config
        self.up = {e: Leg(f"up/{e}", config.up, config.seed) for e in endpoints}
        self.down = {e: Leg(f"down/{e}", config.down, config.seed) for e in endpoints}

    def reconfigure(self, leg: str, config: LegConfig) -> None:
        """Change a direction at run time ('up', 'down' or 'both'); the random streams continue."""
        if leg not in ("up", "down", "both"):
            raise ValueError(f"leg must be 'up', 'down' or 'both' (got {leg!r})")
        for direction in (("up", "down") if leg == "both" else (leg,)):
            for lg in getattr(self, direction).values():
                lg.reconfigure(config)
            self.config = replace(self.config, **{direction: config})

    def stats(self) -> dict:
        out = {}
        for direction in ("up", "down"):
            legs = getattr(self, direction).values()
            delays = np.concatenate([np.array(lg.stats.delays_s) for lg in legs]) if legs else np.zeros(0)
            out[direction] = {
                "sent": sum(lg.stats.sent for lg in legs),
                "delivered": sum(lg.stats.delivered for lg in legs),
                "lost": sum(lg.stats.lost for lg in legs),
                "lost_in_dos": sum(lg.stats.lost_dos for lg in legs),
                "delay_mean_s": float(delays.mean()) if delays.size else None,
                "delay_std_s": float(delays.std()) if delays.size else None,
                "delay_p50_s": float(np.percentile(delays, 50)) if delays.size else None,
                "delay_p99_s": float(np.percentile(delays, 99)) if delays.size else None,
            }
        return out
