"""Monte-Carlo validation of the mean-square (second-moment) stability of the networked loop.

With random delays or losses the lifted state z_k = [x_k; ξ_k; u_{k−1}; …] of the sampled loop evolves as
z_{k+1} = M_k z_k with a random M_k, and its second moment as E[z_{k+1} z_{k+1}ᵀ] = E[M_k (z_k z_kᵀ) M_kᵀ].
The loop is mean-square stable when that linear map has spectral radius ρ₂ < 1, and then
E‖z_k‖² ~ ρ₂^k: the second moment grows (or decays) at λ₂ = log(ρ₂)/h per second.

This module estimates λ₂ from the time-domain simulation (``analysis.hybrid``: the nonlinear plant by
default, the real control law, the scenario's cyber link) without the linear model:

* **the run**: the scenario's case, loads, integration step, MGC/LC settings and cyber phases, cut to
  ``duration_s``, with one small kick of the MGC integrators (``kick_pu`` on the f and V integrators) at
  the start of the last cyber phase and nothing else: the scenario's plant events and perturbations are
  left out (a load pick-up moves the equilibrium, and a deviation is measured from a fixed one). From
  the kick on the response is free: the plant starts at its operating point and returns to it.
* **the quantity**: at every sampling instant t_k, ‖x(t_k) − x_op‖², the squared Euclidean norm of the
  plant's state deviation in the coordinates of the linear model (``sim_plant.linearize``: 34 states,
  the rotor angles and the PCC block's angle taken relative to G1's, absolute angles against the
  nominal-frequency frame, so the neutral common-angle drift is out). It is the plant part of z_k; any
  fixed part of z_k that sees the slowest second-moment mode has the same growth rate λ₂.
* **the runs**: run i is that scenario with the seed ``run_seed(base_seed, i)`` (numpy SeedSequence of
  the base seed and the run index): its delays and losses are one draw of the link's random streams.
* **the estimate**: m_k = (1/N) Σ_i ‖x_i(t_k)‖² (summed in run-index order), and λ̂₂ = the least-squares
  slope of log m_k against t_k over the fit window (default: the last third of the time after the kick,
  when the faster modes have died out; cut where m_k drops under the solver's floor ``NOISE_FLOOR_SQ``
  or a run diverged). Per step, ρ̂₂ = exp(λ̂₂ h).
* **the interval**: percentile bootstrap over runs (B resamples of N runs with replacement, the whole
  estimate redone on each; the resampling's seed comes from the base seed, so it is reproducible), with
  the delta-method interval beside it as a check (λ̂₂ is a smooth function of the mean vector m: its
  variance is Var(Σ_k w_k S_ik / m_k)/N with w the slope's least-squares weights and S_ik the run's
  squared norms).
* **identical results whatever the engine**: a run depends only on the scenario and its seed, the results
  are put in run-index order before anything is summed, and every reduction runs in this process on
  that ordered array; the worker processes run their BLAS on one thread (Dask's default).

The runs go through Dask distributed: a local cluster of ``workers`` processes (one thread each), or the
scheduler at ``scheduler`` (its workers need this package installed). Per run also: the slope of log
‖x_i(t_k)‖² over the same window; their mean estimates the almost-sure (Lyapunov) rate, which is at most
λ₂ (Jensen) and is reported beside it, not compared with ρ₂.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .scenario import Perturbation, Scenario

# Below these the mean squared deviation is numerical noise: the nonlinear solver's (Newton tolerance 1e-9)
# shows in the rate from about (1e-7)² on (measured: with random delays the slope over 150-190 s after a 1e-3
# kick, mean 1e-15..1e-18, is -0.138 1/s against -0.1451 before and on the linear plant); the linear plant
# keeps the rate down to about 1e-19 (then a mode excited by rounding takes over).
NOISE_FLOOR_SQ = {"nonlinear": 1e-14, "linear": 1e-18}
HEAVY_TAIL_ESS = 0.2  # warn when the mean rests on fewer than this share of the runs
RUN_KEY, BOOTSTRAP_KEY = 0, 1  # spawn keys of the per-run seeds and of the bootstrap's stream
DEFAULT_CONNECT_TIMEOUT_S = 5.0


class MonteCarloError(RuntimeError):
    """A run failed on a worker, or the engine went away: not a problem with the user's input."""


