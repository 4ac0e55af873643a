"""Offline hybrid simulation of networked microgrids (scenario field ``microgrids: M``, M ≥ 2).

The plant is `sim_plant.networked_sim.NetworkedPlantModel` (M copies of the scenario's case joined by tie
lines, `sim_plant.networked.NetworkSpec` defaults: ring for M ≥ 3, 3.5 + 11.3j Ω ties at the PCCs, loads of
copy i > 1 scaled by U[0.9, 1.1] with seed 0, an alternating ±0.05 p.u. tie schedule) integrated by
`NetworkedSimulator` (sparse Jacobian, SuperLU). Every microgrid ("area" mg1..mgM) has what the single
microgrid has in `analysis.hybrid`, with the same rules and event order:

* its PCC reporter (f_pcc, v_pcc and the tie-line power P_tie it measures at the PCC, the tie bus) and one LC
  per generator, all sampled at the common sample instants;
* its own cyber link (one leg per endpoint; area 1's random streams are the scenario seed's, as in the single
  microgrid, area i's those of `controllers.networked_loop.area_seed(seed, i)`);
* its own MGC (`controllers.sample_sets.SampleSets` with `controllers.control_law.TieBiasController`): PI on
  the area control error f_pcc + (P_tie − P_tie,sched)/β and on v_pcc, dispatch by rating within the area,
  commands to its own LCs only. β = `controllers.networked_loop.TIE_BIAS_FACTOR` × Σ S_g/(S_base R_g), the
  schedule the operating point's tie flows: the law `analysis.large_ncs` linearises.

The controller parameters of each area are calibrated on its own copy's operating point
(`control_params_from_case`), as the single microgrid's are. Scenario events name the copy, "mg2/restore_671"; an
event without a copy ("restore_671") is mg1's, so a single-microgrid scenario runs networked unchanged.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass, field, replace

import numpy as np

from controllers.control_law import LocalController, TieBiasController
from controllers.network_model import CyberLink
from controllers.networked_loop import NetworkedLoop, area_seed
from controllers.networked_loop import build_networked_loop as _build_loop
from controllers.sample_sets import SampleSets, SetComputed
from sim_plant.errors import SimulationDiverged
from sim_plant.schedule import PLANT_TIMES, PRIORITY, SampleSchedule

from .hybrid import SampleLog
from .scenario import Scenario, ScenarioError


def build_networked_loop(scenario: Scenario, n_microgrids: int | None = None) -> NetworkedLoop:
    M = scenario.microgrids if n_microgrids is None else n_microgrids
    if scenario.plant_model != "balanced":
        raise ScenarioError("plant_model", f"networked microgrids (microgrids: {M}) are built from the balanced "
                            f"plant model only (got {scenario.plant_model!r})")
    return _build_loop(scenario.case, scenario.loads, M, scenario.mgc_pi)


@dataclass
class _Area:
    name: str
    gens: list[str]
    sources: list[str]
    link: CyberLink
    sets: SampleSets
    lcs: dict[str, LocalController]
    out0: int                 # index of its f_pcc in the plant outputs
    tie_out: int              # index of its p_tie in the plant outputs
    u0: int                   # index of its first input
    samples: dict[int, SampleLog] = field(default_factory=dict)
    fallback: dict[str, bool] = field(default_factory=dict)


@dataclass
class NetworkedResult:
    scenario: Scenario
    t_s: np.ndarray
    outputs: np.ndarray
    inputs: np.ndarray
    output_names: list[str]
    input_names: list[str]
    samples: dict[str, list[SampleLog]]     # per area
    link_stats: dict[str, dict]
    counters: dict
    diverged: dict | None
    plant_events: list[tuple[float, str]]
    wall_s: float
    n_states: int
    solver: dict


class NetworkedHybridSimulation:
    """The areas' reporters, links, MGCs and LCs around one networked plant, on one event queue (the single
    microgrid's `analysis.hybrid.HybridSimulation`, per area)."""

    def __init__(self, scenario: Scenario, plant, loop: NetworkedLoop):
        self.sc, self.plant, self.loop = scenario, plant, loop
        M = loop.net.M
        ng = loop.net.ng
        self.areas: list[_Area] = []
        pert = [(pt.at_s, pt.delta_f_pu, pt.delta_v_pu) for pt in scenario.perturbations]
        for i, p in enumerate(loop.params):
            gens = list(p.generators)
            sources = ["PCC", *gens]
            link = CyberLink(replace(scenario.phases[0].link, seed=area_seed(scenario.seed, i)), sources)
            sets = SampleSets(p, sources, [(ph.start_s, ph.h_s) for ph in scenario.phases], scenario.mgc_deadline_s,
                              pert, controller=TieBiasController, p_tie_sched_pu=float(loop.p_tie_sched_pu[i]),
                              tie_bias_pu=float(loop.tie_bias_pu[i]))
            lcs = {g: LocalController(p, g, scenario.lc_timeout_s, scenario.phases[0].h_s, scenario.envelope)
                   for g in gens}
            self.areas.append(_Area(f"mg{i + 1}", gens, sources, link, sets, lcs, out0=i * (2 + 2 * ng),
                                    tie_out=M * (2 + 2 * ng) + i, u0=i * 2 * ng, fallback={g: False for g in gens}))
        self._u = np.concatenate([[lc.references[0] for lc in a.lcs.values()] +
                                  [lc.references[1] for lc in a.lcs.values()] for a in self.areas])
        self._heap: list = []
        self._seq = 0
        self.schedule = SampleSchedule()
        self.counters = {"stale_reports": 0, "stale_commands": 0, "incomplete_samples": 0, "fallback_entries": 0,
                         "samples": 0, "commands_applied": 0}
        self.plant_events: list[tuple[float, str]] = []

    def _push(self, t: float, kind: str, payload=None) -> None:
        heapq.heappush(self._heap, (t, PRIORITY[kind], self._seq, kind, payload))
        self._seq += 1

    def _next_set(self):
        """The area whose MGC queue holds the earliest event (ties: the lower area), and its key."""
        best = None
        for a in self.areas:
            key = a.sets.next_key()
            if key is not None and (best is None or key < best[1]):
                best = (a, key)
        return best

    def run(self, trace) -> dict | None:
        sc = self.sc
        for ev in sc.events:
            self._push(ev.at_s, "plant_event", ev.event)
        for i, ph in enumerate(sc.phases):
            self._push(ph.start_s, "phase", i)
        self._push(sc.duration_s, "end")
        try:
            while self._heap:
                nxt = self._next_set()
                if nxt is not None and nxt[1] < self._heap[0][:2]:
                    self._on_set_computed(nxt[0], nxt[0].sets.process_next())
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
                self.counters[key] = sum(a.sets.counters[key] for a in self.areas)
        return None

    def _on_plant_event(self, t: float, name: str) -> None:
        self.plant.apply_event(name)
        self.plant_events.append((t, name))

    def _on_phase(self, t: float, index: int) -> None:
        ph = self.sc.phases[index]
        for a in self.areas:
            if index > 0:
                a.link.reconfigure("up", ph.link.up)
                a.link.reconfigure("down", ph.link.down)
            for lc in a.lcs.values():
                lc.set_period(ph.h_s)
        self._push(t, "sample", self.schedule.start_phase(ph.start_s, ph.h_s))

    def _on_sample(self, t: float, payload) -> None:
        due = self.schedule.take_and_queue_next(payload, self._push)
        if due is None:
            return
        k, h = due.k, due.h_s
        self.counters["samples"] += 1
        y = self.plant.outputs()
        for a in self.areas:
            o, ng = a.out0, len(a.gens)
            values = {"PCC": (float(y[o]), float(y[o + 1]), float(y[a.tie_out]))}
            for i, g in enumerate(a.gens):
                values[g] = (float(y[o + 2 + i]), float(y[o + 2 + ng + i]))
            log = SampleLog(k, t, h_s=h, values=values)
            a.samples[k] = log
            for src in a.sources:
                t_del = a.link.up[src].transit(t)
                log.reports_delivered_s[src] = t_del
                if t_del is not None:
                    a.sets.add_report(k, src, values[src], t_del)
            a.sets.add_sample(k, t, h)
            for g, lc in a.lcs.items():
                if lc.check_timeout(t) and not a.fallback[g]:
                    self.counters["fallback_entries"] += 1
                a.fallback[g] = lc.fallback

    def _on_set_computed(self, a: _Area, c: SetComputed | None) -> None:
        if c is None:
            return
        log = a.samples[c.k]
        log.computed_s, log.complete = c.t_s, c.complete
        for cmd in c.commands:
            t_del = a.link.down[cmd.generator].transit(c.t_s)
            log.commands_delivered_s[cmd.generator] = t_del
            if t_del is not None:
                self._push(t_del, "command", (a, cmd))

    def _on_command(self, t: float, payload) -> None:
        a, cmd = payload
        lc = a.lcs[cmd.generator]
        if a.link.config.reorder == "drop_stale" and cmd.sample_index <= lc.last_sample_index:
            self.counters["stale_commands"] += 1
            return
        w, v = lc.apply(cmd, t, a.samples[cmd.sample_index].values[cmd.generator][1])
        i, ng = a.gens.index(cmd.generator), len(a.gens)
        self._u = self._u.copy()
        self._u[a.u0 + i], self._u[a.u0 + ng + i] = w, v
        a.samples[cmd.sample_index].applied_s[cmd.generator] = t
        self.counters["commands_applied"] += 1


