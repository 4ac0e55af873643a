"""The fused residual (linear blocks as matrices, see model.py) against the equations written out
term by term, at random points: limiter held or not, governor at its limits, loads below v_low,
faults; real and complex-step (batched) evaluation."""

import numpy as np
import pytest

from sim_plant.case import load_case
from sim_plant.jacobian import complex_step_jacobian
from sim_plant.model import PlantModel


def reference_fg(m: PlantModel, x, y, u, held):
    """The DAE written out per block (1-D or batched columns), as in the model docs."""
    c = (lambda a: a) if x.ndim == 1 else (lambda a: a[:, None])
    st = {k: x[getattr(m, f"s_{k}")] for k in ("delta", "omega", "eq1", "ed1", "vm", "vr", "rf", "efd",
                                                  "tg1", "tg2", "tg3")}
    w_ref, v_ref = (u[:m.ng], u[m.ng:]) if u.ndim == x.ndim else (c(u[:m.ng]), c(u[m.ng:]))
    vr, vi = y[m.gen_bus], y[m.nb + m.gen_bus]
    sd, cd = np.sin(st["delta"]), np.cos(st["delta"])
    vd, vq = vr * sd - vi * cd, vr * cd + vi * sd
    a, b = st["ed1"] - vd, st["eq1"] - vq
    det = c(m.ra**2 + m.xd1 * m.xq1)
    i_d = (c(m.ra) * a + c(m.xq1) * b) / det
    i_q = (c(m.ra) * b - c(m.xd1) * a) / det
    te = vd * i_d + vq * i_q + c(m.ra) * (i_d**2 + i_q**2)
    qe = vq * i_d - vd * i_q
    dx = np.zeros(x.shape, dtype=np.result_type(x, y, u))
    t3_tc, t4_t5 = c(m.t3 / m.tc), c(m.t4 / m.t5)
    lead = st["tg2"] + t3_tc * st["tg1"]
    dx[m.s_delta] = m.omega_b * (st["omega"] - m.frame_speed)
    dx[m.s_omega] = (st["tg3"] + t4_t5 * lead - te - c(m.D) * (st["omega"] - 1)) / c(2 * m.H)
    dx[m.s_eq1] = (st["efd"] - st["eq1"] - c(m.xd - m.xd1) * i_d) / c(m.td01)
    dx[m.s_ed1] = (c(m.xq - m.xq1) * i_q - st["ed1"]) / c(m.tq01)
    dx[m.s_vm] = (np.sqrt(vr**2 + vi**2) + c(m.kv) * qe - st["vm"]) / c(m.tr)
    fb = c(m.kf / m.tf) * st["efd"]
    d_vr = (c(m.ka) * (v_ref - st["vm"] - (fb - st["rf"])) - st["vr"]) / c(m.ta)
    dx[m.s_vr] = np.where(c(held), 0.0, d_vr)
    dx[m.s_rf] = (fb - st["rf"]) / c(m.tf)
    dx[m.s_efd] = (st["vr"] - (c(m.ke) + c(m.ae) * np.exp(c(m.be) * st["efd"])) * st["efd"]) / c(m.te)
    p_in = (w_ref - st["omega"]) / c(m.R)
    rp = np.real(p_in)
    p_in = np.where(rp > c(m.p_max), c(m.p_max) + 0 * p_in, np.where(rp < c(m.p_min), c(m.p_min) + 0 * p_in, p_in))
    dx[m.s_tg1] = (p_in - st["tg1"]) / c(m.ts)
    dx[m.s_tg2] = ((1 - t3_tc) * st["tg1"] - st["tg2"]) / c(m.tc)
    dx[m.s_tg3] = ((1 - t4_t5) * lead - st["tg3"]) / c(m.t5)
    vp_r, vp_i = y[m.pcc], y[m.nb + m.pcc]
    theta = np.angle(vp_r + 1j * vp_i) if np.isrealobj(y) else m.pcc_angle(y)
    w = (theta + m.frame_angle - m.theta0) / (m.omega_b * m.fm_tf) + x[m.idx_xf]
    dx[m.idx_xf] = -w / m.fm_tf
    dx[m.idx_wf] = (1 + w - x[m.idx_wf]) / m.fm_tw
    s = c(m.s_ratio)
    ig_r, ig_i = (i_d * sd + i_q * cd) * s, (i_q * sd - i_d * cd) * s
    inc = np.zeros((m.nb, m.ng))
    inc[m.gen_bus, np.arange(m.ng)] = 1.0
    nb = m.nb
    lr, li = m.loads.currents(y[:nb], y[nb:], m.load_on)
    g = np.concatenate([inc @ ig_r - m.loads.incidence @ lr - (m.G @ y[:nb] - m.B @ y[nb:]),
                        inc @ ig_i - m.loads.incidence @ li - (m.B @ y[:nb] + m.G @ y[nb:])])
    return dx, g


@pytest.mark.parametrize("events", [[], ["restore_671", "restore_675"], ["fault_633"]])
def test_fused_residual_equals_the_written_out_equations(events):
    m = PlantModel(load_case())
    op = m.initialise()
    for e in events:
        m.apply_event(e)
    rng = np.random.default_rng(3)
    nx, ny = m.nx, m.ny

    def fused(zz):
        return np.concatenate(m.fg(zz[:nx], zz[nx:nx + ny], zz[nx + ny:]))

    for trial in range(12):
        x = op.x * (1 + 0.05 * rng.standard_normal(m.nx)) + 0.01 * rng.standard_normal(m.nx)
        y = op.y * (0.3 if trial % 4 == 0 else 1.0) * (1 + 0.05 * rng.standard_normal(m.ny))  # 0.3: below v_low
        u = op.u * (1 + 0.3 * rng.standard_normal(m.nu))  # governors driven past their limits
        m.frame_speed, m.frame_angle, m.theta_ref = 1.001, 0.3, float(np.angle(y[m.pcc] + 1j * y[m.nb + m.pcc]))
        held = rng.random(m.ng) < 0.5 if trial % 2 else np.zeros(m.ng, bool)
        m.vr_held = held
        f, g = m.fg(x, y, u)
        f_ref, g_ref = reference_fg(m, x, y, u, held)
        np.testing.assert_allclose(f, f_ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(f_ref)))
        np.testing.assert_allclose(g, g_ref, rtol=1e-12, atol=1e-12 * np.max(np.abs(g_ref)))
        # Complex-step Jacobians through both (batched evaluation, u as a 1-D vector and batched).
        z = np.concatenate([x, y, u])

        def written(zz, held=held):
            return np.concatenate(reference_fg(m, zz[:nx], zz[nx:nx + ny], zz[nx + ny:], held))

        J, J_ref = complex_step_jacobian(fused, z), complex_step_jacobian(written, z)
        np.testing.assert_allclose(J, J_ref, rtol=1e-10, atol=1e-10 * np.max(np.abs(J_ref)))
