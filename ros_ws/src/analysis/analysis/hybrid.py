"""Offline hybrid simulation: the plant, the real control law, and the cyber link, event by event.

Reporters sample the plant synchronously at t_k = t_phase + k*h; each report crosses the uplink;
the MGC computes sample k when its set is complete (or at a deadline, with the last values of the
missing reporters); each command crosses the downlink; the LC applies it the instant it arrives,
so plant inputs switch exactly at the application instants (the plant is integrated up to each
event time and continues from there). Deterministic for a seed. The plant is anything with
``t_s``, ``advance(u, t_end_s)``, ``outputs()`` and ``apply_event(name)``: the nonlinear
``sim_plant.simulate.Simulator`` or ``LinearPlant`` below.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from controllers.control_law import ControlParams, LocalController
from controllers.network_model import CyberLink
from controllers.sample_sets import SampleSets, SetComputed
from sim_plant.errors import SimulationDiverged
from sim_plant.schedule import PLANT_TIMES, PRIORITY, SampleSchedule

from .scenario import Scenario


class LinearPlant:
    """x' = A x + B (u - u0), y = y0 + C x + D (u - u0): the linearised plant, propagated exactly."""

    def __init__(self, lin):
        self.lin = lin
        self.A, self.B, self.C, self.D = lin.A, lin.B, lin.C, lin.D
        self.u0, self.y0 = np.asarray(lin.u0, float), np.asarray(lin.y0, float)
        self.x = np.zeros(lin.A.shape[0])
        self.t_s = 0.0
        self._u = self.u0.copy()
        self._cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    def _zoh(self, dt: float):
        hit = self._cache.get(dt)
        if hit is None:
            n, m = self.B.shape
            M = expm(np.block([[self.A, self.B], [np.zeros((m, n + m))]]) * dt)
            hit = (M[:n, :n], M[:n, n:])
            if len(self._cache) < 256:
                self._cache[dt] = hit
        return hit

    def advance(self, u, t_end_s: float, trace=None):
        dt = t_end_s - self.t_s
        self._u = np.asarray(u, float)
        if dt > 0:
            Ad, Bd = self._zoh(dt)
            self.x = Ad @ self.x + Bd @ (self._u - self.u0)
            self.t_s = t_end_s
            if trace is not None:
                trace.t_s.append(self.t_s)
                trace.outputs.append(self.outputs())
                trace.inputs.append(self._u.copy())
        return self

    def outputs(self) -> np.ndarray:
        return self.y0 + self.C @ self.x + self.D @ (self._u - self.u0)

    def apply_event(self, name: str) -> None:
        raise ValueError(f"the linear plant has no network events (got {name!r})")


@dataclass
class SampleLog:
    k: int
    sampled_s: float
    reports_delivered_s: dict[str, float | None] = field(default_factory=dict)
    computed_s: float | None = None
    complete: bool = False
    commands_delivered_s: dict[str, float | None] = field(default_factory=dict)
    applied_s: dict[str, float] = field(default_factory=dict)
    h_s: float = 0.0
    values: dict[str, tuple] = field(default_factory=dict)  # what each reporter sampled


@dataclass
class HybridResult:
    scenario: Scenario
    t_s: np.ndarray
    outputs: np.ndarray        # (T, 2 + 2 ng): f_pcc, v_pcc, P_i, Q_i (system base)
    inputs: np.ndarray         # (T, 2 ng)
    output_names: list[str]
    input_names: list[str]
    samples: list[SampleLog]
    link_stats: dict
    counters: dict
    diverged: dict | None
    plant_events: list[tuple[float, str]]
    wall_s: float = 0.0
    s_ratio: np.ndarray | None = None  # generator ratings on the system base

    def achieved_delays_s(self) -> np.ndarray:
        """Sample-to-application delay of every applied command."""
        return np.array([t - s.sampled_s for s in self.samples for t in s.applied_s.values()])


