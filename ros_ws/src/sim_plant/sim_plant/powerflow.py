"""Power flow of the islanded microgrid at the steady state of the MGC's regulation and dispatch.

Conditions (paper §2, §6.1): PCC voltage 1.0 p.u. (its angle is the reference), frequency 1.0 p.u.,
and every generator delivers the same fraction of its rating in P and in Q
(P_i = p * S_i, Q_i = q * S_i). Unknowns: Vr, Vi of every bus except Vi at the PCC, and p, q.
Newton's method on the current-free power-mismatch equations with a complex-step Jacobian.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .case import Case
from .errors import CaseError
from .jacobian import complex_step_jacobian
from .network import LoadSet, Topology, admittance_matrix, branches


@dataclass
class PowerFlowResult:
    case: Case
    topology: Topology
    v: np.ndarray            # complex bus voltages (p.u.)
    p_gen_pu: np.ndarray     # per generator, system base
    q_gen_pu: np.ndarray
    p_ratio: float           # P_i / S_i (same for all)
    q_ratio: float
    iterations: int
    mismatch_pu: float

    @property
    def vm(self) -> np.ndarray:
        return np.abs(self.v)

    @property
    def angle_deg(self) -> np.ndarray:
        return np.degrees(np.angle(self.v))

    def load_powers_pu(self) -> tuple[np.ndarray, np.ndarray]:
        loads = LoadSet(self.case)
        return loads.powers(self.vm[loads.bus], loads.on_mask(self.topology))

    def branch_flows(self) -> list[dict]:
        """Sending- and receiving-end flows of every closed line and transformer (p.u.)."""
        out = []
        v = self.v
        for name, i, j, y, b_half in branches(self.case, self.topology):
            s_from = v[i] * np.conj((v[i] - v[j]) * y + 1j * b_half * v[i])
            s_to = v[j] * np.conj((v[j] - v[i]) * y + 1j * b_half * v[j])
            out.append({"name": name, "from": self.case.buses[i].name, "to": self.case.buses[j].name,
                        "s_from": s_from, "s_to": s_to})
        return out

    @property
    def capacitor_q_pu(self) -> float:
        idx = self.case.bus_index()
        return float(sum(c.q_kvar / self.case.s_base_kva * self.vm[idx[c.bus]] ** 2 for c in self.case.capacitors))

    @property
    def losses_pu(self) -> complex:
        """Series and shunt-line losses (capacitor banks counted as sources, not as negative losses)."""
        p_load, q_load = self.load_powers_pu()
        return complex(self.p_gen_pu.sum() - p_load.sum(),
                       self.q_gen_pu.sum() + self.capacitor_q_pu - q_load.sum())

    def to_dict(self) -> dict:
        case = self.case
        kw = case.s_base_kva
        p_load, q_load = self.load_powers_pu()
        return {
            "case": case.name,
            "switchable_loads_on": [ld.name for ld in case.loads if ld.switchable and self.topology.loads_on[ld.name]],
            "converged": True,
            "iterations": self.iterations,
            "max_mismatch_pu": self.mismatch_pu,
            "frequency_pu": 1.0,
            "buses": [{"name": b.name, "v_pu": float(self.vm[i]), "angle_deg": float(self.angle_deg[i])}
                      for i, b in enumerate(case.buses)],
            "generators": [{"name": g.name, "label": g.label, "bus": g.bus, "s_kva": g.s_kva,
                            "p_kw": float(self.p_gen_pu[k] * kw), "q_kvar": float(self.q_gen_pu[k] * kw),
                            "p_over_s": float(self.p_gen_pu[k] * kw / g.s_kva),
                            "q_over_s": float(self.q_gen_pu[k] * kw / g.s_kva)}
                           for k, g in enumerate(case.generators)],
            "total_generation_kw": float(self.p_gen_pu.sum() * kw),
            "total_generation_kvar": float(self.q_gen_pu.sum() * kw),
            "total_load_kw": float(p_load.sum() * kw),
            "total_load_kvar": float(q_load.sum() * kw),
            "capacitors_kvar": self.capacitor_q_pu * kw,
            "losses_kw": float(self.losses_pu.real * kw),
            "losses_kvar": float(self.losses_pu.imag * kw),
            "branches": [{"name": b["name"], "from": b["from"], "to": b["to"],
                          "p_from_kw": float(b["s_from"].real * kw), "q_from_kvar": float(b["s_from"].imag * kw),
                          "p_to_kw": float(b["s_to"].real * kw), "q_to_kvar": float(b["s_to"].imag * kw),
                          "p_loss_kw": float((b["s_from"] + b["s_to"]).real * kw)}
                         for b in self.branch_flows()],
        }


def solve_power_flow(case: Case, topology: Topology | None = None, tol: float = 1e-10,
                     max_iter: int = 30) -> PowerFlowResult:
    topo = Topology.initial(case) if topology is None else topology
    idx = case.bus_index()
    n = len(case.buses)
    pcc = idx[case.pcc_bus]
    Y = admittance_matrix(case, topo)
    G, B = Y.real, Y.imag
    loads = LoadSet(case)
    on = loads.on_mask(topo)
    s_gen = np.array([g.s_kva for g in case.generators]) / case.s_base_kva
    gen_inc = np.zeros((n, len(case.generators)))
    for k, g in enumerate(case.generators):
        gen_inc[idx[g.bus], k] = 1.0
    vi_free = np.array([i for i in range(n) if i != pcc])

    def unpack(z):
        vr = z[:n]
        vi = np.zeros((n,) + z.shape[1:], dtype=z.dtype)
        vi[vi_free] = z[n:2 * n - 1]
        return vr, vi, z[2 * n - 1], z[2 * n]

    def mismatch(z):
        vr, vi, p, q = unpack(z)
        ir, ii = G @ vr - B @ vi, B @ vr + G @ vi
        p_inj, q_inj = vr * ir + vi * ii, vi * ir - vr * ii
        lir, lii = loads.currents(vr, vi, on)
        lv_r, lv_i = vr[loads.bus], vi[loads.bus]
        p_load = loads.incidence @ (lv_r * lir + lv_i * lii)
        q_load = loads.incidence @ (lv_i * lir - lv_r * lii)
        shape = (-1,) + (1,) * (z.ndim - 1)
        p_gen = gen_inc @ (s_gen.reshape(shape) * p)
        q_gen = gen_inc @ (s_gen.reshape(shape) * q)
        dv = vr[pcc] ** 2 + vi[pcc] ** 2 - 1.0
        return np.concatenate([p_gen - p_load - p_inj, q_gen - q_load - q_inj, dv[None]])

    total_p = (loads.p_pu * on).sum()
    total_q = (loads.q_pu * on).sum() - sum(c.q_kvar for c in case.capacitors) / case.s_base_kva
    z = np.concatenate([np.ones(n), np.zeros(n - 1), [total_p / s_gen.sum(), max(total_q, 0.0) / s_gen.sum()]])
    err = np.inf
    it = 0
    while it < max_iter:
        it += 1
        F = mismatch(z)
        err = float(np.max(np.abs(F)))
        if err < tol:
            break
        z = z - np.linalg.solve(complex_step_jacobian(mismatch, z), F)
        if not np.all(np.isfinite(z)):
            break
    # (the closed switch 671-692, 1e-4 ohm, leaves a rounding floor of ~1e-11 p.u. in the mismatch)
    if not err < tol:
        raise CaseError("powerflow", f"did not converge (max mismatch {err:.3e} p.u. after {it} iterations); "
                        f"loads on: {[k for k, v in topo.loads_on.items() if v]}")
    vr, vi, p, q = unpack(z)
    return PowerFlowResult(case, topo, vr + 1j * vi, s_gen * p, s_gen * q, float(p), float(q), it, err)


def topology_with(case: Case, served: list[str] | None) -> Topology:
    """Initial topology with the switchable loads in ``served`` on and all other switchable loads off.
    ``None`` keeps each load's initial state."""
    topo = Topology.initial(case)
    if served is None:
        return topo
    switchable = {ld.name for ld in case.loads if ld.switchable}
    for name in served:
        if name not in switchable:
            raise CaseError("loads", f"{name!r} is not a switchable load (switchable: {', '.join(sorted(switchable))})")
    for name in switchable:
        topo.loads_on[name] = name in served
    return topo