@dataclass(frozen=True)
class MonteCarloSettings:
    runs: int = 100
    duration_s: float = 120.0
    seed: int | None = None          # base seed; None: the scenario's
    plant: str = "nonlinear"
    kick_pu: float = 1e-2            # MGC integrator kick (f and V) at the start of the last cyber phase
    fit_from_s: float | None = None  # start of the fit window; None: 2/3 of the way from the kick to the end
    bootstrap: int = 2000
    confidence: float = 0.95
    rho2: bool = True                # compare with the mean-square analysis (analysis.mean_square) when present
    rho2_bins: int = 16              # delay bins of that analysis

    def check(self) -> None:
        """ValueError naming the option of `mgncs montecarlo` for a value that cannot work."""
        if isinstance(self.runs, bool) or not isinstance(self.runs, int) or self.runs < 1:
            raise ValueError(f"--runs must be an integer >= 1 (got {self.runs!r})")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"--duration must be > 0 s (got {self.duration_s!r})")
        if self.seed is not None and not (isinstance(self.seed, int) and 0 <= self.seed < 2**63):
            raise ValueError(f"--seed must be an integer >= 0 (got {self.seed!r})")
        if self.plant not in ("nonlinear", "linear"):
            raise ValueError(f"--plant must be nonlinear or linear (got {self.plant!r})")
        if not (math.isfinite(self.kick_pu) and self.kick_pu > 0):
            raise ValueError(f"--kick must be > 0 p.u. (got {self.kick_pu!r})")
        if self.fit_from_s is not None and not (math.isfinite(self.fit_from_s) and self.fit_from_s >= 0):
            raise ValueError(f"--fit-from must be >= 0 s (got {self.fit_from_s!r})")
        if isinstance(self.bootstrap, bool) or not isinstance(self.bootstrap, int) or self.bootstrap < 10:
            raise ValueError(f"--bootstrap must be an integer >= 10 (got {self.bootstrap!r})")
        if isinstance(self.rho2_bins, bool) or not isinstance(self.rho2_bins, int) or self.rho2_bins < 1:
            raise ValueError(f"--rho2-bins must be an integer >= 1 (got {self.rho2_bins!r})")
        if not 0 < self.confidence < 1:
            raise ValueError(f"confidence must be in (0, 1) (got {self.confidence!r})")


def run_seed(base_seed: int, index: int) -> int:
    """Seed of run `index`: a 32-bit draw of SeedSequence(base_seed) with spawn key (RUN_KEY, index), the
    same whatever the number of runs or the order they are run in (the link masks seeds to 32 bits)."""
    ss = np.random.SeedSequence(int(base_seed), spawn_key=(RUN_KEY, int(index)))
    return int(ss.generate_state(1, np.uint32)[0])


def montecarlo_scenario(scenario: Scenario, duration_s: float, kick_pu: float) -> tuple[Scenario, dict]:
    """The free-response run built from `scenario` (module docstring) and what was changed, for the record."""
    phases = tuple(ph for ph in scenario.phases if ph.start_s < duration_s)
    kick_at = phases[-1].start_s
    sc = replace(scenario, name=f"{scenario.name} (Monte-Carlo)", duration_s=float(duration_s), phases=phases,
                 events=(), perturbations=(Perturbation(kick_at, "integrator_kick", kick_pu, kick_pu),))
    changes = {
        "kick_at_s": kick_at,
        "kick_pu": kick_pu,
        "phases_kept": len(phases),
        "phases_after_end_dropped": len(scenario.phases) - len(phases),
        "events_dropped": [f"{ev.event} at {ev.at_s:g} s" for ev in scenario.events],
        "perturbations_dropped": [f"{p.kind} at {p.at_s:g} s" for p in scenario.perturbations],
    }
    return sc, changes


def with_seed(scenario: Scenario, seed: int) -> Scenario:
    """The scenario with every cyber phase's link seeded by `seed` (the link's streams come from it)."""
    phases = tuple(replace(ph, link=replace(ph.link, seed=seed)) for ph in scenario.phases)
    return replace(scenario, seed=seed, phases=phases)


# --- one run (on a worker) ------------------------------------------------------------------------------
def run_one(scenario: Scenario, index: int, seed: int, plant_kind: str = "nonlinear") -> dict:
    """Run `index` of the Monte-Carlo set: the scenario with `seed`; the squared state deviation at every
    sampling instant. Pure function of its arguments (it is what the workers run)."""
    from controllers.closed_loop import build_closed_loop
    from sim_plant.linearize import linearize, reference_transform
    from sim_plant.simulate import Simulator

    from .hybrid import HybridSimulation, LinearPlant

    sc = with_seed(scenario, seed)
    loop = build_closed_loop(sc.case, sc.loads)
    model, op, params = loop.model, loop.op, loop.params
    if plant_kind == "nonlinear":
        plant = Simulator(model, dt_s=sc.dt_s, op=op)
        T, p = reference_transform(model)
        keep = np.array([i for i in range(model.nx) if i != p])
        z0 = (T @ op.x)[keep]
        deltas = model.gen_state_index("delta")

        def deviation() -> np.ndarray:
            x = plant.state.x.copy()
            x[deltas] += plant.state.frame_angle  # rotor angles against the nominal-frequency frame
            return (T @ x)[keep] - z0
    elif plant_kind == "linear":
        plant = LinearPlant(linearize(model, op))

        def deviation() -> np.ndarray:
            return plant.x
    else:
        raise ValueError(f"plant_kind must be 'nonlinear' or 'linear' (got {plant_kind!r})")

    times: list[float] = []
    squares: list[float] = []

    class Recording(HybridSimulation):
        def _on_sample(self, t, payload):
            n = self.counters["samples"]
            super()._on_sample(t, payload)
            if self.counters["samples"] > n:  # a sample was taken (not a stale schedule entry)
                d = deviation()
                times.append(float(t))
                squares.append(float(np.dot(d, d)))

    sim = Recording(sc, plant, params, model.output_names, model.input_names)
    t0 = time.perf_counter()
    diverged = sim.run(None)
    wall = time.perf_counter() - t0
    link = sim.link.stats()
    return {"run": int(index), "seed": int(seed), "t_s": np.array(times), "sq": np.array(squares),
            "diverged": diverged, "wall_s": wall,
            "delay_mean_s": {d: link[d]["delay_mean_s"] for d in ("up", "down")},
            "delay_std_s": {d: link[d]["delay_std_s"] for d in ("up", "down")},
            "lost": {d: link[d]["lost"] for d in ("up", "down")},
            "sent": {d: link[d]["sent"] for d in ("up", "down")}}


