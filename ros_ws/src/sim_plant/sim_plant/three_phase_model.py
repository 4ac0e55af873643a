"""Dynamic model of the microgrid on the unbalanced three-phase feeder: the same DAE as ``PlantModel``
(x' = f(x, y, u), 0 = g(x, y); the same states x and inputs u), with the network in the phase frame.

Algebraic y: Vr of every phase node of the islanded feeder (``three_phase.build_island_network``, nodes
in its order, ``'671.1'``), then Vi of every phase node, per unit of the node's bus base: line-to-neutral
V_b = kV_base / sqrt(3) of the nearest of the DSS file's voltage bases (4.16 kV, 0.48 kV at 634), the
bases ``solve_island`` uses. Currents per unit of I_b = (S_base / 3) / V_b per phase, so that the
three-phase power in per unit of S_base is (1/3) sum over phases of v i*, and a balanced set's phase a
is its positive-sequence value: on a balanced network the equations are the balanced model's.

Generators: the two-axis stator algebra of ``PlantModel`` sees the positive-sequence terminal voltage
V1 = (Va + a Vb + a^2 Vc) / 3 and injects its current I1 into phases a, b, c as the set
(I1, a^2 I1, a I1). In the negative and zero sequence a machine is a passive impedance
z2 = z0 = ra + j (x'd + x'q)/2 (``three_phase.generator_impedance_ohm``), the current
-y (V - P1 V) with P1 the projector on the positive sequence: linear in V, so it is in the admittance
matrix. R2 = ra means the negative-sequence current heats the stator only; the rotor braking torque
(R2 - ra) |I2|^2 and the double-frequency torque are left out (the swing equation sees the positive
sequence, as in the balanced model). Measurements: the MGC's PCC frequency block on the angle of V1 at
the PCC and |V1| at the PCC (``v_pcc``); the AVR sees |V1| at its terminal (its reactive droop the
positive-sequence Q of the stator algebra, which is what the initialisation balances); the outputs
p_G*, q_G* used for dispatch are the terminal powers of all sequences, as a meter would read them and as
``solve_island`` shares them. ``vuf_<bus>`` = 100 |V2| / |V1| at every three-phase bus are outputs too.

Loads: each DSS load per phase and connection (wye phase to neutral, delta phase between two nodes),
its nominal per-phase S at its rated voltage, constant PQ, I or Z by its model code, all turning into
constant impedance below the case's ``load_low_voltage_pu`` as the balanced model's do (not OpenDSS's
0.95/1.05 band: the dynamic model must stay the balanced one on a balanced network). Lines with their full
phase matrices, capacitors, as ``build_island_network``; the 671-692 switch as the balanced case's
resistance per phase (OpenDSS's 1e-7 ohm is ~2e8 p.u. of admittance, whose rounding in the current
balance, ~1e-8 p.u., would sit at the Newton tolerance). A case load with no DSS load (the heavy load)
is a balanced wye load at its bus. Faults: three-phase to ground at a bus, each phase through the event's
r + jx.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp

from . import three_phase as tp
from .case import Case
from .errors import CaseError
from .jacobian import complex_step_jacobian
from .model import Operating, PlantModel, _mul
from .network import Topology

A_OP = tp.A_OP
_POS_SET = np.array([1.0, A_OP**2, A_OP])  # phases a, b, c of a positive-sequence set with phase a = 1


def _real_form(m: np.ndarray) -> np.ndarray:
    """[[Re, -Im], [Im, Re]]: the complex matrix acting on [Vr; Vi]."""
    return np.block([[m.real, -m.imag], [m.imag, m.real]])


def _sparse(m: np.ndarray) -> sp.csr_matrix:
    # Sparse (the feeder is radial): besides fewer flops, no product is large enough for OpenBLAS to start its
    # threads, which on a loaded machine cost several times the product itself (measured: CPU time x5 with
    # the dense matrices of this model; the balanced model's are below OpenBLAS's threshold).
    return sp.csr_matrix(m)


def _seq_rows(rows: list[int], n: int, seq: int) -> np.ndarray:
    """Complex row vector giving the zero (0), positive (1) or negative (2) sequence of three phase nodes."""
    r = np.zeros(n, complex)
    r[rows] = tp._SEQ[seq]
    return r


class ThreePhasePlantModel(PlantModel):
    """``PlantModel`` with the islanded three-phase feeder as its network (see the module docstring)."""

    def __init__(self, case: Case, topology: Topology | None = None, text: str | None = None):
        self._text = text
        switch = next((ln for ln in case.lines if ln.code == "switch"), None)
        self._switch_r_ohm = None if switch is None else max(abs(complex(switch.r_ohm, switch.x_ohm)), 1e-6)
        # Every load of the case (switchable ones too) so that events can switch them.
        served_all = [ld.name for ld in case.loads if ld.switchable]
        self.net3 = net = tp.build_island_network(case, served_all, text, add_case_loads=True,
                                                  switch_r_ohm=self._switch_r_ohm)
        self._node_idx = net.node_index()
        self.n_nodes = len(net.nodes)
        self.v_base_v = tp.island_bus_bases_v(net, case)
        case_names = {ld.name for ld in case.loads}
        self._load_case_name = [tp._case_load_of(ld.name, case_names) if ld.name not in case_names else ld.name
                                for ld in net.loads]
        self._line_branch = self._map_lines(case, net)
        super().__init__(case, topology)
        n = self.n_nodes
        self.nb, self.ny = n, 2 * n
        idx = self._node_idx
        self.gen_rows = [[idx[(g.bus, k)] for k in (1, 2, 3)] for g in case.generators]
        self.pcc_rows = [idx[(case.pcc_bus, k)] for k in (1, 2, 3)]
        m1 = np.array([_seq_rows(r, n, 1) for r in self.gen_rows])
        self._M1 = _sparse(_real_form(m1))                    # [Vr1; Vi1] of the machines
        self._M20 = _sparse(_real_form(np.array([_seq_rows(r, n, s) for s in (2, 0) for r in self.gen_rows])))
        self._Mpcc = _sparse(_real_form(_seq_rows(self.pcc_rows, n, 1)[None, :]))  # [Vr1; Vi1] at the PCC
        buses = sorted({b for b, _ in net.nodes})
        self.three_phase_buses = [b for b in buses if all((b, k) in idx for k in (1, 2, 3))]
        rows3 = [[idx[(b, k)] for k in (1, 2, 3)] for b in self.three_phase_buses]
        self._Mvuf = _sparse(_real_form(np.array([_seq_rows(r, n, s) for s in (1, 2) for r in rows3])))
        self._yg_pu = np.array([self._z_base(g.bus) / g.z_ohm for g in net.generators])

    def generator_nodes(self) -> np.ndarray:
        return np.array(self.gen_rows).ravel()

    # --- naming ---------------------------------------------------------------------------------
    @property
    def node_names(self) -> list[str]:
        return [f"{b}.{k}" for b, k in self.net3.nodes]

    @property
    def algebraic_names(self) -> list[str]:
        return [f"vr_{n}" for n in self.node_names] + [f"vi_{n}" for n in self.node_names]

    @property
    def output_names(self) -> list[str]:
        return super().output_names + [f"vuf_{b}" for b in self.three_phase_buses]

    # --- network --------------------------------------------------------------------------------
    def _z_base(self, bus: str) -> float:
        """Per-phase impedance base of a bus, ohm: V_b^2 / (S_base / 3)."""
        return self.v_base_v[bus] ** 2 / (self.case.s_base_kva * 1e3 / 3)

    @staticmethod
    def _map_lines(case: Case, net: tp.IslandNetwork) -> dict[str, str]:
        """Case line name -> the feeder branch between the same two buses."""
        out = {}
        for ln in case.lines:
            hit = [br.name for br in net.branches if br.name.lower().startswith("line.")
                   and {b for b, _ in br.conductors} == {ln.from_bus, ln.to_bus}]
            if len(hit) != 1:
                raise CaseError(f"lines[{ln.name}]", f"{len(hit)} lines of the three-phase feeder join buses "
                                f"{ln.from_bus} and {ln.to_bus} (expected one)")
            out[ln.name] = hit[0]
        return out

    def refresh_network(self) -> None:
        net, idx, n, case = self.net3, self._node_idx, self.n_nodes, self.case
        topo = self.topology
        open_br = {self._line_branch[k] for k, closed in topo.lines_closed.items() if not closed}
        vb = np.array([self.v_base_v[b] for b, _ in net.nodes])
        s_ph = case.s_base_kva * 1e3 / 3
        y_s = np.zeros((n, n), complex)
        for br in net.branches:
            if br.name in open_br:
                continue
            rows = np.array([idx[c] if c[1] else -1 for c in br.conductors])
            keep = rows >= 0
            y_s[np.ix_(rows[keep], rows[keep])] += br.y_s[np.ix_(keep, keep)]
        y = y_s * np.outer(vb, vb) / s_ph  # per unit of each node's base
        for g, rows in zip(net.generators, [[idx[(g.bus, k)] for k in (1, 2, 3)] for g in net.generators],
                           strict=True):
            # Negative and zero sequence: -y (V - P1 V); P1 = c r / 3 projects on the positive sequence.
            yg = self._z_base(g.bus) / g.z_ohm
            p1 = np.outer(_POS_SET, tp._SEQ[1])
            y[np.ix_(rows, rows)] += yg * (np.eye(3) - p1)
        for bus, z_ohm in topo.faults.items():
            rows = [idx[(bus, k)] for k in (1, 2, 3) if (bus, k) in idx]
            if not rows:
                raise CaseError("events", f"fault at bus {bus!r}: no such bus in the three-phase feeder")
            y[rows, rows] += self._z_base(bus) / z_ohm
        # Loads by phase: Y0 = conj(S_phase) / V_rated^2 in per unit, across the incidence c (node a - node b).
        lin_c, lin_y, nl_c, nl_y, nl_k, nl_e = [], [], [], [], [], []
        for ld, cname in zip(net.loads, self._load_case_name, strict=True):
            if not topo.loads_on[cname]:
                continue
            kappa = self.v_base_v[ld.bus] / ld.v_base_v
            y0 = np.conj(ld.s_va_phase) / s_ph * kappa**2
            e = {1: 0.0, 5: 1.0, 2: 2.0}.get(ld.model)
            if e is None:
                raise CaseError(f"Load.{ld.name}", f"model {ld.model} is not supported (only 1, 2, 5)")
            for a, b in ld.phase_pairs():
                c = np.zeros(n)
                if a:
                    c[idx[(ld.bus, a)]] += 1.0
                if b:
                    c[idx[(ld.bus, b)]] -= 1.0
                if e == 2.0:
                    lin_c.append(c)
                    lin_y.append(y0)
                else:
                    nl_c.append(c)
                    nl_y.append(y0)
                    nl_k.append(kappa)
                    nl_e.append(e)
        if lin_c:
            c = np.array(lin_c)
            y += c.T @ (np.array(lin_y)[:, None] * c)
        m = len(nl_c)
        ng = self.ng
        W = np.zeros((2 * n, 2 * n + 2 * ng + 2 * m))
        W[:, :2 * n] = -_real_form(y)
        for k, rows in enumerate([[idx[(g.bus, j)] for j in (1, 2, 3)] for g in net.generators]):
            col = np.zeros(n, complex)
            col[rows] = self.s_ratio[k] * _POS_SET
            W[:, 2 * n + k] = np.concatenate([col.real, col.imag])           # times Re I1 (machine base)
            W[:, 2 * n + ng + k] = np.concatenate([-col.imag, col.real])     # times Im I1
        C = np.array(nl_c).reshape(m, n)
        W[:n, 2 * n + 2 * ng:2 * n + 2 * ng + m] = -C.T
        W[n:, 2 * n + 2 * ng + m:] = -C.T
        y0 = np.array(nl_y, complex)
        Cy = y0[:, None] * C
        self._W, self._Ml = _sparse(W), _sparse(_real_form(Cy) if m else np.zeros((0, 2 * n)))
        self._Cv = _sparse(np.block([[C, np.zeros_like(C)], [np.zeros_like(C), C]]))
        self._kappa2 = np.array(nl_k) ** 2
        self._load_e = 0.5 * np.array(nl_e) - 1.0
        self._load_e2 = self._load_e[:, None]
        self._kappa2_2 = self._kappa2[:, None]
        self._n_nl = m
        self.y_pu = y  # the linear part (for tests and inspection)

    def _build_network(self) -> None:  # the balanced network half is not used
        pass

    def apply_event(self, name: str) -> None:
        ev = self.case.events.get(name)
        if ev is not None and ev.kind == "fault_on" and not any((ev.target, k) in self._node_idx for k in (1, 2, 3)):
            raise CaseError("event", f"{name}: fault at bus {ev.target!r}, not a bus of the three-phase feeder")
        super().apply_event(name)

    def _network(self, y, i_re, i_im, nd):
        k = self._n_nl
        vl = _mul(self._Cv, y)
        sq = vl * vl
        v2 = (sq[:k] + sq[k:]) * (self._kappa2 if nd == 1 else self._kappa2_2)
        fac = np.maximum(v2, self._v_low2) ** (self._load_e if nd == 1 else self._load_e2)
        il = _mul(self._Ml, y) * np.concatenate((fac, fac))
        return _mul(self._W, np.concatenate((y, i_re, i_im, il)))

    def _terminal_v(self, y):
        return _mul(self._M1, y)

    def pcc_angle(self, y):
        ref = self.theta_ref
        cr, sr = math.cos(ref), math.sin(ref)
        v = _mul(self._Mpcc, y)
        if y.ndim == 1 and y.dtype == np.float64:
            vr, vi = float(v[0]), float(v[1])
            return ref + math.atan((vi * cr - vr * sr) / (vr * cr + vi * sr))
        vr, vi = v[0], v[1]
        return ref + np.arctan((vi * cr - vr * sr) / (vr * cr + vi * sr))

    def outputs(self, x, y):
        """f_pcc, |V1| at the PCC, terminal P and Q of each generator (all sequences, system base), then the
        voltage unbalance factor (%) at every three-phase bus."""
        P = self._params(x.ndim)
        _, _, vd, vq, i_d, i_q, _, _ = self._machine(x, y, P)
        s = P["s"]
        ng = self.ng
        v = _mul(self._Mpcc, y)
        vpcc = np.sqrt(v[0] ** 2 + v[1] ** 2)
        v20 = _mul(self._M20, y)
        h = v20.shape[0] // 2
        sq = v20[:h] ** 2 + v20[h:] ** 2
        neg_zero = sq[:ng] + sq[ng:2 * ng]  # |V2|^2 + |V0|^2 at each machine
        g = self._yg_pu.reshape((-1,) + (1,) * (x.ndim - 1))
        # Passive sequences draw -y V: their power V conj(-y V) = -conj(y) |V|^2.
        p = (vd * i_d + vq * i_q) * s - g.real * neg_zero
        q = (vq * i_d - vd * i_q) * s + g.imag * neg_zero
        vs = _mul(self._Mvuf, y)
        nb3 = len(self.three_phase_buses)
        h = vs.shape[0] // 2
        v1sq = vs[:nb3] ** 2 + vs[h:h + nb3] ** 2
        v2sq = vs[nb3:h] ** 2 + vs[h + nb3:] ** 2
        vuf = 100.0 * np.sqrt(v2sq / np.maximum(v1sq, 1e-30))  # 0 at a de-energised bus
        return np.concatenate((x[self.idx_wf][None], vpcc[None], p, q, vuf))

    def terminal_voltages(self, y) -> np.ndarray:
        v = _mul(self._M1, y)
        return np.hypot(v[:self.ng], v[self.ng:])

    # --- initialisation -------------------------------------------------------------------------
    def initialise(self, pf=None) -> Operating:
        """Equilibrium at the islanded three-phase power flow of the served loads (``solve_island``: sharing
        by rating, V1 = 1 at the PCC), with the network polished by Newton to rounding."""
        case, topo = self.case, self.topology
        if topo.faults or not all(topo.lines_closed.values()):
            raise CaseError("topology", "the three-phase model initialises with every line closed and no fault")
        served = [ld.name for ld in case.loads if ld.switchable and topo.loads_on[ld.name]]
        if pf is None:
            pf = tp.solve_island(case, served, text=self._text, load_v_low_pu=float(self.loads.v_low_pu),
                                 add_case_loads=True, switch_r_ohm=self._switch_r_ohm)
        idx, n = self._node_idx, self.n_nodes
        v = np.zeros(n, complex)
        for node, vv in zip(pf.nodes, pf.v_v, strict=True):
            if node not in idx:
                raise CaseError("topology", f"power-flow node {node} is not in the model")
            v[idx[node]] = vv / self.v_base_v[node[0]]
        e1 = np.array([pf.emf_v[k] / self.v_base_v[g.bus] for k, g in enumerate(self.net3.generators)])
        y = np.concatenate([v.real, v.imag])
        # Polish: the generators as solve_island has them (E1 behind their impedance in the positive
        # sequence), so that g = 0 to rounding, not to the power flow's tolerance. Real arithmetic, so that
        # the complex-step Jacobian is exact.
        ng = self.ng
        gr, gi = self._yg_pu.real / self.s_ratio, self._yg_pu.imag / self.s_ratio

        def g_fixed_emf(yy):
            v1 = _mul(self._M1, yy)
            sh = (-1,) + (1,) * (yy.ndim - 1)
            dr, di = e1.real.reshape(sh) - v1[:ng], e1.imag.reshape(sh) - v1[ng:]
            return self._network(yy, gr.reshape(sh) * dr - gi.reshape(sh) * di,
                                 gi.reshape(sh) * dr + gr.reshape(sh) * di, yy.ndim)

        for _ in range(5):
            r = g_fixed_emf(y)
            if np.max(np.abs(r)) < 1e-13:
                break
            y = y - np.linalg.solve(complex_step_jacobian(g_fixed_emf, y), r)
        v1 = _mul(self._M1, y)
        vt = v1[:ng] + 1j * v1[ng:]
        i1 = self._yg_pu * (e1 - vt)  # system base
        s_m = vt * np.conj(i1) / self.s_ratio  # machine base
        vp = self._Mpcc @ y
        theta_pcc = float(np.angle(complex(vp[0], vp[1])))
        return self._initialise_machines(y, vt, s_m, theta_pcc)