def run_networked_scenario(scenario: Scenario, n_microgrids: int | None = None) -> NetworkedResult:
    """Build the networked plant of the scenario (``microgrids``, or ``n_microgrids``) and run the scenario."""
    from sim_plant.networked_sim import NetworkedSimulator
    from sim_plant.simulate import Trace

    from .hybrid import _thin

    loop = build_networked_loop(scenario, n_microgrids)
    model = loop.model
    # an event that names no copy is mg1's (a single-microgrid scenario run networked: its events stay in mg1)
    scenario = replace(scenario, events=tuple(ev if "/" in ev.event else replace(ev, event=f"mg1/{ev.event}")
                                              for ev in scenario.events))
    for i, ev in enumerate(scenario.events):
        if ev.event not in model.events:
            raise ScenarioError(f"events[{i}].event", f"unknown event {ev.event!r} of the networked plant "
                                f"(known: 'mg<i>/<event>' with i in 1..{loop.net.M} and the events of "
                                f"{loop.net.base_case.name}: {', '.join(loop.net.base_case.events)})")
    plant = NetworkedSimulator(model, dt_s=scenario.dt_s, op=loop.op)
    sim = NetworkedHybridSimulation(scenario, plant, loop)
    trace = Trace()
    t0 = time.perf_counter()
    diverged = sim.run(trace)
    wall = time.perf_counter() - t0
    t = np.array(trace.t_s)
    outs = np.array(trace.outputs) if trace.outputs else np.zeros((0, len(model.output_names)))
    ins = np.array(trace.inputs) if trace.inputs else np.zeros((0, model.nu))
    if t.size and scenario.record_interval_s > scenario.dt_s * 1.5:
        keep = _thin(t, scenario.record_interval_s)
        t, outs, ins = t[keep], outs[keep], ins[keep]
    st = plant.stats
    return NetworkedResult(
        scenario, t, outs, ins, model.output_names, model.input_names,
        {a.name: [a.samples[k] for k in sorted(a.samples)] for a in sim.areas},
        {a.name: a.link.stats() for a in sim.areas}, sim.counters, diverged, sim.plant_events, wall,
        model.nx, {"steps": st.steps, "newton_iterations": st.newton_iterations, "jacobians": st.jacobians,
                   "step_halvings": st.step_halvings, "events": st.events})