# --- the engine -----------------------------------------------------------------------------------------
@contextmanager
def dask_client(workers: int | None = None, scheduler: str | None = None,
                connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S):
    """A Dask client: of the scheduler at `scheduler`, or of a local cluster of `workers` processes with one
    thread each (default: one per core), closed on exit, on errors and on Ctrl-C (no worker process is left
    behind). ValueError (naming the option) when the scheduler cannot be reached within `connect_timeout_s`.

    The local workers are started with SIGINT ignored: a Ctrl-C at the terminal (sent to the whole process
    group) reaches this process alone, which closes the cluster, instead of printing a traceback per worker."""
    from dask.distributed import Client, LocalCluster

    quiet = _quiet_distributed_logs()
    cluster = client = None
    ok = False
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout=connect_timeout_s, set_as_default=False)
            except Exception as exc:  # OSError/TimeoutError for a dead address, ValueError for a malformed one
                raise ValueError(f"--scheduler {scheduler}: cannot connect within {connect_timeout_s:g} s "
                                 f"({type(exc).__name__}: {exc})") from None
        else:
            n = workers if workers is not None else (os.cpu_count() or 1)
            if n < 1:
                raise ValueError(f"--workers must be >= 1 (got {n})")
            with _sigint_ignored_in_children():
                # CRITICAL: a worker whose heartbeat races the scheduler's close at Ctrl-C logs that as an ERROR
                # with a traceback (seen in CI); a failing run reaches the client as its exception anyway
                cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                       dashboard_address=":0", silence_logs=logging.CRITICAL)
            client = Client(cluster, set_as_default=False)
        yield client
        ok = True
    finally:
        # after an error or Ctrl-C the workers may be in the middle of a run: do not wait for it, and let a
        # close that times out then not hide the error that ended the work
        timeout = None if ok else 3
        try:
            for closing in (client, cluster):
                if closing is not None:
                    try:
                        closing.close(timeout=timeout)
                    except Exception:
                        if ok:
                            raise
        finally:
            quiet.restore()


@contextmanager
def _sigint_ignored_in_children():
    """SIGINT ignored while the worker processes are spawned (they inherit SIG_IGN and Python keeps it)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)
        # a Ctrl-C while it was ignored is lost: nothing else to do


class _quiet_distributed_logs:
    """Dask's own loggers at ERROR while we run (their warnings about workers that go away when the cluster
    is closed are not the user's business); restored afterwards."""

    NAMES = ("distributed", "distributed.nanny", "distributed.worker", "distributed.scheduler",
             "distributed.core", "distributed.comm", "tornado")

    def __init__(self):
        self._levels = {n: logging.getLogger(n).level for n in self.NAMES}
        for n in self.NAMES:
            logging.getLogger(n).setLevel(logging.ERROR)

    def restore(self) -> None:
        for n, lvl in self._levels.items():
            logging.getLogger(n).setLevel(lvl)


def engine_description(client) -> dict:
    info = client.scheduler_info()
    workers = info.get("workers", {})
    return {"engine": "dask.distributed", "scheduler": client.scheduler.address, "workers": len(workers),
            "threads": int(sum(w.get("nthreads", 0) for w in workers.values()))}


class Progress:
    """`done/total` on stderr: rewritten in place on a terminal, a line per tenth otherwise."""

    def __init__(self, total: int, stream=None, label: str = "runs", prefix: str = "montecarlo"):
        self.total, self.label, self.prefix = total, label, prefix
        self.stream = sys.stderr if stream is None else stream
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._next_tenth = 1

    def update(self, done: int, diverged: int = 0) -> None:
        el = time.perf_counter() - self.t0
        left = el / done * (self.total - done) if done else float("nan")
        msg = (f"{self.prefix}: {done}/{self.total} {self.label}" + (f", {diverged} diverged" if diverged else "")
               + f", {el:.0f} s" + (f", ~{left:.0f} s left" if done < self.total and done else ""))
        if self.tty:
            self.stream.write("\r" + msg.ljust(72) + ("\n" if done == self.total else ""))
            self.stream.flush()
        elif done == self.total or done * 10 >= self._next_tenth * self.total:
            while done * 10 >= self._next_tenth * self.total:
                self._next_tenth += 1
            print(msg, file=self.stream, flush=True)


