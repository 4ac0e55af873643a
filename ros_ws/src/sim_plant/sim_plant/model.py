"""Dynamic model of the microgrid as a semi-explicit DAE:  x' = f(x, y, u),  0 = g(x, y).

States x (per generator, 11): rotor angle delta (rad), speed omega (p.u.), transient EMFs e'q, e'd,
AVR measurement vm, regulator output vr, rate-feedback state rf, field voltage efd, governor
states tg1..tg3; then the PCC frequency-measurement block (washout state xf, output wf).
Algebraic y: Vr, Vi of every bus (system base). Inputs u: omega_ref of each governor, then v_ref of
each AVR. Machines are on their own rating; network quantities on the system base.

Reference frame: the phasors and rotor angles are measured in a frame rotating at
``frame_speed`` (p.u.; 1.0 = nominal), whose angle against the nominal-frequency frame is
``frame_angle``. The network is algebraic, so the choice changes no physics; the simulator moves the
frame with the machines so that angles stay bounded and the Newton Jacobian stays valid while the
frequency is off-nominal. Linearisation uses the nominal frame.

All arithmetic is real, on arrays shaped (n,) or (n, K), so the model can be differentiated by
complex step in one vectorised call (see ``jacobian.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .case import Case
from .errors import CaseError
from .network import LoadSet, Topology, admittance_matrix
from .powerflow import PowerFlowResult, solve_power_flow

GEN_STATES = ("delta", "omega", "eq1", "ed1", "vm", "vr", "rf", "efd", "tg1", "tg2", "tg3")
NG_STATES = len(GEN_STATES)
# Nonlinear terms of f, per generator: electrical torque, dq currents, terminal voltage, reactive
# power, exciter saturation E*exp(B E) and the limited governor droop output.
NL_TERMS = ("te", "i_d", "i_q", "vt", "qe", "sat", "p_gov")


def _col(a: np.ndarray, ndim: int) -> np.ndarray:
    return a.reshape((-1,) + (1,) * (ndim - 1))


def _mul(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """M @ v for a real matrix M. A complex v goes as its real view: half the flops of the
    product with M upcast to complex, and small enough that OpenBLAS does not start threads
    (which cost far more than they save here, worst of all on a loaded machine)."""
    if v.dtype != np.complex128:
        return M @ v
    w = np.ascontiguousarray(v.reshape(v.shape[0], -1))
    return (M @ w.view(np.float64)).view(np.complex128).reshape((M.shape[0],) + v.shape[1:])


@dataclass
class Operating:
    """A consistent operating point: states, algebraic variables and inputs."""

    x: np.ndarray
    y: np.ndarray
    u: np.ndarray


class PlantModel:
    """The DAE of a case under a (mutable) network topology."""

    def __init__(self, case: Case, topology: Topology | None = None):
        self.case = case
        self.topology = Topology.initial(case) if topology is None else topology.copy()
        gens = case.generators
        self.ng = ng = len(gens)
        self.nb = nb = len(case.buses)
        self.nx = ng * NG_STATES + 2
        self.ny = 2 * nb
        self.nu = 2 * ng
        idx = case.bus_index()
        self.pcc = idx[case.pcc_bus]
        self.gen_bus = np.array([idx[g.bus] for g in gens])
        self.omega_b = 2 * np.pi * case.f_hz
        self.s_ratio = np.array([g.s_kva for g in gens]) / case.s_base_kva  # machine -> system base
        m = [g.machine for g in gens]
        a = [g.avr for g in gens]
        v = [g.governor for g in gens]

        def arr(seq, attr):
            return np.array([getattr(p, attr) for p in seq], dtype=float)

        self.H, self.D, self.ra = arr(m, "h_s"), arr(m, "d_pu"), arr(m, "ra_pu")
        self.xd, self.xq, self.xd1, self.xq1 = arr(m, "xd_pu"), arr(m, "xq_pu"), arr(m, "xd1_pu"), arr(m, "xq1_pu")
        self.td01, self.tq01 = arr(m, "td01_s"), arr(m, "tq01_s")
        self.tr, self.ka, self.ta, self.kf, self.tf = (arr(a, k) for k in ("tr_s", "ka", "ta_s", "kf", "tf_s"))
        self.ke, self.te, self.ae, self.be = (arr(a, k) for k in ("ke", "te_s", "ae", "be"))
        self.vr_min, self.vr_max, self.kv = arr(a, "vr_min_pu"), arr(a, "vr_max_pu"), arr(a, "kv_droop_pu")
        self.R, self.ts, self.tc = arr(v, "r_pu"), arr(v, "ts_s"), arr(v, "tc_s")
        self.t3, self.t4, self.t5 = arr(v, "t3_s"), arr(v, "t4_s"), arr(v, "t5_s")
        self.p_min, self.p_max = arr(v, "p_min_pu"), arr(v, "p_max_pu")
        self.fm_tf, self.fm_tw = case.freq_tf_s, case.freq_tw_s
        self.loads = LoadSet(case)
        self.theta0 = 0.0      # PCC angle at initialisation (frequency block reference)
        self.theta_ref = 0.0   # unwrapping reference for the PCC angle (frame coordinates)
        self.frame_speed = 1.0  # p.u.
        self.frame_angle = 0.0  # rad, frame angle against the nominal-frequency frame
        self.vr_held = None  # AVR limiter state frozen by the integrator (property)
        self._param_cache: dict = {}
        self._u_dummy = np.ones(self.nu)  # g does not depend on u
        for k, name in enumerate(GEN_STATES):
            setattr(self, f"i_{name}", self.gen_state_index(name))
            # The same entries as a strided slice: a view, much cheaper than fancy indexing.
            setattr(self, f"s_{name}", slice(k, k + NG_STATES * self.ng, NG_STATES))
        self.gen_v = np.concatenate([self.gen_bus, nb + self.gen_bus])  # Vr, then Vi at the machines
        self._v_low2 = float(self.loads.v_low_pu) ** 2
        self._build_dynamics()
        self.refresh_network()

    # --- naming ---------------------------------------------------------------------------------
    @property
    def state_names(self) -> list[str]:
        names = [f"{s}_{g.name}" for g in self.case.generators for s in GEN_STATES]
        return names + ["xf_pcc", "f_pcc"]

    @property
    def algebraic_names(self) -> list[str]:
        return [f"vr_{b.name}" for b in self.case.buses] + [f"vi_{b.name}" for b in self.case.buses]

    @property
    def input_names(self) -> list[str]:
        return [f"omega_ref_{g.name}" for g in self.case.generators] + [f"v_ref_{g.name}" for g in self.case.generators]

    @property
    def output_names(self) -> list[str]:
        gn = [g.name for g in self.case.generators]
        return ["f_pcc", "v_pcc"] + [f"p_{n}" for n in gn] + [f"q_{n}" for n in gn]

    def gen_state_index(self, state: str) -> np.ndarray:
        k = GEN_STATES.index(state)
        return np.arange(self.ng) * NG_STATES + k

    @property
    def idx_xf(self) -> int:
        return self.ng * NG_STATES

    @property
    def idx_wf(self) -> int:
        return self.ng * NG_STATES + 1

    # --- topology -------------------------------------------------------------------------------
    def refresh_network(self) -> None:
        Y = admittance_matrix(self.case, self.topology)
        self.G, self.B = Y.real.copy(), Y.imag.copy()
        self.load_on = self.loads.on_mask(self.topology)
        self._build_network()

    def apply_event(self, name: str) -> None:
        """Apply a named event of the case to the topology (the caller re-solves the network)."""
        if name not in self.case.events:
            raise CaseError("event", f"unknown event {name!r} (known: {', '.join(self.case.events)})")
        ev = self.case.events[name]
        if ev.kind == "load_on":
            self.topology.loads_on[ev.target] = True
        elif ev.kind == "load_off":
            self.topology.loads_on[ev.target] = False
        elif ev.kind == "line_open":
            self.topology.lines_closed[ev.target] = False
        elif ev.kind == "line_close":
            self.topology.lines_closed[ev.target] = True
        elif ev.kind == "fault_on":
            self.topology.faults[ev.target] = complex(ev.r_ohm, ev.x_ohm)
        elif ev.kind == "fault_off":
            self.topology.faults.pop(ev.target, None)
        self.refresh_network()

    # --- equations ------------------------------------------------------------------------------
    # f = A x + B u + c + N n(x, y, u): the linear blocks are one matrix product and the few
    # nonlinear terms (NL_TERMS per generator, then the PCC angle) enter through N. The network is
    # g = W [y; generator currents; nonlinear load currents]. The cost of a call is set by the
    # number of numpy operations on 3-element arrays, not by the arithmetic, hence the fusion.
    def _build_dynamics(self) -> None:
        ng, nx = self.ng, self.nx
        A, B, c = np.zeros((nx, nx)), np.zeros((nx, self.nu)), np.zeros(nx)
        N = np.zeros((nx, len(NL_TERMS) * ng + 1))
        theta = N.shape[1] - 1

        for k in range(ng):
            st = {name: k * NG_STATES + j for j, name in enumerate(GEN_STATES)}
            nl = {name: j * ng + k for j, name in enumerate(NL_TERMS)}

            def eq(row, scale, states=(), inputs=(), terms=(), const=0.0):
                """d(row)/dt = scale * (sum of coefficient * variable + const)."""
                i = st[row]  # noqa: B023 (used at once)
                for name, a in states:
                    A[i, st[name]] += scale * a  # noqa: B023
                for j, a in inputs:
                    B[i, j] += scale * a
                for name, a in terms:
                    N[i, nl[name]] += scale * a  # noqa: B023
                c[i] += scale * const

            t3_tc, t4_t5, kf_tf = self.t3[k] / self.tc[k], self.t4[k] / self.t5[k], self.kf[k] / self.tf[k]
            # Swing (the frame speed term is added per call) and two-axis flux dynamics;
            # pm = tg3 + T4/T5 (tg2 + T3/Tc tg1) is the lead-lag output of the governor.
            eq("delta", self.omega_b, [("omega", 1.0)])
            eq("omega", 1.0 / (2 * self.H[k]), [("tg3", 1.0), ("tg2", t4_t5), ("tg1", t4_t5 * t3_tc),
                                                ("omega", -self.D[k])], terms=[("te", -1.0)], const=self.D[k])
            eq("eq1", 1.0 / self.td01[k], [("efd", 1.0), ("eq1", -1.0)], terms=[("i_d", -(self.xd[k] - self.xd1[k]))])
            eq("ed1", 1.0 / self.tq01[k], [("ed1", -1.0)], terms=[("i_q", self.xq[k] - self.xq1[k])])
            # AVR / exciter (DC1A type) with reactive droop compensation in the measurement.
            eq("vm", 1.0 / self.tr[k], [("vm", -1.0)], terms=[("vt", 1.0), ("qe", self.kv[k])])
            eq("vr", 1.0 / self.ta[k], [("vm", -self.ka[k]), ("efd", -self.ka[k] * kf_tf), ("rf", self.ka[k]),
                                        ("vr", -1.0)], inputs=[(ng + k, self.ka[k])])
            eq("rf", 1.0 / self.tf[k], [("efd", kf_tf), ("rf", -1.0)])
            eq("efd", 1.0 / self.te[k], [("vr", 1.0), ("efd", -self.ke[k])], terms=[("sat", -self.ae[k])])
            # Turbine governor (PSAT type I): limited droop output p_gov, servo, transient gain, lag.
            eq("tg1", 1.0 / self.ts[k], [("tg1", -1.0)], terms=[("p_gov", 1.0)])
            eq("tg2", 1.0 / self.tc[k], [("tg1", 1.0 - t3_tc), ("tg2", -1.0)])
            eq("tg3", 1.0 / self.t5[k], [("tg1", (1.0 - t4_t5) * t3_tc), ("tg2", 1.0 - t4_t5), ("tg3", -1.0)])
        # PCC frequency measurement: washout of the bus angle, then a lag (PSAT/ANDES BusFreq):
        # w = (theta - theta0) / (omega_b Tf) + xf;  xf' = -w / Tf;  wf' = (1 + w - wf) / Tw.
        xf, wf, tf, tw = self.idx_xf, self.idx_wf, self.fm_tf, self.fm_tw
        A[xf, xf] = -1.0 / tf
        N[xf, theta] = -1.0 / (self.omega_b * tf * tf)
        A[wf, xf], A[wf, wf], c[wf] = 1.0 / tw, -1.0 / tw, 1.0 / tw
        N[wf, theta] = 1.0 / (self.omega_b * tf * tw)
        self._A, self._Bu, self._c0, self._N = A, B, c, N
        self._F = np.hstack([A, N, B])  # f = F [x; n; u] + c: one product
        self.df_dframe_angle = N[:, theta].copy()  # f is linear in the frame angle (the PCC block)
        self._frame_col = np.zeros(nx)
        self._frame_col[self.s_delta] = -self.omega_b
        self._c_speed = None

    def _build_network(self) -> None:
        """W of g = W [y; i_d sin + i_q cos; i_q sin - i_d cos; load currents] (system base): the
        admittance matrix, the constant-impedance loads (linear in V at every voltage) and the
        incidence of the generators and of the other loads."""
        nb, ng, ld = self.nb, self.ng, self.loads
        on = self.load_on
        lin = ld.exponent == 2.0
        nl = np.flatnonzero(~lin & (on > 0))
        W = np.zeros((2 * nb, 2 * nb + 2 * ng + 2 * nl.size))
        W[:nb, :nb], W[:nb, nb:2 * nb] = -self.G, self.B
        W[nb:, :nb], W[nb:, nb:2 * nb] = -self.B, -self.G
        for k in np.flatnonzero(lin & (on > 0)):  # I = conj(S0) V
            br, bi, p, q = ld.bus[k], nb + ld.bus[k], ld.p_pu[k], ld.q_pu[k]
            W[br, br] -= p
            W[br, bi] -= q
            W[bi, bi] -= p
            W[bi, br] += q
        W[self.gen_bus, 2 * nb + np.arange(ng)] = self.s_ratio
        W[nb + self.gen_bus, 2 * nb + ng + np.arange(ng)] = self.s_ratio
        j = 2 * nb + 2 * ng + np.arange(nl.size)
        W[ld.bus[nl], j] = -1.0
        W[nb + ld.bus[nl], j + nl.size] = -1.0
        # Their currents: s(V)/|V|^2 times [P Vr + Q Vi; P Vi - Q Vr].
        Ml = np.zeros((2 * nl.size, 2 * nb))
        r, n = np.arange(nl.size), nl.size
        Ml[r, ld.bus[nl]], Ml[r, nb + ld.bus[nl]] = ld.p_pu[nl], ld.q_pu[nl]
        Ml[n + r, nb + ld.bus[nl]], Ml[n + r, ld.bus[nl]] = ld.p_pu[nl], -ld.q_pu[nl]
        self._W, self._Ml, self._n_nl = W, Ml, n
        self._load_v = np.concatenate([ld.bus[nl], nb + ld.bus[nl]])
        self._load_e = 0.5 * ld.exponent[nl] - 1.0
        self._load_e2 = self._load_e[:, None]

    @property
    def vr_held(self) -> np.ndarray | None:
        """AVR limiter status frozen by the integrator over a step (None: decided from the values)."""
        return self._vr_held

    @vr_held.setter
    def vr_held(self, held: np.ndarray | None) -> None:
        self._vr_held = held
        self._vr_held_any = held is not None and bool(held.any())

    def _params(self, nd: int) -> dict:
        """Per-generator parameters shaped for 1-D (n,) or batched (n, K) evaluation (cached)."""
        cache = self._param_cache.get(nd)
        if cache is None:
            c = lambda a: _col(np.asarray(a, dtype=float), nd)  # noqa: E731
            det = self.ra**2 + self.xd1 * self.xq1
            cache = {
                "ra": c(self.ra), "ra_det": c(self.ra / det), "xd1_det": c(self.xd1 / det),
                "xq1_det": c(self.xq1 / det), "s": c(self.s_ratio), "be": c(self.be),
                "vr_max": c(self.vr_max), "vr_min": c(self.vr_min), "inv_r": c(1.0 / self.R),
                "p_max": c(self.p_max), "p_min": c(self.p_min),
            }
            self._param_cache[nd] = cache
        return cache

    def _machine(self, x, y, P):
        """Stator algebra: dq voltages and currents, on machine base."""
        delta, eq1, ed1 = x[self.s_delta], x[self.s_eq1], x[self.s_ed1]
        vg = self._terminal_v(y)
        vr, vi = vg[:self.ng], vg[self.ng:]
        sd, cd = np.sin(delta), np.cos(delta)
        vd = vr * sd - vi * cd
        vq = vr * cd + vi * sd
        a, b = ed1 - vd, eq1 - vq
        i_d = P["ra_det"] * a + P["xq1_det"] * b
        i_q = P["ra_det"] * b - P["xd1_det"] * a
        return sd, cd, vd, vq, i_d, i_q, vr, vi

    def _terminal_v(self, y):
        """Vr, then Vi of the voltage each machine's stator algebra sees."""
        return y[self.gen_v]

    @property
    def node_names(self) -> list[str]:
        """One name per voltage node (the order of Vr in y, and of Vi after it)."""
        return [b.name for b in self.case.buses]

    def generator_nodes(self) -> np.ndarray:
        """The voltage nodes the machines inject into."""
        return self.gen_bus

    def deenergised_nodes(self) -> np.ndarray:
        """Voltage nodes with no path through the network to a machine (an island that a line opening left
        without a source): their solution is V = 0, which Newton from the pre-event voltages may miss (an
        island of constant-power loads has a spurious root at |V| -> infinity, where their current vanishes)."""
        from scipy.sparse.csgraph import connected_components

        nb = self.nb
        adj = (np.abs(self._W[:nb, :nb]) + np.abs(self._W[:nb, nb:2 * nb])) > 0
        _, label = connected_components(adj, directed=False)
        live = np.isin(label, label[self.generator_nodes()])
        return np.flatnonzero(~live)

    def pcc_angle(self, y):
        """PCC voltage angle in the frame (unwrapped around ``theta_ref``)."""
        ref = self.theta_ref
        cr, sr = math.cos(ref), math.sin(ref)
        if y.ndim == 1 and y.dtype == np.float64:  # plain floats: numpy scalars cost more
            vr, vi = float(y[self.pcc]), float(y[self.nb + self.pcc])
            return ref + math.atan((vi * cr - vr * sr) / (vr * cr + vi * sr))
        vr, vi = y[self.pcc], y[self.nb + self.pcc]
        return ref + np.arctan((vi * cr - vr * sr) / (vr * cr + vi * sr))

    def fg(self, x, y, u):
        """Both halves of the DAE, sharing the stator algebra: returns (f, g)."""
        nd = x.ndim
        P = self._params(nd)
        sd, cd, vd, vq, i_d, i_q, vr, vi = self._machine(x, y, P)
        omega, efd = x[self.s_omega], x[self.s_efd]
        w_ref = u[: self.ng]
        if nd > 1 and u.ndim == 1:
            w_ref = w_ref[:, None]
        te = vd * i_d + vq * i_q + P["ra"] * (i_d * i_d + i_q * i_q)
        qe = vq * i_d - vd * i_q
        vt = np.sqrt(vr * vr + vi * vi)
        sat = np.exp(P["be"] * efd) * efd
        p_gov = np.minimum(np.maximum((w_ref - omega) * P["inv_r"], P["p_min"]), P["p_max"])
        # The block sees the absolute angle (against the nominal frame), whatever frame we use.
        theta = self.pcc_angle(y) + (self.frame_angle - self.theta0)
        if self._c_speed != self.frame_speed:
            self._c = self._c0 + self.frame_speed * self._frame_col
            self._c1 = self._c[:, None]
            self._c_speed = self.frame_speed
        if nd == 1:
            dx = _mul(self._F, np.concatenate((x, te, i_d, i_q, vt, qe, sat, p_gov, (theta,), u))) + self._c
        else:
            if u.ndim == 1:
                u = np.broadcast_to(u[:, None], (u.size, x.shape[1]))
            theta = np.broadcast_to(theta, x.shape[1:])[None]
            dx = _mul(self._F, np.concatenate((x, te, i_d, i_q, vt, qe, sat, p_gov, theta, u))) + self._c1
        # Non-windup limiter: the regulator state stops at its limits. The integrator freezes which
        # limits are active over a step (``vr_held``) so that Newton sees a smooth system.
        if self._vr_held is None:
            rv, rd = np.real(x[self.s_vr]), np.real(dx[self.s_vr])
            held = ((rv >= P["vr_max"]) & (rd > 0)) | ((rv <= P["vr_min"]) & (rd < 0))
            if held.any():
                dx[self.s_vr] = np.where(held, 0.0, dx[self.s_vr])
        elif self._vr_held_any:
            held = self._vr_held if nd == 1 else self._vr_held[:, None]
            dx[self.s_vr] = np.where(held, 0.0, dx[self.s_vr])
        return dx, self._network(y, i_d * sd + i_q * cd, i_q * sd - i_d * cd, nd)

    def _network(self, y, i_re, i_im, nd):
        """g: current balance at every bus (generator injection - load current - Y V = 0) for the machine
        currents (i_re, i_im, machine base, frame coordinates); non-constant-impedance loads draw
        s(V)/|V|^2 conj(S0) V, constant impedance below v_low."""
        vl = y[self._load_v]
        sq = vl * vl
        k = self._n_nl
        fac = np.maximum(sq[:k] + sq[k:], self._v_low2) ** (self._load_e if nd == 1 else self._load_e2)
        il = _mul(self._Ml, y) * np.concatenate((fac, fac))
        return _mul(self._W, np.concatenate((y, i_re, i_im, il)))

    def f(self, x, y, u):
        return self.fg(x, y, u)[0]

    def g(self, x, y):
        return self.fg(x, y, self._u_dummy)[1]

    def outputs(self, x, y):
        """Measured outputs: f_pcc, v_pcc (p.u.), then P_i and Q_i of each generator (system base)."""
        P = self._params(x.ndim)
        _, _, vd, vq, i_d, i_q, _, _ = self._machine(x, y, P)
        s = P["s"]
        vpcc = np.sqrt(y[self.pcc] ** 2 + y[self.nb + self.pcc] ** 2)
        return np.concatenate((x[self.idx_wf][None], vpcc[None], (vd * i_d + vq * i_q) * s,
                               (vq * i_d - vd * i_q) * s))

    def terminal_voltages(self, y) -> np.ndarray:
        return np.hypot(y[self.gen_bus], y[self.nb + self.gen_bus])

    # --- initialisation -------------------------------------------------------------------------
    def initialise(self, pf: PowerFlowResult | None = None) -> Operating:
        """States, algebraic variables and inputs with all derivatives zero at the power-flow point."""
        if pf is None:
            pf = solve_power_flow(self.case, self.topology)
        y = np.concatenate([pf.v.real, pf.v.imag])
        s_m = (pf.p_gen_pu + 1j * pf.q_gen_pu) / self.s_ratio   # machine base
        return self._initialise_machines(y, pf.v[self.gen_bus], s_m, float(np.angle(pf.v[self.pcc])))

    def _initialise_machines(self, y: np.ndarray, v_t: np.ndarray, s_m: np.ndarray, theta_pcc: float) -> Operating:
        """Machine, AVR, governor and PCC-block states in equilibrium with terminal voltages ``v_t`` (complex,
        frame coordinates) and terminal powers ``s_m`` (machine base) of the machines' stator algebra."""
        x = np.zeros(self.nx)
        k = self.gen_state_index
        i_t = np.conj(s_m / v_t)
        e_q = v_t + (self.ra + 1j * self.xq) * i_t
        delta = np.angle(e_q)
        rot = np.exp(-1j * (delta - np.pi / 2))
        idq, vdq = i_t * rot, v_t * rot
        i_d, i_q, vd, vq = idq.real, idq.imag, vdq.real, vdq.imag
        ed1 = vd + self.ra * i_d - self.xq1 * i_q
        eq1 = vq + self.ra * i_q + self.xd1 * i_d
        efd = eq1 + (self.xd - self.xd1) * i_d
        te = vd * i_d + vq * i_q + self.ra * (i_d**2 + i_q**2)
        qe = vq * i_d - vd * i_q
        x[k("delta")], x[k("omega")], x[k("eq1")], x[k("ed1")] = delta, 1.0, eq1, ed1
        se = self.ae * np.exp(self.be * efd)
        vr_ = (self.ke + se) * efd
        vm = np.abs(v_t) + self.kv * qe
        x[k("vm")], x[k("vr")], x[k("rf")], x[k("efd")] = vm, vr_, self.kf / self.tf * efd, efd
        v_ref = vm + vr_ / self.ka
        pm = te
        x[k("tg1")] = pm
        x[k("tg2")] = (1 - self.t3 / self.tc) * pm
        x[k("tg3")] = (1 - self.t4 / self.t5) * pm
        w_ref = 1.0 + self.R * pm
        for name, val, lo, hi in (("governor power", pm, self.p_min, self.p_max),
                                  ("AVR regulator output", vr_, self.vr_min, self.vr_max)):
            bad = np.flatnonzero((val < lo) | (val > hi))
            if bad.size:
                g = self.case.generators[bad[0]]
                raise CaseError(f"generators[{bad[0]}]", f"{g.name}: initial {name} {val[bad[0]]:.4f} p.u. is "
                                f"outside its limits [{lo[bad[0]]}, {hi[bad[0]]}]")
        self.theta0 = self.theta_ref = theta_pcc
        self.frame_speed, self.frame_angle = 1.0, 0.0
        x[self.idx_xf], x[self.idx_wf] = 0.0, 1.0
        return Operating(x, y, np.concatenate([w_ref, v_ref]))

    def angle_shift_direction(self) -> np.ndarray:
        """The state direction of a uniform shift of all angles (the structural zero eigenvalue)."""
        v = np.zeros(self.nx)
        v[self.gen_state_index("delta")] = 1.0
        v[self.idx_xf] = -1.0 / (self.omega_b * self.fm_tf)
        return v