class HybridSimulation:
    def __init__(self, scenario: Scenario, plant, params: ControlParams, output_names: list[str],
                 input_names: list[str]):
        self.sc, self.plant, self.params = scenario, plant, params
        self.output_names, self.input_names = output_names, input_names
        self.gens = list(params.generators)
        self.sources = ["PCC", *self.gens]
        self.link = CyberLink(scenario.phases[0].link, self.sources)
        # the MGC: its sample-set rules are the graph's (controllers.sample_sets)
        self.sets = SampleSets(params, self.sources, [(ph.start_s, ph.h_s) for ph in scenario.phases],
                               scenario.mgc_deadline_s,
                               [(pt.at_s, pt.delta_f_pu, pt.delta_v_pu) for pt in scenario.perturbations])
        self.lcs = {g: LocalController(params, g, scenario.lc_timeout_s, scenario.phases[0].h_s, scenario.envelope)
                    for g in self.gens}
        self._heap: list = []
        self._seq = 0
        self.samples: dict[int, SampleLog] = {}
        self.schedule = SampleSchedule()
        self._u = np.array([lc.references[0] for lc in self.lcs.values()] +
                           [lc.references[1] for lc in self.lcs.values()])
        self.counters = {"stale_reports": 0, "stale_commands": 0, "incomplete_samples": 0,
                         "fallback_entries": 0, "samples": 0, "commands_applied": 0}
        self._fallback = {g: False for g in self.gens}
        self.plant_events: list[tuple[float, str]] = []

    @property
    def _phase_gen(self) -> int:  # the generation of the sample events still due (tests look at it)
        return self.schedule.generation

    # --- event queue ------------------------------------------------------------------------------
    def _push(self, t: float, kind: str, payload=None) -> None:
        heapq.heappush(self._heap, (t, PRIORITY[kind], self._seq, kind, payload))
        self._seq += 1

    def run(self, trace) -> dict | None:
        sc = self.sc
        for ev in sc.events:
            self._push(ev.at_s, "plant_event", ev.event)
        for i, ph in enumerate(sc.phases):
            self._push(ph.start_s, "phase", i)
        self._push(sc.duration_s, "end")
        try:
            while self._heap:
                # the MGC's queue and this one have no priority in common: merged by (time, priority)
                key = self.sets.next_key()
                if key is not None and key < self._heap[0][:2]:
                    self._on_set_computed(self.sets.process_next())
                    continue
                t, _, _, kind, payload = heapq.heappop(self._heap)
                if t > sc.duration_s:
                    break
                if kind in PLANT_TIMES:
                    self.plant.advance(self._u, t, trace)
                if kind == "end":
                    break
                getattr(self, f"_on_{kind}")(t, payload)
        except SimulationDiverged as exc:
            return {"t_s": exc.t_s, "variable": exc.variable, "value": exc.value, "message": str(exc)}
        finally:
            for key in ("stale_reports", "incomplete_samples"):
                self.counters[key] = self.sets.counters[key]
        return None

    # --- handlers ---------------------------------------------------------------------------------
    def _on_plant_event(self, t: float, name: str) -> None:
        self.plant.apply_event(name)
        self.plant_events.append((t, name))

    def _on_phase(self, t: float, index: int) -> None:
        ph = self.sc.phases[index]
        if index > 0:
            self.link.reconfigure("up", ph.link.up)
            self.link.reconfigure("down", ph.link.down)
        for lc in self.lcs.values():
            lc.set_period(ph.h_s)
        self._push(t, "sample", self.schedule.start_phase(ph.start_s, ph.h_s))

    def _on_sample(self, t: float, payload) -> None:
        due = self.schedule.take_and_queue_next(payload, self._push)
        if due is None:
            return  # schedule of a phase that has ended
        k, h = due.k, due.h_s
        self.counters["samples"] += 1
        y = self.plant.outputs()
        ng = len(self.gens)
        values = {"PCC": (float(y[0]), float(y[1]))}
        for i, g in enumerate(self.gens):
            values[g] = (float(y[2 + i]), float(y[2 + ng + i]))
        log = SampleLog(k, t, h_s=h, values=values)
        self.samples[k] = log
        for src in self.sources:
            t_del = self.link.up[src].transit(t)
            log.reports_delivered_s[src] = t_del
            if t_del is not None:
                self.sets.add_report(k, src, values[src], t_del)
        self.sets.add_sample(k, t, h)
        for g, lc in self.lcs.items():
            if lc.check_timeout(t) and not self._fallback[g]:
                self.counters["fallback_entries"] += 1
            self._fallback[g] = lc.fallback

    def _on_set_computed(self, c: SetComputed | None) -> None:
        if c is None:
            return
        log = self.samples[c.k]
        log.computed_s, log.complete = c.t_s, c.complete
        for cmd in c.commands:
            t_del = self.link.down[cmd.generator].transit(c.t_s)
            log.commands_delivered_s[cmd.generator] = t_del
            if t_del is not None:
                self._push(t_del, "command", cmd)

    def _on_command(self, t: float, cmd) -> None:
        lc = self.lcs[cmd.generator]
        if self.link.config.reorder == "drop_stale" and cmd.sample_index <= lc.last_sample_index:
            self.counters["stale_commands"] += 1
            return
        # the LC's own Q in the sample the command was computed from (local, no network)
        w, v = lc.apply(cmd, t, self.samples[cmd.sample_index].values[cmd.generator][1])
        i = self.gens.index(cmd.generator)
        self._u = self._u.copy()
        self._u[i], self._u[len(self.gens) + i] = w, v
        self.samples[cmd.sample_index].applied_s[cmd.generator] = t
        self.counters["commands_applied"] += 1