def run_all(client, scenario: Scenario, seeds: list[int], plant_kind: str, progress: Progress | None = None
            ) -> list[dict]:
    """Every run on the client's workers; the results in run-index order."""
    from dask.distributed import as_completed

    futures = [client.submit(run_one, scenario, i, s, plant_kind, pure=False) for i, s in enumerate(seeds)]
    results: list[dict | None] = [None] * len(seeds)
    index = {f.key: i for i, f in enumerate(futures)}
    done = diverged = 0
    try:
        for fut in as_completed(futures, loop=client.loop):
            i = index[fut.key]
            try:
                r = fut.result()
            except Exception as exc:
                raise MonteCarloError(f"run {i} (seed {seeds[i]}) failed on a worker: {type(exc).__name__}: "
                                      f"{exc}") from exc
            results[i] = r
            done += 1
            diverged += r["diverged"] is not None
            if progress is not None:
                progress.update(done, diverged)
    finally:
        for f in futures:
            if not f.done():
                f.cancel()
    return results  # type: ignore[return-value]


# --- the estimate (in this process, on the ordered results) --------------------------------------------
def sample_matrix(results: list[dict]) -> tuple[np.ndarray, np.ndarray]:
    """(t_k, S) with S[i, k] = ‖x_i(t_k)‖²; a run that diverged is +inf from its first missing sample on."""
    longest = max(results, key=lambda r: r["t_s"].size)
    t = longest["t_s"]
    S = np.full((len(results), t.size), np.inf)
    for i, r in enumerate(results):
        n = r["t_s"].size
        if not np.array_equal(r["t_s"], t[:n]):
            raise MonteCarloError(f"run {r['run']} was sampled at other instants than run {longest['run']}")
        if n < t.size and r["diverged"] is None:
            raise MonteCarloError(f"run {r['run']} has {n} samples of {t.size} and did not diverge")
        S[i, :n] = r["sq"]
    return t, S


def _slope_weights(t: np.ndarray) -> np.ndarray:
    d = t - t.mean()
    return d / np.dot(d, d)


def fit_window(t: np.ndarray, m: np.ndarray, start_s: float, floor: float) -> tuple[np.ndarray, str]:
    """Indices of the fit: from the first t_k >= start_s while m_k is finite and above the noise floor."""
    first = int(np.searchsorted(t, start_s - 1e-9))
    ok = np.isfinite(m) & (m > floor)
    stop = first
    while stop < t.size and ok[stop]:
        stop += 1
    note = ""
    if stop < t.size:
        note = (f"cut at t = {t[stop]:.2f} s: " + ("a run diverged" if not np.isfinite(m[stop])
                                                   else f"the mean fell under the noise floor {floor:g}"))
    return np.arange(first, stop), note


