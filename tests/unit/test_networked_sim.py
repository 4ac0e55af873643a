"""The nonlinear networked-microgrid plant and its sparse simulator (sim_plant.networked_sim), and the offline
hybrid run of networked microgrids (analysis.networked_hybrid, scenario field microgrids / --microgrids).

References, none of them the code under test: the built-in Simulator on the built-in PlantModel (M = 1); central
finite differences of the nonlinear DAE against sim_plant.networked's sparse linear model (which is assembled
from the copies' own complex-step Jacobians by other code); the exact zero-order-hold propagation (expm) of that
linear model for a small input step; the closed-form area control error of the tie-bias MGC."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.linalg import expm

from analysis.cli import main
from analysis.networked_hybrid import run_networked_scenario
from analysis.scenario import ScenarioError, parse_scenario
from controllers.closed_loop import build_closed_loop
from controllers.control_law import MicrogridController, TieBiasController
from sim_plant.networked import NetworkSpec
from sim_plant.networked_sim import NetworkedSimulator, build_networked_plant
from sim_plant.simulate import Simulator

# M = 1 against the built-in simulator: both solve the same equations to the same Newton tolerance with the same
# step and iteration counts, but the sparse LU rounds differently: measured after 1 s with an input step 2.1e-12
# (states), then 3 s after the 671 pick-up 1.3e-11 (states), 6.1e-12 (network), 2.6e-11 (outputs); 1e-9 leaves
# a margin of 40 and is 1e9 below the 0.94 p.u. spread of the outputs compared.
M1_TOL = 1e-9


def _scenario(**kw):
    base = {"name": "net", "duration_s": 10, "seed": 3, "microgrids": 2,
            "cyber": {"h_s": 0.2, "down": {"delay_s": 0.1}}}
    base.update(kw)
    return parse_scenario(base)


def test_one_copy_equals_the_builtin_simulator():
    _, m, op = build_networked_plant(NetworkSpec(n_microgrids=1))
    loop = build_closed_loop()
    assert np.array_equal(op.x, loop.op.x) and np.array_equal(op.y, loop.op.y) and np.array_equal(op.u, loop.op.u)
    net_sim, ref = NetworkedSimulator(m, op=op), Simulator(loop.model, op=loop.op)
    u = op.u.copy()
    u[0] += 0.01
    u[4] += 0.01
    for sim in (net_sim, ref):
        sim.advance(u, 1.0)
    net_sim.apply_event("mg1/restore_671")
    ref.apply_event("restore_671")
    for sim in (net_sim, ref):
        sim.advance(u, 4.0)
    assert np.max(np.abs(net_sim.state.x - ref.state.x)) < M1_TOL
    assert np.max(np.abs(net_sim.state.y - ref.state.y)) < M1_TOL
    assert np.max(np.abs(net_sim.outputs()[:-1] - ref.outputs())) < M1_TOL
    assert abs(ref.outputs()[0] - 1.0) > 1e-4  # the pick-up moved the plant
    assert net_sim.stats.steps == ref.stats.steps


def _fd(fun, z, eps=1e-6):
    cols = []
    for j in range(z.size):
        e = np.zeros(z.size)
        e[j] = eps
        cols.append((fun(z + e) - fun(z - e)) / (2 * eps))
    return np.array(cols).T


def test_linearisation_of_the_nonlinear_plant_is_the_networked_linear_model():
    """Three copies in a ring: finite differences of the nonlinear DAE = networked.py's sparse blocks, and
    the simulator's sparse Jacobian (measured: ≤ 1.4e-9 of each block's largest entry, Gx; the others ≤ 1.6e-10)."""
    net, m, op = build_networked_plant(NetworkSpec(n_microgrids=3))
    assert len(net.ties) == 3
    ref = net.jacobians()
    perm = np.concatenate(m.y_idx)  # the model's y[perm[j]] is networked.py's (copy-major) y[j]
    x0, y0, u0 = op.x, op.y, op.u

    def y_of(ycm):
        y = np.empty_like(ycm)
        y[perm] = ycm
        return y

    fd = {"Fx": _fd(lambda x: m.fg(x, y0, u0)[0], x0), "Gx": _fd(lambda x: m.fg(x, y0, u0)[1][perm], x0),
          "Fu": _fd(lambda u: m.fg(x0, y0, u)[0], u0),
          "Fy": _fd(lambda yc: m.fg(x0, y_of(yc), u0)[0], y0[perm]),
          "Gy": _fd(lambda yc: m.fg(x0, y_of(yc), u0)[1][perm], y0[perm])}
    for name, blk in fd.items():
        R = ref[name].toarray()
        scale = np.abs(R).max()
        assert np.abs(blk - R).max() <= 1e-7 * scale, name
    J = m.jacobian(x0, y0, u0).toarray()
    nx = m.nx
    order = np.concatenate([np.arange(nx), nx + perm])
    full = np.block([[fd["Fx"], fd["Fy"]], [fd["Gx"], fd["Gy"]]])
    assert np.abs(J[np.ix_(order, order)] - full).max() <= 1e-7 * np.abs(full).max()
    # the operating point is an equilibrium of the nonlinear networked DAE
    f, g = m.fg(x0, y0, u0)
    assert np.abs(f).max() < 1e-9 and np.abs(g).max() < 1e-9


def test_small_input_step_follows_the_linear_model():
    """Two copies, 1e-4 p.u. steps on omega_ref of mg1's G1 and v_ref of mg2's G2, 5 s: every output's deviation
    equals the linear model's (exact ZOH) to 1 % of its largest value (measured 0.53 %, the trapezoidal rule's
    error at dt = 0.02 s: the same at 1e-5, 2.7 % at 1e-3 where the nonlinearity shows)."""
    net, m, op = build_networked_plant(NetworkSpec(n_microgrids=2))
    A, B, C = net.descriptor().dense()
    assert A.shape == (69, 69)
    y_op = m.outputs(op.x, op.y)
    sim = NetworkedSimulator(m, op=op)
    du = np.zeros(m.nu)
    du[m.input_names.index("omega_ref_G1_mg1")] = 1e-4
    du[m.input_names.index("v_ref_G2_mg2")] = 1e-4
    n, k = B.shape
    dt = 0.1
    E = expm(np.block([[A, B], [np.zeros((k, n + k))]]) * dt)
    Ad, Bd = E[:n, :n], E[:n, n:]
    x_lin = np.zeros(n)
    err, peak = np.zeros(y_op.size), np.zeros(y_op.size)
    for j in range(1, 51):
        sim.advance(op.u + du, j * dt)
        x_lin = Ad @ x_lin + Bd @ du
        d_lin, d_nl = C @ x_lin, m.outputs(sim.state.x, sim.state.y) - y_op
        err, peak = np.maximum(err, np.abs(d_nl - d_lin)), np.maximum(peak, np.abs(d_lin))
    assert np.all(peak > 1e-7)  # every output moved, p_tie included
    assert np.all(err <= 0.01 * peak), dict(zip(m.output_names, err / peak, strict=True))


def test_networked_closed_loop_rests_at_its_operating_point():
    """No disturbance: both MGCs (tie bias on the scheduled flows) and the six LCs hold the operating point."""
    r = run_networked_scenario(_scenario(duration_s=4))
    assert r.diverged is None
    assert r.counters["commands_applied"] == 2 * 3 * 20  # 20 samples of h = 0.2 s, each commanding 3 LCs per MGC
    assert np.max(np.abs(r.outputs - r.outputs[0])) < 1e-9
    assert r.output_names[-2:] == ["p_tie_mg1", "p_tie_mg2"]
    assert abs(r.outputs[0, -2] - 0.05) < 1e-9  # the schedule


def test_tie_bias_controller_acts_on_the_area_control_error():
    p = build_closed_loop().params
    beta, sched = 1117.0, 0.05
    a, b = TieBiasController(p, 0.2, sched, beta), MicrogridController(p, 0.2)
    for k, (f, v, dp) in enumerate([(1.001, 0.99, 0.3), (0.998, 1.01, -0.2), (1.0, 1.0, 0.0)]):
        ca = a.step(k, f, v, [0.2, 0.3, 0.1], [0.05, 0.02, 0.01], sched + dp)
        cb = b.step(k, f + dp / beta, v, [0.2, 0.3, 0.1], [0.05, 0.02, 0.01])
        assert ca == cb
    with pytest.raises(ValueError, match="p_tie_pu"):
        a.step(3, 1.0, 1.0, [0.2, 0.3, 0.1], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="tie_bias_pu"):
        TieBiasController(p, 0.2, 0.0, 0.0)


@pytest.mark.parametrize("value", [0, -2, "2", True, 1.5])
def test_bad_microgrids_value_is_refused_naming_the_field(value):
    with pytest.raises(ScenarioError, match=r"^microgrids: .*" + repr(value).replace(".", r"\.")):
        _scenario(microgrids=value)


def test_networked_three_phase_and_unknown_events_are_refused():
    with pytest.raises(ScenarioError, match="^microgrids: .*balanced.*three_phase"):
        _scenario(plant_model="three_phase")
    with pytest.raises(ScenarioError, match=r"^events\[0\]\.event: unknown event 'mg3/restore_671'"):
        run_networked_scenario(_scenario(events=[{"at_s": 1, "event": "mg3/restore_671"}]))
    with pytest.raises(ScenarioError, match=r"^events\[0\]\.event: unknown event 'mg2/no_such'"):
        run_networked_scenario(_scenario(events=[{"at_s": 1, "event": "mg2/no_such"}]))


def test_cli_simulate_microgrids(tmp_path, capsys):
    sc = tmp_path / "sc.yaml"
    sc.write_text("name: two\nduration_s: 3\nseed: 7\ncyber: {h_s: 0.43, down: {delay_s: 0.31}}\n"
                  "events: [{at_s: 1, event: mg2/restore_671}]\n")
    assert main(["simulate", str(sc), "--microgrids", "2", "--out", str(tmp_path / "o"), "--no-plot"]) == 0
    out = capsys.readouterr().out
    assert "2 networked microgrids" in out and "2 MGCs, 6 LCs" in out
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["microgrids"] == 2 and s["n_states"] == 70 and s["diverged"] is None
    assert s["plant_events"] == [[1.0, "mg2/restore_671"]]
    assert s["microgrid"]["mg2"]["v_min_pu"] < 0.99  # the pick-up in mg2
    header = (tmp_path / "o" / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert header[:2] == ["t_s", "f_pcc_mg1"] and "p_tie_mg2" in header and header[-1] == "v_ref_G3_mg2"
    assert main(["simulate", str(sc), "--microgrids", "0", "--out", str(tmp_path / "p")]) == 2
    assert "--microgrids must be an integer >= 1 (got 0)" in capsys.readouterr().err
    assert main(["simulate", str(sc), "--microgrids", "2", "--plant", "linear", "--out", str(tmp_path / "q")]) == 2
    assert "--microgrids 2" in capsys.readouterr().err


def test_mgncs_run_plans_one_namespace_per_microgrid(tmp_path, capsys):
    """The launcher's plan of a networked run (nothing started): each microgrid's participants in /mgI with
    its topics remapped there, one networked plant, the recorder on every microgrid's topics; realtime refused."""
    sc = tmp_path / "sc.yaml"
    sc.write_text("name: two\nmicrogrids: 2\nduration_s: 3\ncyber: {h_s: 0.43, down: {delay_s: 0.31}}\n")
    assert main(["run", str(sc), "--out", str(tmp_path / "r"), "--prepare-only"]) == 0
    plan = dict(line.split(": ", 1) for line in capsys.readouterr().out.splitlines() if ": " in line)
    names = {f"mg{i}/{n}" for i in (1, 2) for n in ("cyber_link", "mgc", "pcc_reporter", "lc_G1", "lc_G2", "lc_G3")}
    assert names | {"plant", "recorder"} <= set(plan)
    assert "-r __ns:=/mg2" in plan["mg2/lc_G3"] and "-r /field/G3/command:=/mg2/field/G3/command" in plan["mg2/lc_G3"]
    assert "-r __node:=lc_G3" in plan["mg2/lc_G3"]
    assert "microgrid_graph.nodes.networked_plant" in plan["plant"] and "__ns" not in plan["plant"]
    for topic in ("/mg1/plant/tie", "/mg2/mgc/command", "/mg2/sync/done", "/clock", "/plant/state"):
        assert f" {topic}:" in " " + plan["recorder"].split("topics:=", 1)[1]
    cfg = json.loads((tmp_path / "r" / "run_config.json").read_text())
    assert cfg["scenario"]["microgrids"] == 2
    assert main(["run", str(sc), "--out", str(tmp_path / "s"), "--prepare-only", "--clock", "realtime"]) == 2
    assert "microgrids = 2: --clock realtime is not supported" in capsys.readouterr().err


