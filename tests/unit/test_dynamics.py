"""Dynamic model: initialisation, linearisation against finite differences, linear vs nonlinear."""

import numpy as np
import pytest
from scipy.linalg import expm

from sim_plant.case import load_case
from sim_plant.errors import SimulationDiverged
from sim_plant.linearize import linearize, reference_transform
from sim_plant.model import PlantModel
from sim_plant.simulate import Simulator, Trace


@pytest.fixture(scope="module")
def model():
    return PlantModel(load_case())


@pytest.fixture(scope="module")
def op(model):
    return model.initialise()


@pytest.fixture(scope="module")
def lin(model, op):
    return linearize(model, op)


def test_initial_point_is_an_equilibrium(model, op):
    f, g = model.fg(op.x, op.y, op.u)
    assert np.max(np.abs(f)) < 1e-8
    assert np.max(np.abs(g)) < 1e-9
    assert model.nx == 35 and model.nu == 6


def test_dimensions_and_names(lin):
    assert lin.A.shape == (34, 34) and lin.B.shape == (34, 6)
    assert lin.C.shape == (8, 34) and lin.D.shape == (8, 6)
    assert len(lin.state_names) == 34 and lin.input_names[0] == "omega_ref_G1"
    assert lin.output_names[:2] == ["f_pcc", "v_pcc"]


def test_open_loop_is_hurwitz_without_structural_zero(model, op, lin):
    lam = np.linalg.eigvals(lin.A)
    assert lam.real.max() < 0
    assert np.min(np.abs(lam)) > 1e-3
    # The full model has the absolute-angle zero mode; the removed direction is exactly it.
    from sim_plant.linearize import full_state_matrices

    A_full = full_state_matrices(model, op)[0]
    v = model.angle_shift_direction()
    assert np.max(np.abs(A_full @ v)) < 1e-6 * np.max(np.abs(A_full))


def _reduced_rhs(model, op):
    """x_red -> dx_red/dt of the nonlinear model, solving the network at each point."""
    T, p = reference_transform(model)
    Ti = np.linalg.inv(T)
    keep = np.array([i for i in range(model.nx) if i != p])
    z0 = T @ op.x

    def solve_y(x):
        y = op.y.copy()
        for _ in range(20):
            r = model.g(x, y)
            if np.max(np.abs(r)) < 1e-14:
                break
            # Forward-difference Jacobian of g in y: independent of the complex-step machinery.
            J = np.empty((y.size, y.size))
            for j in range(y.size):
                e = np.zeros(y.size)
                e[j] = 1e-7
                J[:, j] = (model.g(x, y + e) - r) / 1e-7
            y = y - np.linalg.solve(J, r)
        return y

    def rhs(z_red, u):
        z = z0.copy()
        z[keep] = z_red
        x = Ti @ z
        y = solve_y(x)
        return (T @ model.f(x, y, u))[keep]

    return rhs, z0[keep]


@pytest.mark.slow
def test_A_and_B_match_central_finite_differences(model, op, lin):
    rhs, z0 = _reduced_rhs(model, op)
    eps = 1e-6
    A_fd = np.empty_like(lin.A)
    for j in range(z0.size):
        e = np.zeros(z0.size)
        e[j] = eps
        A_fd[:, j] = (rhs(z0 + e, op.u) - rhs(z0 - e, op.u)) / (2 * eps)
    B_fd = np.empty_like(lin.B)
    for j in range(op.u.size):
        e = np.zeros(op.u.size)
        e[j] = eps
        B_fd[:, j] = (rhs(z0, op.u + e) - rhs(z0, op.u - e)) / (2 * eps)
    assert np.max(np.abs(lin.A - A_fd)) / np.max(np.abs(lin.A)) < 1e-6
    assert np.max(np.abs(lin.B - B_fd)) / np.max(np.abs(lin.B)) < 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("input_name, primary", [("v_ref_G1", ["v_pcc", "q_G1", "q_G2", "q_G3"]),
                                                  ("omega_ref_G2", ["f_pcc", "p_G1", "p_G2", "p_G3"])])
def test_linear_and_nonlinear_step_responses_agree(model, lin, input_name, primary):
    """A 1 % step: the outputs the input drives agree within 2 % of their peak deviation over 10 s.
    Cross-coupled outputs (e.g. P after a voltage step) are second-order effects of a
    response 2-100x smaller; they agree within 8 % of their own peak (errors scale with the step,
    so they are nonlinearity, not discretisation)."""
    k = lin.input_names.index(input_name)
    du = np.zeros(6)
    m = PlantModel(model.case)
    sim = Simulator(m, dt_s=0.005)
    du[k] = 0.01 * sim.u0[k]
    tr = Trace()
    sim.advance(sim.u0 + du, 10.0, trace=tr)
    t = np.array(tr.t_s)
    y_nl = np.array(tr.outputs) - lin.y0
    # Exact zero-order-hold discretisation of the linear model on the same grid.
    n, dt = lin.A.shape[0], t[1] - t[0]
    M = expm(np.block([[lin.A, lin.B], [np.zeros((6, n + 6))]]) * dt)
    Ad, Bd = M[:n, :n], M[:n, n:]
    x = np.zeros(n)
    y_lin = []
    for _ in t:
        x = Ad @ x + Bd @ du
        y_lin.append(lin.C @ x + lin.D @ du)
    y_lin = np.array(y_lin)
    peak = np.max(np.abs(y_lin), axis=0)
    rel = dict(zip(lin.output_names, np.max(np.abs(y_nl - y_lin), axis=0) / peak, strict=True))
    assert max(rel[name] for name in primary) < 0.02, rel
    assert max(v for k, v in rel.items() if k not in primary and k not in ("v_pcc", "f_pcc")) < 0.08, rel


def test_divergence_is_reported_with_time_and_variable(model):
    m = PlantModel(model.case)
    sim = Simulator(m)
    u = sim.u0.copy()
    u[:3] += 0.5  # absurd speed references: the machines run away
    with pytest.raises(SimulationDiverged) as err:
        sim.advance(u, 60.0)
    assert err.value.t_s > 0 and err.value.variable
    assert "at t =" in str(err.value)


def test_events_change_the_operating_point_and_keep_states_continuous(model):
    m = PlantModel(model.case)
    sim = Simulator(m)
    sim.advance(sim.u0, 1.0)
    x_before = sim.state.x.copy()
    p_before = sim.outputs()[2:5].sum()
    sim.apply_event("restore_671")
    assert np.array_equal(sim.state.x, x_before)
    assert sim.outputs()[2:5].sum() > p_before + 1.0  # 1155 kW picked up (1 MVA base)
    sim.apply_event("fault_633")
    sim.advance(sim.u0, 1.0 + 2 / 60)
    assert sim.outputs()[1] < 0.5  # PCC voltage collapses during the bolted-ish fault
    sim.apply_event("fault_633_clear")
    sim.advance(sim.u0, 5.0)
    assert 0.9 < sim.outputs()[1] < 1.1


def test_inputs_are_validated(model):
    sim = Simulator(PlantModel(model.case))
    with pytest.raises(ValueError, match="shape"):
        sim.advance(np.ones(3), 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        sim.advance(np.full(6, np.nan), 1.0)