def write_networked_outputs(result: NetworkedResult, out_dir, plot: bool = True) -> dict:
    """trajectory.csv (t_s, every output, every input), summary.json and, unless ``plot`` is off, a PNG of
    each microgrid's PCC frequency and voltage and the tie powers."""
    import json
    from pathlib import Path

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    header = ["t_s", *result.output_names, *result.input_names]
    data = np.column_stack([result.t_s, result.outputs, result.inputs]) if result.t_s.size else np.zeros((0, 0))
    paths["trajectory"] = out / "trajectory.csv"
    with open(paths["trajectory"], "w") as fh:
        fh.write(",".join(header) + "\n")
        for row in data:
            fh.write(",".join(repr(float(v)) for v in row) + "\n")
    names = result.output_names
    per_mg = {}
    for mg in result.samples:
        f = result.outputs[:, names.index(f"f_pcc_{mg}")]
        v = result.outputs[:, names.index(f"v_pcc_{mg}")]
        ptie = result.outputs[:, names.index(f"p_tie_{mg}")]
        per_mg[mg] = {"f_min_pu": float(f.min()), "f_max_pu": float(f.max()), "f_end_pu": float(f[-1]),
                      "v_min_pu": float(v.min()), "v_max_pu": float(v.max()), "v_end_pu": float(v[-1]),
                      "p_tie_start_pu": float(ptie[0]), "p_tie_end_pu": float(ptie[-1]),
                      "samples_computed": sum(s.computed_s is not None for s in result.samples[mg])}
    simulated = float(result.t_s[-1]) if result.t_s.size else 0.0
    summary = {"scenario": result.scenario.name, "microgrids": len(result.samples), "n_states": result.n_states,
               "simulated_s": simulated, "wall_s": result.wall_s,
               "real_time_factor": simulated / max(result.wall_s, 1e-12), "diverged": result.diverged,
               "counters": result.counters, "solver": result.solver,
               "plant_events": [[t, n] for t, n in result.plant_events], "microgrid": per_mg,
               "link": result.link_stats}
    paths["summary"] = out / "summary.json"
    paths["summary"].write_text(json.dumps(summary, indent=2) + "\n")
    if plot and result.t_s.size:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        for mg in result.samples:
            ax[0].plot(result.t_s, result.outputs[:, names.index(f"f_pcc_{mg}")], lw=0.8, label=mg)
            ax[1].plot(result.t_s, result.outputs[:, names.index(f"v_pcc_{mg}")], lw=0.8, label=mg)
            ax[2].plot(result.t_s, result.outputs[:, names.index(f"p_tie_{mg}")], lw=0.8, label=mg)
        for a, lab in zip(ax, ("f_pcc [pu]", "v_pcc [pu]", "P_tie out [pu]"), strict=True):
            a.set_ylabel(lab)
            a.grid(alpha=0.3)
        if len(result.samples) <= 10:
            ax[0].legend(fontsize=7, ncol=5)
        ax[2].set_xlabel("t [s]")
        fig.suptitle(f"{result.scenario.name}: {len(result.samples)} networked microgrids, n = {result.n_states}")
        fig.tight_layout()
        paths["plot"] = out / "networked.png"
        fig.savefig(paths["plot"], dpi=110)
        plt.close(fig)
    return paths
