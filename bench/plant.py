"""Benchmark: nonlinear plant speed (real-time factor) and linearisation time, built-in case.

Targets (plant-model issue): >= 100x faster than real time with fixed inputs, linearisation < 1 s.
Three-phase plant (issue 12): >= 20x real time on the 900 s restoration with fixed inputs, printed beside the
balanced plant's on the same run, with their ratio.
Baselines measured in the same run: the wall clock itself (real-time factor = simulated s / wall s)
and, for the linearisation, the straightforward method (central finite differences of the reduced
nonlinear model, solving the network at every point).
"""

from __future__ import annotations

import time

import numpy as np

from sim_plant.case import load_case
from sim_plant.linearize import linearize, reference_transform
from sim_plant.model import PlantModel
from sim_plant.simulate import Simulator
from sim_plant.three_phase_model import ThreePhasePlantModel


def best_of(n, fn):
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def run_fixed_inputs(case, t_end_s: float, event_at_s: float | None):
    sim = Simulator(PlantModel(case))
    if event_at_s is not None:
        sim.advance(sim.u0, event_at_s)
        sim.apply_event("restore_671")
    sim.advance(sim.u0, t_end_s)
    return sim


def run_restoration(model_cls, case):
    """The restoration scenario's plant with its inputs held: 900 s, 671 picked up at 300 s, 675 at 600 s."""
    sim = Simulator(model_cls(case))
    for t_ev, ev in ((300.0, "restore_671"), (600.0, "restore_675")):
        sim.advance(sim.u0, t_ev)
        sim.apply_event(ev)
    sim.advance(sim.u0, 900.0)
    return sim


def fd_linearisation(case):
    """Baseline: central differences of the reduced nonlinear model (network re-solved per point)."""
    m = PlantModel(case)
    op = m.initialise()
    T, p = reference_transform(m)
    Ti = np.linalg.inv(T)
    keep = [i for i in range(m.nx) if i != p]
    z0 = T @ op.x
    sim = Simulator(m, op=op)

    def rhs(zr):
        z = z0.copy()
        z[keep] = zr
        sim.state.x = Ti @ z
        sim.state.y = op.y.copy()
        sim.solve_network()
        return (T @ m.f(sim.state.x, sim.state.y, op.u))[keep]

    eps = 1e-6
    cols = []
    for j in range(len(keep)):
        e = np.zeros(len(keep))
        e[j] = eps
        cols.append((rhs(z0[keep] + e) - rhs(z0[keep] - e)) / (2 * eps))
    return np.array(cols).T


def main() -> None:
    case = load_case()
    t_sim = 120.0
    wall_steady = best_of(3, lambda: run_fixed_inputs(case, t_sim, None))
    wall_event = best_of(3, lambda: run_fixed_inputs(case, t_sim, 5.0))
    sim = run_fixed_inputs(case, t_sim, 5.0)
    print(f"plant, fixed inputs, {t_sim:.0f} s simulated, dt = {sim.dt_s} s "
          f"({sim.stats.steps} steps, {sim.stats.newton_iterations} Newton iterations, "
          f"{sim.stats.jacobians} Jacobians)")
    print(f"  steady operating point : {wall_steady:.3f} s wall -> real-time factor {t_sim / wall_steady:7.1f}x "
          f"(target >= 100x: ratio to target {t_sim / wall_steady / 100:.2f})")
    print(f"  load pick-up at 5 s    : {wall_event:.3f} s wall -> real-time factor {t_sim / wall_event:7.1f}x "
          f"(target >= 100x: ratio to target {t_sim / wall_event / 100:.2f})")
    # Wall and CPU time of this process (on a shared machine the wall clock also counts other people's jobs).
    walls, cpus = {}, {}
    for name, cls in (("balanced", PlantModel), ("three_phase", ThreePhasePlantModel)):
        w, c = [], []
        for _ in range(2):
            t0, c0 = time.perf_counter(), time.process_time()
            run_restoration(cls, case)
            w.append(time.perf_counter() - t0)
            c.append(time.process_time() - c0)
        walls[name], cpus[name] = min(w), min(c)
    print("900 s restoration, fixed inputs (671 at 300 s, 675 at 600 s), model built and initialised in the time:")
    for name in walls:
        target = "" if name == "balanced" else (f" (target >= 20x: ratio to target {900.0 / walls[name] / 20:.2f} "
                                                f"wall, {900.0 / cpus[name] / 20:.2f} CPU)")
        print(f"  {name:<11}: {walls[name]:6.2f} s wall -> real-time factor {900.0 / walls[name]:7.1f}x; "
              f"{cpus[name]:6.2f} s CPU -> {900.0 / cpus[name]:7.1f}x{target}")
    print(f"  three-phase / balanced time: {walls['three_phase'] / walls['balanced']:.2f} wall, "
          f"{cpus['three_phase'] / cpus['balanced']:.2f} CPU")
    t_lin = best_of(5, lambda: linearize(PlantModel(case)))
    t_fd = best_of(1, lambda: fd_linearisation(case))
    print(f"linearisation (complex step, incl. initialisation): {t_lin * 1e3:.1f} ms (target < 1000 ms); "
          f"finite-difference baseline {t_fd * 1e3:.1f} ms -> {t_fd / t_lin:.1f}x faster")


if __name__ == "__main__":
    main()