def estimate(t: np.ndarray, S: np.ndarray, fit_from_s: float, h_s: float, base_seed: int,
             bootstrap: int = 2000, confidence: float = 0.95, floor: float = NOISE_FLOOR_SQ["nonlinear"]) -> dict:
    """λ̂₂ with its bootstrap and delta-method intervals, the per-run slopes, and the pointwise band of m_k
    (module docstring). Deterministic for (t, S, fit_from_s, base_seed, bootstrap)."""
    N = S.shape[0]
    m = S.mean(axis=0)
    win, note = fit_window(t, m, fit_from_s, floor)
    alpha = 1.0 - confidence
    out = {"fit_from_s": float(fit_from_s), "fit_samples": int(win.size), "fit_note": note,
           "mean_sq": m, "runs": N, "bootstrap": bootstrap, "confidence": confidence}
    if win.size < 3:
        out.update(growth_rate_per_s=None, reason=f"only {win.size} usable samples in the fit window from "
                   f"{fit_from_s:.2f} s" + (f" ({note})" if note else ""))
        return out
    tw = t[win]
    w = _slope_weights(tw)
    logm = np.log(m[win])
    lam = float(np.sum(w * logm))
    c = float(logm.mean() - lam * tw.mean())
    # percentile bootstrap over runs; chunks keep the (chunk, N, K) gather small
    rng = np.random.default_rng(np.random.SeedSequence(int(base_seed), spawn_key=(BOOTSTRAP_KEY,)))
    lam_b = np.empty(bootstrap)
    band = np.empty((bootstrap, t.size))
    chunk = max(1, min(bootstrap, 4_000_000 // max(1, N * t.size)))
    for a in range(0, bootstrap, chunk):
        idx = rng.integers(0, N, size=(min(chunk, bootstrap - a), N))
        mb = S[idx].mean(axis=1)
        band[a:a + idx.shape[0]] = mb
        lam_b[a:a + idx.shape[0]] = np.sum(np.log(np.maximum(mb[:, win], np.finfo(float).tiny)) * w, axis=1)
    lo, hi = (float(v) for v in np.quantile(lam_b, [alpha / 2, 1 - alpha / 2]))
    with np.errstate(invalid="ignore"):
        band_lo, band_hi = np.quantile(band, [alpha / 2, 1 - alpha / 2], axis=0)
    # delta method: λ̂ = Σ_k w_k log m_k, dλ̂/dm_k = w_k / m_k, m the mean of the runs' vectors
    s = np.sum(S[:, win] * (w / m[win]), axis=1)
    from scipy.stats import norm

    z = float(norm.ppf(1 - alpha / 2))
    se = float(np.std(s, ddof=1) / math.sqrt(N)) if N > 1 else math.inf
    # per-run slopes (almost-sure rate)
    per_run = []
    for i in range(N):
        si = S[i, win]
        good = np.isfinite(si) & (si > 0)
        if good.sum() >= 3:
            wi = _slope_weights(tw[good])
            per_run.append(float(np.sum(wi * np.log(si[good]))))
        else:
            per_run.append(None)
    pr = np.array([v for v in per_run if v is not None])
    # How many runs carry the mean: (Σ S_i)² / Σ S_i² at each t_k of the window. A second moment that rare runs
    # dominate (the spread of log ||x||² grows fast) is not estimated by N runs, whatever the bootstrap says.
    Sw = S[:, win]
    ess = np.sum(Sw, axis=0) ** 2 / np.sum(Sw * Sw, axis=0)
    ess_min = float(ess.min())
    warning = ""
    if ess_min < HEAVY_TAIL_ESS * N:
        warning = (f"the mean over the window rests on as few as {ess_min:.1f} of {N} runs (effective sample size): "
                   "the second moment is dominated by rare runs and N runs underestimate it, so the estimate and "
                   "its interval are not reliable (the per-run slopes give the almost-sure rate)")
    out.update(
        growth_rate_per_s=lam, intercept=c, ci_per_s=[lo, hi], stderr_bootstrap_per_s=float(np.std(lam_b, ddof=1)),
        delta_method_ci_per_s=[lam - z * se, lam + z * se], stderr_delta_per_s=se,
        fit_window_s=[float(tw[0]), float(tw[-1])], h_s=h_s, rho2_per_step=math.exp(lam * h_s),
        rho2_per_step_ci=[math.exp(lo * h_s), math.exp(hi * h_s)],
        per_run_slope_per_s=per_run,
        almost_sure_rate_per_s=float(pr.mean()) if pr.size else None,
        almost_sure_rate_std_per_s=float(pr.std(ddof=1)) if pr.size > 1 else None,
        effective_runs_min=ess_min, effective_runs_end=float(ess[-1]), heavy_tail_warning=warning,
        band_lo=band_lo, band_hi=band_hi,
    )
    return out


# --- the comparison with the analysis --------------------------------------------------------------------
def deterministic_reference(scenario: Scenario, h_s: float, tau_s: float) -> dict:
    """2 log ρ(h, τ̄)/h of the exact discrete controller at the link's mean total delay: the growth rate of
    ‖x‖² with every delay at its mean (what the stability region sees)."""
    try:
        from .microgrid_ncs import build_microgrid_ncs

        ev = build_microgrid_ncs(scenario.case, None if scenario.loads is None else list(scenario.loads)
                                 ).evaluator("exact")
        rho = float(ev.rho(h_s, tau_s))
    except Exception as exc:  # a case the built-in loop cannot be built for: say so, do not fail the run
        return {"available": False, "reason": f"{type(exc).__name__}: {exc}"}
    return {"available": True, "h_s": h_s, "tau_s": tau_s, "rho": rho, "sq_growth_rate_per_s": 2 * math.log(rho) / h_s,
            "what": "2 log(rho)/h of the exact controller with the delay at the link's mean total delay "
                    "(constant delay, no loss)"}


class NotComparable(Exception):
    """The scenario's link is outside what the mean-square analysis models (the message says why)."""


def total_delay_distribution(link, h_s: float, bins: int = 16):
    """The distribution of the total loop delay (uplink + downlink) of `link` for the mean-square analysis,
    and notes on what it leaves out. One leg may be random (normal, uniform, trace, or constant with jitter);
    the other's constant delay is added to it. NotComparable for two random legs or a random leg with jitter."""
    from .mean_square import DelayDistribution

    notes = []
    legs = {"up": link.up, "down": link.down}

    def random(leg) -> bool:
        return (leg.delay_kind in ("normal", "uniform") or (leg.delay_kind == "trace" and len(set(leg.trace_s)) > 1)
                or leg.jitter_s > 0)

    rnd = [name for name, leg in legs.items() if random(leg)]
    if len(rnd) > 1:
        raise NotComparable("both legs have random delays (the mean-square analysis takes one total delay "
                            "distribution; the sum of two is not built here)")
    const = sum(_mean_delay(leg) for name, leg in legs.items() if name not in rnd)
    if not rnd:
        return DelayDistribution.constant(const), notes
    leg = legs[rnd[0]]
    if leg.jitter_s > 0 and leg.delay_kind != "constant":
        raise NotComparable(f"the {rnd[0]}link has a {leg.delay_kind} delay plus jitter (a sum of two random "
                            "delays, not built here)")
    if leg.delay_kind == "normal":
        dist = DelayDistribution.parse(f"normal:{leg.delay_std_s!r}", leg.delay_s + const, h_s, bins)
        if const > 0 and dist.atom_at_zero > 1e-12:
            notes.append("the network model clamps the leg's delay at 0, here the total delay is clamped")
    elif leg.delay_kind == "uniform":
        half = 0.5 * (leg.delay_max_s - leg.delay_min_s)
        dist = DelayDistribution.parse(f"uniform:{half!r}", 0.5 * (leg.delay_min_s + leg.delay_max_s) + const, h_s,
                                       bins)
    elif leg.delay_kind == "trace":
        dist = DelayDistribution.from_samples(np.asarray(leg.trace_s) + const, None, h_s, bins, spec="trace")
        notes.append("the link cycles through the trace in order; the analysis takes its values as i.i.d.")
    else:  # constant + jitter U[0, jitter]
        dist = DelayDistribution.parse(f"uniform:{0.5 * leg.jitter_s!r}", leg.delay_s + 0.5 * leg.jitter_s + const,
                                       h_s, bins)
    return dist, notes


def _mean_delay(leg) -> float:
    return leg.nominal_delay_s + 0.5 * leg.jitter_s


def link_loss_model(link):
    """The mean-square analysis's LossModel for the link's Bernoulli losses, and notes."""
    from .mean_square import LossModel

    pu, pd = link.up.loss_probability, link.down.loss_probability
    notes = []
    if pu > 0 or pd > 0:
        notes.append("the link loses each reporter's and each LC's packets independently; the analysis has one "
                     "packet per sample and direction")
    if pu > 0 and pd > 0:
        if pu != pd:
            raise NotComparable(f"different loss probabilities on the uplink ({pu:g}) and the downlink ({pd:g})")
        return LossModel.bernoulli(pu, "both"), notes
    if pu > 0:
        return LossModel.bernoulli(pu, "uplink"), notes
    if pd > 0:
        return LossModel.bernoulli(pd, "downlink"), notes
    return LossModel.none(), notes


def mean_square_reference(scenario: Scenario, h_s: float, bins: int = 16) -> dict:
    """log ρ₂ / h of the mean-square analysis (``analysis.mean_square``) of the exact controller with the delay
    distribution and losses of the last cyber phase's link; {"available": False, "reason": ...} when that
    module is not there or the link is outside what it models."""
    try:
        from .mean_square import MeanSquareEvaluator
    except ImportError as exc:
        return {"available": False, "reason": f"analysis.mean_square is not in this version ({exc})"}
    link = scenario.phases[-1].link
    try:
        dist, notes = total_delay_distribution(link, h_s, bins)
        loss, loss_notes = link_loss_model(link)
    except NotComparable as exc:
        return {"available": False, "reason": str(exc)}
    notes += loss_notes
    if link.up.dos or link.down.dos:
        notes.append("DoS windows are not in the analysis")
    if link.reorder != "drop_stale":
        notes.append(f"reorder policy {link.reorder}: the analysis models drop_stale")
    notes.append("the bench draws an independent delay for each LC's command; the analysis has one delay per sample")
    from .microgrid_ncs import build_microgrid_ncs

    t0 = time.perf_counter()
    try:
        base = build_microgrid_ncs(scenario.case, None if scenario.loads is None else list(scenario.loads)
                                   ).evaluator("exact")
        ev = MeanSquareEvaluator(base, jitter=dist, loss=loss, bins=bins)
        det = ev.rho2_details(h_s, dist.mean_s)
    except Exception as exc:  # a case or link the analysis cannot take: say so, keep the Monte-Carlo result
        return {"available": False, "reason": f"{type(exc).__name__}: {exc}"}
    return {"available": True, "rho2": det.rho2, "log_rho2_over_h_per_s": math.log(det.rho2) / h_s, "h_s": h_s,
            "mean_delay_s": dist.mean_s, "distribution": dist.description, "loss": loss.describe(), "bins": bins,
            "residual": det.residual, "method": det.method, "seconds": time.perf_counter() - t0,
            "differences": notes}


# --- the whole thing ---------------------------------------------------------------------------------------
def run_montecarlo(scenario: Scenario, settings: MonteCarloSettings, *, workers: int | None = None,
                   scheduler: str | None = None, connect_timeout_s: float = DEFAULT_CONNECT_TIMEOUT_S,
                   progress: bool = True, client=None) -> dict:
    """Every run through Dask (`client`, else a local cluster of `workers` or the scheduler at `scheduler`),
    then the estimate and the references. The result's "timing" and "engine" are the only parts that may
    differ between engines."""
    settings.check()
    base_seed = scenario.seed if settings.seed is None else settings.seed
    sc, changes = montecarlo_scenario(scenario, settings.duration_s, settings.kick_pu)
    last = sc.phases[-1]
    t_kick = last.start_s
    # default: the last third (measured on the restoration point, constant delay, where the answer is known:
    # from 60 s of 120 s the faster modes still bias the slope by -2e-4 1/s, from 80 s by -3e-5)
    fit_from = settings.fit_from_s if settings.fit_from_s is not None else t_kick + (2 / 3) * (sc.duration_s - t_kick)
    if fit_from >= sc.duration_s:
        raise ValueError(f"--fit-from {fit_from:g} s is at or after the end of the run (--duration "
                         f"{sc.duration_s:g} s)")
    if sc.duration_s - max(fit_from, t_kick) < 3 * last.h_s:
        raise ValueError(f"--duration {sc.duration_s:g} s leaves fewer than 3 samples of h = {last.h_s:g} s "
                         f"in the fit window from {max(fit_from, t_kick):g} s")
    seeds = [run_seed(base_seed, i) for i in range(settings.runs)]
    t0 = time.perf_counter()
    bar = Progress(settings.runs) if progress else None
    if client is not None:
        engine = engine_description(client)
        results = run_all(client, sc, seeds, settings.plant, bar)
    else:
        with dask_client(workers, scheduler, connect_timeout_s) as cl:
            engine = engine_description(cl)
            results = run_all(cl, sc, seeds, settings.plant, bar)
    runs_wall = time.perf_counter() - t0
    t, S = sample_matrix(results)
    est = estimate(t, S, fit_from, last.h_s, base_seed, settings.bootstrap, settings.confidence,
                   NOISE_FLOOR_SQ[settings.plant])
    t_est = time.perf_counter() - t0 - runs_wall
    link = last.link
    per_run = []
    for r, slope in zip(results, est.get("per_run_slope_per_s") or [None] * len(results), strict=True):
        per_run.append({"run": r["run"], "seed": r["seed"], "diverged": r["diverged"],
                        "final_sq": float(r["sq"][-1]) if r["sq"].size else None, "slope_per_s": slope,
                        "delay_mean_s": r["delay_mean_s"], "delay_std_s": r["delay_std_s"],
                        "lost": r["lost"], "sent": r["sent"]})
    out = {
        "scenario": scenario.name, "source": scenario.source, "case": scenario.case, "plant": settings.plant,
        "runs": settings.runs, "duration_s": sc.duration_s, "base_seed": int(base_seed),
        "seeds": "run i uses SeedSequence(base_seed, spawn_key=(0, i)).generate_state(1, uint32)[0]",
        "run_setup": changes,
        "cyber": {"h_s": last.h_s, "start_s": last.start_s, "up": _leg_dict(link.up), "down": _leg_dict(link.down),
                  "reorder": link.reorder, "nominal_total_delay_s": link.nominal_total_delay_s},
        "quantity": "||x(t_k) - x_op||^2, plant state deviation in the linear model's coordinates (34 states, "
                    "angles relative to G1), at the sampling instants",
        "estimate": {k: v for k, v in est.items() if k not in ("mean_sq", "band_lo", "band_hi",
                                                               "per_run_slope_per_s")},
        "diverged_runs": sum(r["diverged"] is not None for r in results),
        "deterministic": deterministic_reference(sc, last.h_s, link.nominal_total_delay_s),
        "mean_square": ({"available": False, "reason": "not asked for (--no-rho2)"} if not settings.rho2 else
                        _with_note(progress, "montecarlo: the mean-square analysis (rho2; --no-rho2 skips it) ...",
                                   lambda: mean_square_reference(sc, last.h_s, settings.rho2_bins))),
        "per_run": per_run,
        "engine": engine,
        "timing": {"runs_wall_s": runs_wall, "estimate_wall_s": t_est,
                   "per_run_wall_s_mean": float(np.mean([r["wall_s"] for r in results])),
                   "per_run_wall_s_max": float(np.max([r["wall_s"] for r in results]))},
    }
    ms = out["mean_square"]
    if "seconds" in ms:
        out["timing"]["rho2_wall_s"] = ms.pop("seconds")
    g = out["estimate"].get("growth_rate_per_s")
    if ms.get("available") and g is not None:
        lo, hi = out["estimate"]["ci_per_s"]
        ms["inside_ci"] = bool(lo <= ms["log_rho2_over_h_per_s"] <= hi)
    out["series"] = {"t_s": t, "mean_sq": est["mean_sq"], "band_lo": est.get("band_lo"),
                     "band_hi": est.get("band_hi"), "finite_runs": np.isfinite(S).sum(axis=0)}
    return out


def _with_note(show: bool, note: str, fun):
    if show:
        print(note, file=sys.stderr, flush=True)
    return fun()


def _leg_dict(leg) -> dict:
    d = {"delay_kind": leg.delay_kind, "nominal_delay_s": leg.nominal_delay_s}
    if leg.delay_kind == "constant":
        d["delay_s"] = leg.delay_s
    elif leg.delay_kind == "normal":
        d.update(delay_s=leg.delay_s, delay_std_s=leg.delay_std_s)
    elif leg.delay_kind == "uniform":
        d.update(delay_min_s=leg.delay_min_s, delay_max_s=leg.delay_max_s)
    else:
        d["trace_len"] = len(leg.trace_s)
    if leg.jitter_s:
        d["jitter_s"] = leg.jitter_s
    if leg.loss_probability:
        d["loss_probability"] = leg.loss_probability
    if leg.dos:
        d["dos_windows"] = len(leg.dos)
    return d


# --- outputs -----------------------------------------------------------------------------------------------
def numbers(result: dict) -> dict:
    """Everything of a result that must not depend on the engine (what the tests compare with ==)."""
    return {k: v for k, v in json_ready(result).items() if k not in ("engine", "timing")}


def json_ready(result: dict) -> dict:
    out = {k: v for k, v in result.items() if k != "series"}
    return json.loads(json.dumps(out, default=_json_default, allow_nan=True))


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_outputs(result: dict, out_dir, plot: bool = True) -> dict[str, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / "montecarlo.json", "csv": out / "montecarlo.csv"}
    paths["json"].write_text(json.dumps(json_ready(result), indent=1, default=_json_default) + "\n")
    s, est = result["series"], result["estimate"]
    lam, c = est.get("growth_rate_per_s"), est.get("intercept")
    win = est.get("fit_window_s")
    with paths["csv"].open("w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["t_s", "mean_sq", "band_lo", "band_hi", "finite_runs", "in_fit", "fit_sq"])
        for k, tk in enumerate(s["t_s"]):
            inside = win is not None and win[0] - 1e-9 <= tk <= win[1] + 1e-9
            wr.writerow([f"{tk:.6f}", _g(s["mean_sq"][k]), _g(None if s["band_lo"] is None else s["band_lo"][k]),
                         _g(None if s["band_hi"] is None else s["band_hi"][k]), int(s["finite_runs"][k]),
                         int(inside), _g(math.exp(c + lam * tk)) if inside else ""])
    if plot:
        paths["png"] = out / "montecarlo.png"
        _plot(result, paths["png"])
    return paths


def _g(v) -> str:
    return "" if v is None else f"{float(v):.10g}"


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s, est = result["series"], result["estimate"]
    t, m = np.asarray(s["t_s"]), np.asarray(s["mean_sq"])
    fig, ax = plt.subplots(figsize=(8, 4.8))
    pos = np.isfinite(m) & (m > 0)
    if s["band_lo"] is not None:
        lo, hi = np.asarray(s["band_lo"]), np.asarray(s["band_hi"])
        okb = pos & np.isfinite(lo) & np.isfinite(hi) & (lo > 0)
        ax.fill_between(t[okb], lo[okb], hi[okb], color="tab:blue", alpha=0.2, lw=0,
                        label=f"{100 * est['confidence']:.0f} % band of the mean (bootstrap over runs)")
    ax.semilogy(t[pos], m[pos], color="tab:blue", lw=1.2, label=f"mean of ||x - x_op||^2 over {result['runs']} runs")
    lam = est.get("growth_rate_per_s")
    text = []
    if lam is not None:
        a, b = est["fit_window_s"]
        tt = np.linspace(a, b, 50)
        lo_, hi_ = est["ci_per_s"]
        ax.semilogy(tt, np.exp(est["intercept"] + lam * tt), color="black", lw=1.4, ls="--", zorder=5,
                    label="least-squares fit over the shaded window")
        text.append(f"Monte-Carlo: {lam:+.5f} 1/s, {100 * est['confidence']:.0f} % CI [{lo_:+.5f}, {hi_:+.5f}]")
        mid = 0.5 * (a + b)
        y_mid = est["intercept"] + lam * mid
        ms = result.get("mean_square", {})
        if ms.get("available"):
            r = ms["log_rho2_over_h_per_s"]
            ax.semilogy(tt, np.exp(y_mid + r * (tt - mid)), color="tab:red", ls="-", lw=1.2, zorder=4,
                        label="slope log(rho2)/h (mean-square analysis)")
            text.append(f"log(rho2)/h: {r:+.5f} 1/s (rho2 = {ms['rho2']:.5f})")
        det = result.get("deterministic", {})
        if det.get("available"):
            r = det["sq_growth_rate_per_s"]
            ax.semilogy(tt, np.exp(y_mid + r * (tt - mid)), color="tab:grey", ls=":", lw=1.5, zorder=4,
                        label="slope 2 log(rho)/h (constant mean delay)")
            text.append(f"2 log(rho)/h at the mean delay: {r:+.5f} 1/s")
        ax.axvspan(a, b, color="0.92", zorder=0)
    else:
        text.append(f"no estimate: {est.get('reason', '')}")
    ax.text(0.02, 0.03, "\n".join(text), transform=ax.transAxes, fontsize=8, va="bottom", ha="left",
            family="monospace", bbox={"facecolor": "white", "edgecolor": "0.7", "alpha": 0.9})
    cy = result["cyber"]
    ax.set_title(f"{result['scenario']}: second moment, {result['plant']} plant, h = {cy['h_s']:g} s, "
                 f"mean delay {cy['nominal_total_delay_s'] * 1e3:.0f} ms", fontsize=10)
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("||x(t_k) - x_op||^2")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
