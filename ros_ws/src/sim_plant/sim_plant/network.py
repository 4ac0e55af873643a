"""Network algebra of the balanced positive-sequence model, on the case's system base.

Everything is real arithmetic on rectangular components (Vr, Vi): it keeps the model
complex-step differentiable (see ``sim_plant.jacobian``), which gives exact Jacobians for the
Newton iterations and the linearisation without hand-written derivatives.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .case import Case


def bus_z_base_ohm(case: Case) -> np.ndarray:
    s_mva = case.s_base_kva / 1000.0
    return np.array([b.v_kv**2 / s_mva for b in case.buses])


@dataclass
class Topology:
    """The switchable state of the network: which loads are served, which lines closed, faults."""

    loads_on: dict[str, bool]
    lines_closed: dict[str, bool]
    faults: dict[str, complex] = field(default_factory=dict)  # bus -> fault impedance in ohms

    @classmethod
    def initial(cls, case: Case) -> Topology:
        return cls({ld.name: ld.initially_on for ld in case.loads}, {ln.name: True for ln in case.lines})

    def copy(self) -> Topology:
        return Topology(dict(self.loads_on), dict(self.lines_closed), dict(self.faults))


def branches(case: Case, topo: Topology) -> list[tuple[str, int, int, complex, float]]:
    """Closed lines and transformers as (name, from index, to index, series admittance, half shunt B), p.u."""
    idx = case.bus_index()
    zb = bus_z_base_ohm(case)
    out = []
    for ln in case.lines:
        if topo.lines_closed[ln.name]:
            i, j = idx[ln.from_bus], idx[ln.to_bus]
            out.append((ln.name, i, j, zb[i] / complex(ln.r_ohm, ln.x_ohm), ln.b_us * 1e-6 * zb[i] / 2.0))
    for tr in case.transformers:
        z_pu = complex(tr.r_pct, tr.x_pct) / 100.0 * case.s_base_kva / tr.s_kva
        out.append((tr.name, idx[tr.from_bus], idx[tr.to_bus], 1.0 / z_pu, 0.0))
    return out


def admittance_matrix(case: Case, topo: Topology) -> np.ndarray:
    """Complex bus admittance matrix (p.u.) with lines, transformers, capacitors and faults."""
    idx = case.bus_index()
    zb = bus_z_base_ohm(case)
    n = len(case.buses)
    Y = np.zeros((n, n), dtype=complex)
    for _, i, j, y, b_half in branches(case, topo):
        Y[i, i] += y + 1j * b_half
        Y[j, j] += y + 1j * b_half
        Y[i, j] -= y
        Y[j, i] -= y
    for cap in case.capacitors:
        Y[idx[cap.bus], idx[cap.bus]] += 1j * cap.q_kvar / case.s_base_kva
    for bus, z_ohm in topo.faults.items():
        i = idx[bus]
        Y[i, i] += 1.0 / (z_ohm / zb[i])
    return Y


class LoadSet:
    """Vectorised loads by model code, with the low-voltage change to constant impedance."""

    def __init__(self, case: Case):
        idx = case.bus_index()
        self.names = [ld.name for ld in case.loads]
        self.p_pu = np.array([ld.p_kw for ld in case.loads]) / case.s_base_kva
        self.q_pu = np.array([ld.q_kvar for ld in case.loads]) / case.s_base_kva
        # Voltage exponent: 0 constant power, 1 constant current, 2 constant impedance.
        self.exponent = np.array([{1: 0.0, 5: 1.0, 2: 2.0}[ld.model] for ld in case.loads])
        self.v_low_pu = case.load_low_voltage_pu
        self.incidence = np.zeros((len(case.buses), len(case.loads)))
        for k, ld in enumerate(case.loads):
            self.incidence[idx[ld.bus], k] = 1.0
        self.bus = np.array([idx[ld.bus] for ld in case.loads], dtype=int)

    def on_mask(self, topo: Topology) -> np.ndarray:
        return np.array([1.0 if topo.loads_on[n] else 0.0 for n in self.names])

    def scale(self, v2):
        """Power multiplier s(V) for each load; v2 = |V|^2 at the load bus (shape (L,) or (L,K))."""
        return self._admittance_factor(v2) * v2

    def _admittance_factor(self, v2):
        """s(V) / |V|^2: the current is this times conj(S0) V, with no division by a voltage that
        may be zero (a de-energised island)."""
        e = self.exponent.reshape((-1,) + (1,) * (np.ndim(v2) - 1))
        low = np.real(v2) < self.v_low_pu**2
        # Below v_low every load becomes constant impedance, continuous at v_low.
        v2_safe = np.where(low, 1.0, v2)
        normal = v2_safe ** (0.5 * e - 1.0)
        return np.where(low, self.v_low_pu ** (e - 2.0) + 0.0 * v2, normal)

    def currents(self, vr, vi, on):
        """Load currents drawn at each load (Ir, Ii) for bus voltages vr, vi (shape (N,) or (N,K))."""
        lvr, lvi = vr[self.bus], vi[self.bus]
        y = self._admittance_factor(lvr**2 + lvi**2)
        shape = (-1,) + (1,) * (np.ndim(vr) - 1)
        p = (self.p_pu * on).reshape(shape) * y
        q = (self.q_pu * on).reshape(shape) * y
        return p * lvr + q * lvi, p * lvi - q * lvr

    def powers(self, vm, on) -> tuple[np.ndarray, np.ndarray]:
        """Real/reactive power drawn by each load at voltage magnitudes vm (per load)."""
        s = self.scale(np.asarray(vm) ** 2)
        return self.p_pu * on * s, self.q_pu * on * s