@pytest.mark.parametrize(("h_s", "tau_s", "n_samples"), [(0.45, 0.4, 60), (0.43, 0.31, 120)])
def test_closed_loop_grows_at_the_analysers_spectral_radius(h_s, tau_s, n_samples):
    """The nonlinear networked closed loop (both tie-bias MGCs, six LCs, a constant delay) after a 1e-5 integrator
    kick: the sampled deviation grows or decays per sample at ρ of analysis.large_ncs's lifted model of the same
    two microgrids (ρ = 1.1056 and 0.9693 here). Envelope of the sampled outputs (max over 10 samples) from sample
    N/3 to N − 10; measured |est/ρ − 1| = 0.30 % and 0.19 %."""
    from analysis.large_ncs import networked_ncs

    rho = networked_ncs(NetworkSpec(n_microgrids=2)).evaluator().rho(h_s, tau_s)
    sc = parse_scenario({"name": "kick", "microgrids": 2, "duration_s": h_s * n_samples + 1e-3,
                         "cyber": {"h_s": h_s, "down": {"delay_s": tau_s}},
                         "perturbations": [{"at_s": 0.0, "kind": "integrator_kick", "delta_f_pu": 1e-5,
                                            "delta_v_pu": 0.0}]})
    r = run_networked_scenario(sc)
    assert r.diverged is None
    Y = np.concatenate([np.array([[s.values["PCC"][0], *(s.values[g][0] for g in ("G1", "G2", "G3"))]
                                  for s in logs]) for logs in r.samples.values()], axis=1)
    norm = np.linalg.norm(Y - Y[0], axis=1)
    w, a = 10, n_samples // 3
    b = n_samples - w
    est = (norm[b:b + w].max() / norm[a:a + w].max()) ** (1.0 / (b - a))
    assert abs(est / rho - 1.0) < 0.01, (est, rho)
    assert (rho > 1.0) == (est > 1.0)


def test_single_microgrid_tools_refuse_a_networked_scenario(tmp_path, capsys):
    from analysis.hybrid import run_scenario

    with pytest.raises(ScenarioError, match=r"^microgrids: analysis\.hybrid\.run_scenario runs the single"):
        run_scenario(_scenario())
    sc = tmp_path / "sc.yaml"
    sc.write_text("name: two\nmicrogrids: 2\nduration_s: 3\ncyber: {h_s: 0.43}\n")
    assert main(["montecarlo", str(sc), "--runs", "2", "--out", str(tmp_path / "m")]) == 2
    assert "microgrids: mgncs montecarlo runs the single microgrid (got microgrids: 2)" in capsys.readouterr().err
