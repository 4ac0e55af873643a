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

from dataclasses import dataclass

import numpy as np

from .case import Case
from .errors import CaseError
from .network import LoadSet, Topology, admittance_matrix
from .powerflow import PowerFlowResult, solve_power_flow

GEN_STATES = ("delta", "omega", "eq1", "ed1", "vm", "vr", "rf", "efd", "tg1", "tg2", "tg3")
NG_STATES = len(GEN_STATES)


def _col(a: np.ndarray, ndim: int) -> np.ndarray:
    return a.reshape((-1,) + (1,) * (ndim - 1))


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
        self.gen_inc = np.zeros((nb, ng))
        self.gen_inc[self.gen_bus, np.arange(ng)] = 1.0
        self.theta0 = 0.0      # PCC angle at initialisation (frequency block reference)
        self.theta_ref = 0.0   # unwrapping reference for the PCC angle (frame coordinates)
        self.frame_speed = 1.0  # p.u.
        self.frame_angle = 0.0  # rad, frame angle against the nominal-frequency frame
        self.vr_held: np.ndarray | None = None  # AVR limiter state frozen by the integrator
        self._param_cache: dict = {}
        self._u_dummy = np.ones(self.nu)  # g does not depend on u
        for k, name in enumerate(GEN_STATES):
            setattr(self, f"i_{name}", self.gen_state_index(name))
            # The same entries as a strided slice: a view, much cheaper than fancy indexing.
            setattr(self, f"s_{name}", slice(k, k + NG_STATES * self.ng, NG_STATES))
        self.gen_bus_i = self.nb + self.gen_bus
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
    def _params(self, nd: int) -> dict:
        """Per-generator parameters shaped for 1-D (n,) or batched (n, K) evaluation (cached)."""
        cache = self._param_cache.get(nd)
        if cache is None:
            c = lambda a: _col(np.asarray(a, dtype=float), nd)  # noqa: E731
            cache = {
                "ra": c(self.ra), "xd1": c(self.xd1), "xq1": c(self.xq1),
                "det": c(self.ra**2 + self.xd1 * self.xq1), "s": c(self.s_ratio),
                "two_h": c(2 * self.H), "d": c(self.D), "xd_xd1": c(self.xd - self.xd1),
                "xq_xq1": c(self.xq - self.xq1), "td01": c(self.td01), "tq01": c(self.tq01),
                "kv": c(self.kv), "tr": c(self.tr), "ka": c(self.ka), "ta": c(self.ta),
                "kf_tf": c(self.kf / self.tf), "tf": c(self.tf), "ke": c(self.ke), "ae": c(self.ae),
                "be": c(self.be), "te": c(self.te), "vr_max": c(self.vr_max), "vr_min": c(self.vr_min),
                "inv_r": c(1.0 / self.R), "p_max": c(self.p_max), "p_min": c(self.p_min), "ts": c(self.ts),
                "tc": c(self.tc), "t3_tc": c(self.t3 / self.tc), "t4_t5": c(self.t4 / self.t5), "t5": c(self.t5),
            }
            self._param_cache[nd] = cache
        return cache

    def _machine(self, x, y, P):
        """Stator algebra: dq voltages and currents, electrical power, on machine base."""
        delta, eq1, ed1 = x[self.s_delta], x[self.s_eq1], x[self.s_ed1]
        vr, vi = y[self.gen_bus], y[self.gen_bus_i]
        sd, cd = np.sin(delta), np.cos(delta)
        vd = vr * sd - vi * cd
        vq = vr * cd + vi * sd
        a, b = ed1 - vd, eq1 - vq
        i_d = (P["ra"] * a + P["xq1"] * b) / P["det"]
        i_q = (P["ra"] * b - P["xd1"] * a) / P["det"]
        return sd, cd, vd, vq, i_d, i_q, vr, vi

    def pcc_angle(self, y):
        """PCC voltage angle in the frame (unwrapped around ``theta_ref``)."""
        vr, vi = y[self.pcc], y[self.nb + self.pcc]
        cr, sr = np.cos(self.theta_ref), np.sin(self.theta_ref)
        return self.theta_ref + np.arctan((-vr * sr + vi * cr) / (vr * cr + vi * sr))

    def fg(self, x, y, u):
        """Both halves of the DAE, sharing the stator algebra: returns (f, g)."""
        nd = x.ndim
        P = self._params(nd)
        sd, cd, vd, vq, i_d, i_q, vr, vi = self._machine(x, y, P)
        omega, eq1, ed1 = x[self.s_omega], x[self.s_eq1], x[self.s_ed1]
        vm, vr_, rf, efd = x[self.s_vm], x[self.s_vr], x[self.s_rf], x[self.s_efd]
        tg1, tg2, tg3 = x[self.s_tg1], x[self.s_tg2], x[self.s_tg3]
        w_ref, v_ref = u[: self.ng], u[self.ng:]
        if nd > 1 and w_ref.ndim == 1:
            w_ref, v_ref = w_ref[:, None], v_ref[:, None]
        pe = vd * i_d + vq * i_q
        qe = vq * i_d - vd * i_q
        te = pe + P["ra"] * (i_d * i_d + i_q * i_q)
        dx = np.empty(x.shape, dtype=np.result_type(x, y, u))
        # Swing and two-axis flux dynamics.
        dw = omega - 1.0
        dx[self.s_delta] = self.omega_b * (omega - self.frame_speed)
        lead = tg2 + P["t3_tc"] * tg1
        pm = tg3 + P["t4_t5"] * lead
        dx[self.s_omega] = (pm - te - P["d"] * dw) / P["two_h"]
        dx[self.s_eq1] = (efd - eq1 - P["xd_xd1"] * i_d) / P["td01"]
        dx[self.s_ed1] = (P["xq_xq1"] * i_q - ed1) / P["tq01"]
        # AVR / exciter (DC1A type) with reactive droop compensation in the measurement.
        dx[self.s_vm] = (np.sqrt(vr * vr + vi * vi) + P["kv"] * qe - vm) / P["tr"]
        fb = P["kf_tf"] * efd
        d_vr = (P["ka"] * (v_ref - vm - (fb - rf)) - vr_) / P["ta"]
        # Non-windup limiter: the regulator state stops at its limits. The integrator freezes which
        # limits are active over a step (``vr_held``) so that Newton sees a smooth system.
        if self.vr_held is None:
            rv, rd = np.real(vr_), np.real(d_vr)
            held = ((rv >= P["vr_max"]) & (rd > 0)) | ((rv <= P["vr_min"]) & (rd < 0))
        else:
            held = self.vr_held if nd == 1 else self.vr_held[:, None]
        dx[self.s_vr] = np.where(held, 0.0, d_vr)
        dx[self.s_rf] = (fb - rf) / P["tf"]
        dx[self.s_efd] = (vr_ - (P["ke"] + P["ae"] * np.exp(P["be"] * efd)) * efd) / P["te"]
        # Turbine governor (PSAT type I): droop, output limits, servo, transient gain, lag.
        p_in = (w_ref - omega) * P["inv_r"]
        rp = np.real(p_in)
        p_in = np.where(rp > P["p_max"], P["p_max"] + 0.0 * p_in,
                        np.where(rp < P["p_min"], P["p_min"] + 0.0 * p_in, p_in))
        dx[self.s_tg1] = (p_in - tg1) / P["ts"]
        dx[self.s_tg2] = ((1.0 - P["t3_tc"]) * tg1 - tg2) / P["tc"]
        dx[self.s_tg3] = ((1.0 - P["t4_t5"]) * lead - tg3) / P["t5"]
        # PCC frequency measurement: washout of the bus angle, then a lag (PSAT/ANDES BusFreq).
        # The block sees the absolute angle (against the nominal frame), whatever frame we use.
        theta = self.pcc_angle(y) + self.frame_angle
        w = (theta - self.theta0) / (self.omega_b * self.fm_tf) + x[self.idx_xf]
        dx[self.idx_xf] = -w / self.fm_tf
        dx[self.idx_wf] = (1.0 + w - x[self.idx_wf]) / self.fm_tw
        # Network: current balance at every bus (generator injection - load current - Y V = 0).
        s = P["s"]
        ig_r = (i_d * sd + i_q * cd) * s
        ig_i = (i_q * sd - i_d * cd) * s
        nb = self.nb
        vr_b, vi_b = y[:nb], y[nb:]
        lr, li = self.loads.currents(vr_b, vi_b, self.load_on)
        g = np.empty(y.shape, dtype=dx.dtype)
        g[:nb] = self.gen_inc @ ig_r - self.loads.incidence @ lr - (self.G @ vr_b - self.B @ vi_b)
        g[nb:] = self.gen_inc @ ig_i - self.loads.incidence @ li - (self.B @ vr_b + self.G @ vi_b)
        return dx, g

    def f(self, x, y, u):
        return self.fg(x, y, u)[0]

    def g(self, x, y):
        return self.fg(x, y, self._u_dummy)[1]

    def outputs(self, x, y):
        """Measured outputs: f_pcc, v_pcc (p.u.), then P_i and Q_i of each generator (system base)."""
        P = self._params(x.ndim)
        _, _, vd, vq, i_d, i_q, _, _ = self._machine(x, y, P)
        pe = vd * i_d + vq * i_q
        qe = vq * i_d - vd * i_q
        s = P["s"]
        vpcc = np.sqrt(y[self.pcc] ** 2 + y[self.nb + self.pcc] ** 2)
        return np.concatenate([x[self.idx_wf][None], vpcc[None], pe * s, qe * s])

    def terminal_voltages(self, y) -> np.ndarray:
        return np.hypot(y[self.gen_bus], y[self.nb + self.gen_bus])

    # --- initialisation -------------------------------------------------------------------------
    def initialise(self, pf: PowerFlowResult | None = None) -> Operating:
        """States, algebraic variables and inputs with all derivatives zero at the power-flow point."""
        if pf is None:
            pf = solve_power_flow(self.case, self.topology)
        x = np.zeros(self.nx)
        y = np.concatenate([pf.v.real, pf.v.imag])
        k = self.gen_state_index
        v_t = pf.v[self.gen_bus]
        s_m = (pf.p_gen_pu + 1j * pf.q_gen_pu) / self.s_ratio   # machine base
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
        self.theta0 = self.theta_ref = float(np.angle(pf.v[self.pcc]))
        self.frame_speed, self.frame_angle = 1.0, 0.0
        x[self.idx_xf], x[self.idx_wf] = 0.0, 1.0
        return Operating(x, y, np.concatenate([w_ref, v_ref]))

    def angle_shift_direction(self) -> np.ndarray:
        """The state direction of a uniform shift of all angles (the structural zero eigenvalue)."""
        v = np.zeros(self.nx)
        v[self.gen_state_index("delta")] = 1.0
        v[self.idx_xf] = -1.0 / (self.omega_b * self.fm_tf)
        return v