def run_scenario(scenario: Scenario, plant_kind: str = "nonlinear", progress: bool = False) -> HybridResult:
    """Build the plant of the scenario's case and run the scenario."""
    import time

    from controllers.closed_loop import build_closed_loop
    from sim_plant.simulate import Simulator, Trace

    from .scenario import require_single_microgrid

    require_single_microgrid(scenario, "analysis.hybrid.run_scenario")  # networked: analysis.networked_hybrid
    loop = build_closed_loop(scenario.case, scenario.loads, plant_model=scenario.plant_model)
    case, model, op, params = loop.case, loop.model, loop.op, loop.params
    if scenario.mgc_pi is not None:  # the scenario's MGC tuning (mgc.pi) instead of the case's
        from dataclasses import replace

        params = replace(params, **scenario.mgc_pi)
    for i, ev in enumerate(scenario.events):
        if ev.event not in case.events:
            from .scenario import ScenarioError

            raise ScenarioError(f"events[{i}].event", f"unknown event {ev.event!r} of case {case.name} "
                                f"(known: {', '.join(case.events)})")
    if plant_kind == "nonlinear":
        plant = Simulator(model, dt_s=scenario.dt_s, op=op)
    elif plant_kind == "linear":
        from sim_plant.linearize import linearize

        plant = LinearPlant(linearize(model, op))
    else:
        raise ValueError(f"plant_kind must be 'nonlinear' or 'linear' (got {plant_kind!r})")
    sim = HybridSimulation(scenario, plant, params, model.output_names, model.input_names)
    trace = Trace()
    t0 = time.perf_counter()
    diverged = sim.run(trace)
    wall = time.perf_counter() - t0
    t = np.array(trace.t_s)
    outs = np.array(trace.outputs) if trace.outputs else np.zeros((0, len(model.output_names)))
    ins = np.array(trace.inputs) if trace.inputs else np.zeros((0, model.nu))
    # Keep one sample per record interval (the plant may step finer than what a person looks at).
    if t.size and scenario.record_interval_s > scenario.dt_s * 1.5:
        keep = _thin(t, scenario.record_interval_s)
        t, outs, ins = t[keep], outs[keep], ins[keep]
    return HybridResult(scenario, t, outs, ins, model.output_names, model.input_names,
                        [sim.samples[k] for k in sorted(sim.samples)], sim.link.stats(), sim.counters, diverged,
                        sim.plant_events, wall, params.s_ratio)


def _thin(t: np.ndarray, interval: float) -> np.ndarray:
    slots = np.floor(t / interval + 1e-9)
    keep = np.ones(t.size, bool)
    keep[1:] = slots[1:] != slots[:-1]
    return keep


def lifted_reference(lin, params: ControlParams, h_s: float, tau_s: float, k_max: int, xi0=(0.0, 0.0)):
    """x(kh) of the linear loop from the analyser's exact transition matrix, for checking the simulator:
    zero initial plant deviation, controller integrators xi0."""
    from controllers.control_law import discrete_state_space

    from .ncs import transition_matrix_dynamic

    Ac, Bc, Cc, Dc = discrete_state_space(params, h_s)
    M = transition_matrix_dynamic(lin.A, lin.B, lin.C, Ac, Bc, Cc, Dc, h_s, tau_s)
    n = lin.A.shape[0]
    z = np.zeros(M.shape[0])
    z[n:n + len(xi0)] = xi0  # lifted state [x; xi; u_(k-1); ...]
    out = [z[:n].copy()]
    for _ in range(k_max):
        z = M @ z
        out.append(z[:n].copy())
    return np.array(out), M

