"""The three-phase (unbalanced) dynamic plant, sim_plant.three_phase_model.ThreePhasePlantModel.

References, none of them the model under test: the balanced PlantModel on a three-phase network built to be
its equivalent (transposed lines with Zs - Zm = the case's Z1 and a mutual Zm = (Z0 - Z1)/3 with Z0 = 3 Z1,
balanced wye loads of the case's P, Q and model, the case's capacitors, shunts and transformer); the
islanded three-phase power flow (solve_island) for the equilibrium, sharing and unbalance factors; the
balanced model's modes for the linearisation on the real feeder.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from analysis.hybrid import run_scenario
from analysis.report_pieces import RESTORATION_STAGES
from analysis.scenario import builtin_scenarios, load_scenario
from controllers.closed_loop import build_closed_loop
from sim_plant import three_phase as tp
from sim_plant.case import load_case
from sim_plant.linearize import linearize
from sim_plant.model import Operating, PlantModel
from sim_plant.powerflow import topology_with
from sim_plant.simulate import Simulator, Trace
from sim_plant.three_phase_model import ThreePhasePlantModel

# Balanced-equivalent network: both models solve their residuals to the simulator's tolerance 1e-9 per step;
# over the runs below the positive-sequence outputs agree to 1.8e-10 and the states to 1.9e-9 (measured, the
# fault run), so 1e-8 is the bound: a factor of 5 above that and over 1e7 below the output swings compared
# (0.18 to 1.7 p.u. peak to peak).
EQUIV_TOL = 1e-8


@pytest.fixture(scope="module")
def case():
    return load_case()


def balanced_equivalent_dss(case) -> str:
    """A DSS script of the balanced case as a three-phase network (see the module docstring)."""
    f_hz = case.f_hz
    out = ["Clear", "New Circuit.balanced_equivalent basekv=4.16 pu=1.0 phases=3 bus1=sourcebus",
           "Set Voltagebases=[4.16, 0.48]"]
    for ln in case.lines:
        name = ln.from_bus + ln.to_bus
        if ln.code == "switch":
            out.append(f"New Line.{name} Phases=3 Bus1={ln.from_bus}.1.2.3 Bus2={ln.to_bus}.1.2.3 Switch=y")
            continue
        z1 = complex(ln.r_ohm, ln.x_ohm)
        zm = (3 * z1 - z1) / 3
        zs = z1 + zm
        c_nf = ln.b_us * 1e-6 / (2 * np.pi * f_hz) * 1e9  # per phase, positive sequence (Cm = 0)

        def mat(s, m):
            return f"({s:.17g} | {m:.17g} {s:.17g} | {m:.17g} {m:.17g} {s:.17g})"

        # "l" prefix: not the DSS file's Line.671684, which build_island_network rebuilds from its 2-phase code
        out.append(f"New linecode.c{name} nphases=3 BaseFreq=60\n~ rmatrix = {mat(zs.real, zm.real)}\n"
                   f"~ xmatrix = {mat(zs.imag, zm.imag)}\n~ cmatrix = {mat(c_nf, 0.0)}\n~ units=mi")
        out.append(f"New Line.l{name} Phases=3 Bus1={ln.from_bus}.1.2.3 Bus2={ln.to_bus}.1.2.3 LineCode=c{name} "
                   f"Length=1 units=mi")
    for tr in case.transformers:
        kv = {b.name: b.v_kv for b in case.buses}
        out.append(f"New Transformer.{tr.name.replace('-', '')} Phases=3 Windings=2 XHL={tr.x_pct} "
                   f"Buses=[{tr.from_bus} {tr.to_bus}] Conns=[Wye Wye] kVs=[{kv[tr.from_bus]} {kv[tr.to_bus]}] "
                   f"kVAs=[{tr.s_kva} {tr.s_kva}] %Rs=[{tr.r_pct / 2} {tr.r_pct / 2}]")
    kv = {b.name: b.v_kv for b in case.buses}
    for ld in case.loads:
        if ld.name.startswith("heavy"):
            continue  # not in the DSS file: the model adds it as a balanced wye load itself
        out.append(f"New Load.{ld.name} Bus1={ld.bus} Phases=3 Conn=Wye Model={ld.model} kV={kv[ld.bus]} "
                   f"kW={ld.p_kw} kvar={ld.q_kvar}")
    for cap in case.capacitors:
        out.append(f"New Capacitor.{cap.name} Bus1={cap.bus} phases=3 kVAR={cap.q_kvar} kV={kv[cap.bus]}")
    return "\n".join(out) + "\n"


def _positive_sequence_y(m3: ThreePhasePlantModel, y3: np.ndarray, bus_names: list[str]) -> np.ndarray:
    n = m3.n_nodes
    v = y3[:n] + 1j * y3[n:]
    idx = m3._node_idx
    v1 = np.array([tp.sequence_components([v[idx[(b, k)]] for k in (1, 2, 3)])[1] for b in bus_names])
    return np.concatenate([v1.real, v1.imag])


# ------------------------------------------------------------------------------------------------ (a)

@pytest.mark.parametrize("served", RESTORATION_STAGES)
def test_initial_point_is_an_equilibrium(case, served):
    m = ThreePhasePlantModel(case, topology_with(case, list(served)))
    op = m.initialise()
    f, g = m.fg(op.x, op.y, op.u)
    print(f"stage {served}: max|f| {np.abs(f).max():.2e}, max|g| {np.abs(g).max():.2e}")
    assert np.abs(f).max() < 1e-8
    assert np.abs(g).max() < 1e-9  # the switch's 1.7e5 p.u. admittance times rounding: <= 7.7e-11 measured
    sim = Simulator(m, op=op)  # re-solves the network at t = 0 to 1e-10
    assert np.abs(m.f(sim.state.x, sim.state.y, op.u)).max() < 1e-8
    sim.advance(op.u, 2.0)
    assert np.abs(sim.state.x - op.x).max() < 1e-8
    # Sharing by rating and |V1| = 1 at the PCC (the power flow's conditions), read from the model's outputs.
    out = dict(zip(m.output_names, m.outputs(op.x, op.y), strict=True))
    s = np.array([gen.s_kva for gen in case.generators])
    p = np.array([out[f"p_{gen.name}"] for gen in case.generators])
    q = np.array([out[f"q_{gen.name}"] for gen in case.generators])
    assert np.abs(p / p.sum() / (s / s.sum()) - 1).max() < 1e-7
    assert np.abs(q / q.sum() / (s / s.sum()) - 1).max() < 1e-7
    assert abs(out["v_pcc"] - 1.0) < 1e-9 and out["f_pcc"] == 1.0


# ------------------------------------------------------------------------------------------------ (b)

@pytest.fixture(scope="module")
def equivalent(case):
    text = balanced_equivalent_dss(case)
    topo = topology_with(case, ["671"])
    return PlantModel(case, topo), ThreePhasePlantModel(case, topo, text=text)


def test_balanced_network_starts_at_the_balanced_equilibrium(case, equivalent):
    mb, m3 = equivalent
    ob, o3 = mb.initialise(), m3.initialise()
    # The islanded power flows solve to 1e-8 (sharing, PCC voltage): the operating points agree to that.
    assert np.abs(o3.x - ob.x).max() < 1e-7
    assert np.abs(o3.u - ob.u).max() < 1e-7
    buses = [b.name for b in case.buses]
    assert np.abs(_positive_sequence_y(m3, o3.y, buses) - ob.y).max() < 1e-8
    out3 = m3.outputs(o3.x, o3.y)
    vuf = out3[len(mb.output_names):]
    assert vuf.size == 10 and np.abs(vuf).max() < 1e-9  # a balanced network: no negative sequence


@pytest.mark.parametrize("events", [("restore_675",), ("fault_633", "fault_633_clear"),
                                    ("open_632_633", "close_632_633")])
def test_balanced_network_trajectory_equals_the_balanced_model(case, equivalent, events):
    """From the same state and inputs (the balanced model's operating point), the same events: the three-phase
    model's positive sequence follows the balanced model's trajectory."""
    mb0, m30 = equivalent
    mb = PlantModel(case, mb0.topology)
    m3 = ThreePhasePlantModel(case, m30.topology, text=m30._text)
    ob = mb.initialise()
    o3 = m3.initialise()
    sims = (Simulator(mb, op=ob), Simulator(m3, op=Operating(ob.x.copy(), o3.y, ob.u.copy())))
    traces = (Trace(), Trace())
    t = 0.0
    for ev in events + (None,):
        t += 0.5 if ev is None else 1.0
        for sim, tr in zip(sims, traces, strict=True):
            sim.advance(ob.u, t, trace=tr)
            if ev is not None:
                sim.apply_event(ev)
    tb, t3 = (np.array(tr.t_s) for tr in traces)
    assert np.array_equal(tb, t3)
    xb, x3 = (np.array(tr.states) for tr in traces)
    nb = len(mb.output_names)
    ob_, o3_ = np.array(traces[0].outputs), np.array(traces[1].outputs)[:, :nb]
    dx, dout = np.abs(x3 - xb).max(), np.abs(o3_ - ob_).max()
    swing = np.ptp(ob_, axis=0)
    print(f"{events}: max |dx| {dx:.2e}, max |d outputs| {dout:.2e}, output swings {swing.max():.3g}")
    assert swing.max() > 1e-3  # the events move the plant
    assert dx < EQUIV_TOL and dout < EQUIV_TOL
    buses = [b.name for b in case.buses]
    assert np.abs(_positive_sequence_y(m3, sims[1].state.y, buses) - sims[0].state.y).max() < EQUIV_TOL


# ------------------------------------------------------------------------------------------------ (c)

def _paired_modes(lb, l3):
    eb = np.linalg.eigvals(lb.A)
    e3 = np.linalg.eigvals(l3.A)
    from scipy.optimize import linear_sum_assignment

    cost = np.abs(eb[:, None] - e3[None, :])
    i, j = linear_sum_assignment(cost)
    return eb[i], e3[j]


def test_linearisation_equals_the_balanced_one_on_the_balanced_network(equivalent):
    mb, m3 = equivalent
    eb, e3 = _paired_modes(linearize(mb), linearize(m3))
    rel = np.abs(e3 - eb) / np.maximum(np.abs(eb), 1.0)
    print(f"balanced-equivalent network: worst eigenvalue difference {rel.max():.2e}")
    assert rel.max() < 1e-6


@pytest.mark.parametrize("served", [(), ("671", "675")])
def test_linearisation_on_the_unbalanced_feeder_against_the_balanced_modes(case, served):
    """The real feeder's modes against the balanced model's (docs/plant_model.md explains the differences)."""
    topo = topology_with(case, list(served))
    lb, l3 = linearize(PlantModel(case, topo)), linearize(ThreePhasePlantModel(case, topo))
    assert l3.A.shape == lb.A.shape
    eb, e3 = _paired_modes(lb, l3)
    rel = np.abs(e3 - eb) / np.maximum(np.abs(eb), 1.0)
    order = np.argsort(-eb.real)
    print(f"stage {served}: worst relative eigenvalue difference {rel.max():.3e}")
    for k in order[:8]:
        print(f"  balanced {eb[k]:.5f}  three-phase {e3[k]:.5f}")
    # Measured: worst 1.8e-3 (no switchable load) and 2.0e-3 (671 and 675 on) of max(|lambda|, 1); the cause is
    # the operating point and the negative-sequence coupling of the untransposed lines (docs/plant_model.md).
    assert rel.max() < 5e-3
    assert e3.real.max() < 0 and eb.real.max() < 0


# ------------------------------------------------------------------------------------------------ (d)

def test_every_case_event_runs(case):
    m = ThreePhasePlantModel(case, topology_with(case, []))
    op = m.initialise()
    sim = Simulator(m, op=op)
    t = 0.0
    idx = m._node_idx
    # Inputs held (no MGC): every load step stays within what droop alone carries.
    for ev in ("restore_671", "restore_675", "drop_675", "drop_671", "fault_633", "fault_633_clear", "open_632_633",
               "close_632_633", "heavy_load_on"):
        sim.apply_event(ev)
        t += 0.5
        sim.advance(op.u, t)
        n = m.n_nodes
        v633 = np.hypot(sim.state.y[[idx[("633", k)] for k in (1, 2, 3)]],
                        sim.state.y[[n + idx[("633", k)] for k in (1, 2, 3)]])
        if ev == "fault_633":
            assert v633.max() < 0.5  # 0.05 ohm to ground per phase
        if ev == "open_632_633":
            assert v633.max() < 1e-9  # 633 and 634 de-energised
    assert abs(sim.state.x[m.s_omega] - 1).max() < 0.1


def test_unknown_fault_bus_is_refused(case):
    m = ThreePhasePlantModel(case)
    m.case.events["fault_nowhere"] = dataclasses.replace(case.events["fault_633"], target="999")
    try:
        with pytest.raises(Exception, match="999"):
            m.apply_event("fault_nowhere")
    finally:
        del m.case.events["fault_nowhere"]


@pytest.mark.parametrize("name", builtin_scenarios())
def test_builtin_scenarios_run_with_the_three_phase_plant(name):
    """Every built-in scenario with plant_model: three_phase, its events in their order and spacing (the
    recloser's cycles) but with gaps of more than 1.5 s shortened to 1.5 s, from t = 0.5 s (CI time)."""
    sc = load_scenario(name)
    events, t = [], 0.5
    for i, e in enumerate(sc.events):
        if i:
            t += min(e.at_s - sc.events[i - 1].at_s, 1.5)
        events.append(dataclasses.replace(e, at_s=t))
    events = tuple(events)
    dur = t + 1.5
    sc = dataclasses.replace(sc, plant_model="three_phase", events=events, duration_s=dur,
                             perturbations=(), phases=sc.phases[:1])
    r = run_scenario(sc)
    assert not r.diverged, r.diverged
    assert r.t_s[-1] == pytest.approx(dur)
    assert "vuf_675" in r.output_names


# ------------------------------------------------------------------------------------------------ (e)

@pytest.mark.parametrize("served", RESTORATION_STAGES)
def test_vuf_outputs_equal_the_power_flow(case, served):
    m = ThreePhasePlantModel(case, topology_with(case, list(served)))
    op = m.initialise()
    out = dict(zip(m.output_names, m.outputs(op.x, op.y), strict=True))
    # The same power flow the model starts from, its VUF computed from its volts (IslandResult.vuf_pct).
    pf = tp.solve_island(case, list(served), load_v_low_pu=case.load_low_voltage_pu, add_case_loads=True,
                         switch_r_ohm=1e-4)
    for bus in m.three_phase_buses:
        assert out[f"vuf_{bus}"] == pytest.approx(pf.vuf_pct(bus), abs=1e-6)
    # Against the OpenDSS load band (solve_island's default): the band changes the VUF by under 0.01 %
    # (measured, a phase of 675 above 1.05 p.u. at full restoration).
    pf0 = tp.solve_island(case, list(served))
    assert max(abs(out[f"vuf_{b}"] - pf0.vuf_pct(b)) for b in m.three_phase_buses) < 0.01
    assert max(out[f"vuf_{b}"] for b in m.three_phase_buses) > 1.0  # the feeder is unbalanced


def test_closed_loop_factory_switch(case):
    loop = build_closed_loop(case, ["671"], plant_model="three_phase")
    assert isinstance(loop.model, ThreePhasePlantModel)
    assert isinstance(build_closed_loop(case, ["671"]).model, PlantModel)
    with pytest.raises(ValueError, match="plant_model.*'unbalanced'"):
        build_closed_loop(case, ["671"], plant_model="unbalanced")


def test_scenario_plant_model_field():
    from analysis.scenario import ScenarioError, parse_scenario

    base = {"name": "x", "duration_s": 1.0, "cyber": {"h_s": 0.1}}
    assert parse_scenario(base).plant_model == "balanced"
    assert parse_scenario(dict(base, plant_model="three_phase")).plant_model == "three_phase"
    with pytest.raises(ScenarioError, match=r"^plant_model: unknown plant model 'unbalanced'"):
        parse_scenario(dict(base, plant_model="unbalanced"))


def test_validation_report_puts_the_plants_and_the_paper_side_by_side():
    from analysis.validate import validation_report_md

    def res(plant, d_lo, d_up):
        rows = [{"h_s": 0.6, "kind": "lower", "tau_analytic_s": 0.1, "tau_sim_s": 0.1 + d_lo / 1e3,
                 "difference_ms": d_lo, "runs": 3},
                {"h_s": 0.6, "kind": "upper", "tau_analytic_s": 0.3, "tau_sim_s": 0.3 + d_up / 1e3,
                 "difference_ms": d_up, "runs": 3}]
        return {"boundaries": rows, "settings": {"plant_model": plant}, "model": "m", "simulations": 6}

    md = validation_report_md(res("three_phase", 2.5, -4.0), res("balanced", 0.25, 1.0))
    assert "| 0.600 | lower | 0.1000 | 0.1025 | +2.50 | 0.1003 | +0.25 | < 10 |" in md
    assert "| 0.600 | upper | 0.3000 | 0.2960 | -4.00 | 0.3010 | +1.00 | < 35 |" in md
    assert "- upper: max |difference| three_phase 4.00 ms over 1 values of h; balanced 1.00 ms over 1" in md


def test_simulate_cli_plant_override(tmp_path, capsys):
    import json

    from analysis.cli import main

    sc = tmp_path / "short.yaml"
    sc.write_text("name: short\ncase: ieee13_microgrid\nduration_s: 3\ncyber: {h_s: 0.43, down: {delay_s: 0.31}}\n"
                  "events:\n  - {at_s: 1, event: restore_671}\n")
    assert main(["simulate", str(sc), "--plant", "three_phase", "--out", str(tmp_path / "out"), "--no-plot"]) == 0
    assert "plant: three_phase (nonlinear)" in capsys.readouterr().out
    header = (tmp_path / "out" / "timeseries.csv").read_text().splitlines()[0]
    assert "vuf_675_pct" in header
    assert json.loads((tmp_path / "out" / "summary.json").read_text())


def test_validate_boundary_cli_refuses_a_bad_compare_file(tmp_path, capsys):
    from analysis.cli import main

    bad = tmp_path / "validation.json"
    bad.write_text("{}")
    rc = main(["validate-boundary", "--plant", "three_phase", "--h", "0.4", "--compare", str(bad),
               "--out", str(tmp_path / "v")])
    assert rc != 0
    assert "--compare" in capsys.readouterr().err
