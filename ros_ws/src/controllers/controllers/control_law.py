"""The microgrid control law: the MGC's PI regulation and dispatch, and each LC's droop references.

This is the one implementation of the control law. The ROS nodes call it, the offline hybrid
simulator calls it, and the analyser derives its exact discrete state-space form by probing it
(``discrete_state_space``), so the stability region describes the code that runs.

Per sample k (period h_s), with measurements of PCC frequency and voltage and of each generator's
P and Q (p.u., system base):
  MGC   e_f = f_op - f_pcc,  e_v = V_op - v_pcc                              (paper Eq. 7)
        I_f[k] = I_f[k-1] + K_I,f * h * e_f[k];  delta_f[k] = I_f[k] + K_P,f * e_f[k]
        (likewise for the voltage), P_des,i = W_i * sum_j P_j,  Q_des,i = W_i * sum_j Q_j (Eq. 11)
  LC_i  omega_ref,i = f'_op + K_f,i * P_des,i,   v_ref,i = V'_op,i + K_V,i * Q_des,i     (Eq. 2)
        with f'_op = f_op + delta_f, V'_op,i = V_op,i + delta_v + S_i, P_des,i and Q_des,i on the
        machine's own rating, K_f = the governor droop R and K_V = the AVR's reactive droop.
        S_i[k] = S_i[k-1] + K_sh * h * (Q_des,i - Q_i[k]) is the LC's reactive-sharing trim: the
        frequency is common to all machines, so droop alone shares P exactly, but the terminal
        voltages differ, so droop alone leaves Q shared unevenly (by (V'_op - V_t,i) / K_V).
        The trims sum to zero by construction (sum_i Q_des,i = sum_i Q_i) and do not fight the
        PCC voltage regulation.
The operating references f_op and V_op,i are calibrated once from the initial operating point so
that it is an equilibrium of the closed loop (a commissioning step: it absorbs the stator losses
and each generator's own terminal voltage).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True)
class ControlParams:
    generators: tuple[str, ...]
    s_ratio: np.ndarray          # S_i / S_base
    weights: np.ndarray          # W_i = S_i / sum S
    droop_f_pu: np.ndarray       # K_f,i (machine base)
    droop_v_pu: np.ndarray       # K_V,i (machine base)
    kp_f: float
    ki_f: float
    kp_v: float
    ki_v: float
    sharing_ki_per_s: float = 0.02  # K_sh, reactive-sharing trim of the LCs (machine pu V per pu Q per s)
    f_op_pu: float = 1.0         # PCC targets
    v_pcc_op_pu: float = 1.0
    # LC calibration: reference at zero command, per generator (machine base).
    omega_ref0_pu: np.ndarray = field(default_factory=lambda: np.zeros(0))
    v_ref0_pu: np.ndarray = field(default_factory=lambda: np.zeros(0))
    p_des0_pu: np.ndarray = field(default_factory=lambda: np.zeros(0))  # system base
    q_des0_pu: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def scaled(self, kp: float = 1.0, ki: float = 1.0) -> ControlParams:
        """The same controller with the PI gains multiplied (gain sweeps, paper Fig. 8-9)."""
        return replace(self, kp_f=self.kp_f * kp, kp_v=self.kp_v * kp, ki_f=self.ki_f * ki, ki_v=self.ki_v * ki)

    @property
    def n_gen(self) -> int:
        return len(self.generators)


def control_params_from_case(case, u0: np.ndarray, outputs0: np.ndarray) -> ControlParams:
    """Parameters from a case and its initial operating point (inputs u0, outputs y0)."""
    ng = len(case.generators)
    s = np.array([g.s_kva for g in case.generators]) / case.s_base_kva
    p0, q0 = outputs0[2:2 + ng], outputs0[2 + ng:2 + 2 * ng]
    w = s / s.sum()
    return ControlParams(
        generators=tuple(g.name for g in case.generators), s_ratio=s, weights=w,
        droop_f_pu=np.array([g.governor.r_pu for g in case.generators]),
        droop_v_pu=np.array([g.avr.kv_droop_pu for g in case.generators]),
        kp_f=case.freq_pi.kp, ki_f=case.freq_pi.ki, kp_v=case.volt_pi.kp, ki_v=case.volt_pi.ki,
        omega_ref0_pu=np.asarray(u0[:ng], float).copy(), v_ref0_pu=np.asarray(u0[ng:], float).copy(),
        p_des0_pu=w * p0.sum(), q_des0_pu=w * q0.sum(),
    )


@dataclass(frozen=True)
class Command:
    """What the MGC sends to one LC for sample k."""

    sample_index: int
    generator: str
    p_des_pu: float   # system base
    q_des_pu: float
    delta_f_pu: float
    delta_v_pu: float


class MicrogridController:
    """The MGC: discrete PI on the PCC errors and dispatch by rating, one update per sample."""

    def __init__(self, params: ControlParams, h_s: float):
        if not h_s > 0:
            raise ValueError(f"h_s must be > 0, got {h_s!r}")
        self.params, self.h_s = params, float(h_s)
        self.int_f = 0.0
        self.int_v = 0.0

    def set_period(self, h_s: float) -> None:
        """A new reporting period (the integrators keep their values)."""
        if not h_s > 0:
            raise ValueError(f"h_s must be > 0, got {h_s!r}")
        self.h_s = float(h_s)

    @property
    def state(self) -> np.ndarray:
        return np.array([self.int_f, self.int_v])

    @state.setter
    def state(self, value) -> None:
        self.int_f, self.int_v = (float(v) for v in value)

    def step(self, k: int, f_pcc_pu: float, v_pcc_pu: float, p_pu, q_pu) -> list[Command]:
        """One sample: update the integrators with sample k and return one command per generator."""
        p = self.params
        e_f = p.f_op_pu - f_pcc_pu
        e_v = p.v_pcc_op_pu - v_pcc_pu
        self.int_f += p.ki_f * self.h_s * e_f
        self.int_v += p.ki_v * self.h_s * e_v
        delta_f = self.int_f + p.kp_f * e_f
        delta_v = self.int_v + p.kp_v * e_v
        p_tot, q_tot = float(np.sum(p_pu)), float(np.sum(q_pu))
        return [Command(k, name, p.weights[i] * p_tot, p.weights[i] * q_tot, delta_f, delta_v)
                for i, name in enumerate(p.generators)]

    def init_from_references(self, f_pcc_pu: float, v_pcc_pu: float, p_pu, q_pu, omega_ref_pu, v_ref_pu,
                             q_trim_pu=None, envelope: Envelope | None = None,
                             lc_h_s: float | None = None) -> tuple[float, float]:
        """Bumpless (re)start: set the integrators so that the next ``step`` with these measurements
        gives commands that reproduce the references the LCs hold (``omega_ref_pu``, ``v_ref_pu`` and
        their sharing trims ``q_trim_pu``, per generator), inverting the LC droop (Eq. 2) with the
        LCs' envelope on the dispatched powers and their trim update (period ``lc_h_s``, default h).
        delta_f and delta_v are common to all generators: when the held references do not come from
        one command, each is the average of the per-generator values weighted by S_i / K_i, so that
        the reference steps at the first command add up to no net power (frequency) or reactive
        (voltage) step. Returns (delta_f, delta_v) of that first command."""
        p = self.params
        s = np.asarray(p.s_ratio, float)
        e_f = p.f_op_pu - f_pcc_pu
        e_v = p.v_pcc_op_pu - v_pcc_pu
        q_meas = np.asarray(q_pu, float)
        p_des = p.weights * float(np.sum(p_pu))
        q_des = p.weights * float(np.sum(q_meas))
        if envelope is not None:
            p_des = np.clip(p_des, envelope.p_frac[0] * s, envelope.p_frac[1] * s)
            q_des = np.clip(q_des, envelope.q_frac[0] * s, envelope.q_frac[1] * s)
        h_lc = self.h_s if lc_h_s is None else float(lc_h_s)
        trim = np.zeros(p.n_gen) if q_trim_pu is None else np.asarray(q_trim_pu, float)
        trim = trim + p.sharing_ki_per_s * h_lc * (q_des - q_meas) / s
        df = np.asarray(omega_ref_pu, float) - p.omega_ref0_pu - p.droop_f_pu * (p_des - p.p_des0_pu) / s
        dv = np.asarray(v_ref_pu, float) - p.v_ref0_pu - p.droop_v_pu * (q_des - p.q_des0_pu) / s - trim
        delta_f = float(np.average(df, weights=s / p.droop_f_pu))
        delta_v = float(np.average(dv, weights=s / p.droop_v_pu))
        # step() adds ki * h * e before it forms delta = int + kp * e
        self.int_f = delta_f - p.kp_f * e_f - p.ki_f * self.h_s * e_f
        self.int_v = delta_v - p.kp_v * e_v - p.ki_v * self.h_s * e_v
        return delta_f, delta_v


class TieBiasController(MicrogridController):
    """The MGC of one microgrid among networked ones: its frequency PI acts on the area control error in
    frequency units, f_pcc + (P_tie − P_tie,sched) / β (multi-area AGC's ACE = ΔP_tie + β Δf divided by β), so
    that M microgrids sharing one frequency have one equilibrium (the schedule) instead of a line of them.
    P_tie: the active power the microgrid sends out over its ties (system base), measured at its PCC;
    β (p.u. power per p.u. frequency) > 0. ``analysis.large_ncs`` linearises exactly this law."""

    def __init__(self, params: ControlParams, h_s: float, p_tie_sched_pu: float = 0.0, tie_bias_pu: float = 1.0):
        super().__init__(params, h_s)
        if not (math.isfinite(p_tie_sched_pu) and math.isfinite(tie_bias_pu) and tie_bias_pu > 0):
            raise ValueError(f"tie_bias_pu must be finite and > 0 and p_tie_sched_pu finite (got {tie_bias_pu!r}, "
                             f"{p_tie_sched_pu!r})")
        self.p_tie_sched_pu, self.tie_bias_pu = float(p_tie_sched_pu), float(tie_bias_pu)

    def step(self, k: int, f_pcc_pu: float, v_pcc_pu: float, p_pu, q_pu, p_tie_pu: float | None = None):
        if p_tie_pu is None:
            raise ValueError(f"sample {k}: the tie-bias MGC needs the PCC's tie-line power (p_tie_pu)")
        return super().step(k, f_pcc_pu + (p_tie_pu - self.p_tie_sched_pu) / self.tie_bias_pu, v_pcc_pu, p_pu, q_pu)


@dataclass(frozen=True)
class Envelope:
    """Physical limits an LC enforces on what it is told, as field controllers do: the dispatched powers
    are clamped to the generator's capability (a fraction of its rating: reverse power and short-time
    overload) and the governor and AVR references to their ranges. The offline simulator and the LC
    node apply the same envelope, so that a clamp changes both alike."""

    omega_ref_pu: tuple[float, float] = (0.90, 1.15)   # speed reference [pu]
    v_ref_pu: tuple[float, float] = (0.80, 1.25)       # terminal voltage reference [pu]
    p_frac: tuple[float, float] = (-0.2, 1.5)          # dispatched P / rating
    q_frac: tuple[float, float] = (-1.5, 1.5)          # dispatched Q / rating

    def __post_init__(self):
        for name in ("omega_ref_pu", "v_ref_pu", "p_frac", "q_frac"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"envelope.{name} must be two finite numbers lo < hi (got {lo!r}, {hi!r})")


def _clamp(x: float, lo: float, hi: float) -> tuple[float, bool]:
    if x < lo:
        return lo, True
    if x > hi:
        return hi, True
    return x, False


class LocalController:
    """An LC: the MGC's command to governor and AVR references by droop (paper Eq. 2), with the
    reactive-sharing trim updated from the LC's own sample of Q for that command."""

    def __init__(self, params: ControlParams, generator: str, command_timeout_s: float = float("inf"),
                 h_s: float = 1.0, envelope: Envelope | None = None):
        if generator not in params.generators:
            raise ValueError(f"generator {generator!r} is not one of {params.generators}")
        self.params, self.generator = params, generator
        self.i = params.generators.index(generator)
        self.command_timeout_s = command_timeout_s
        self.h_s = float(h_s)
        self.q_trim = 0.0
        self.references = (float(params.omega_ref0_pu[self.i]), float(params.v_ref0_pu[self.i]))
        self.last_command_time_s: float | None = None
        self.last_sample_index = -1
        self.fallback = False
        self.envelope = envelope
        self.clamps = {"p_des": 0, "q_des": 0, "omega_ref": 0, "v_ref": 0}  # commands clamped, by quantity
        self.last_clamped: list[str] = []  # what the last apply() clamped

    def set_period(self, h_s: float) -> None:
        if not h_s > 0:
            raise ValueError(f"h_s must be > 0, got {h_s!r}")
        self.h_s = float(h_s)

    def apply(self, cmd: Command, t_s: float, q_meas_pu: float | None = None) -> tuple[float, float]:
        """References (omega_ref, v_ref) in p.u. after command ``cmd`` takes effect at ``t_s``.
        ``q_meas_pu`` is this generator's Q (system base) in the sample the command was computed
        from; with it the sharing trim is updated (once per command)."""
        p, i = self.params, self.i
        env = self.envelope
        p_des, q_des = cmd.p_des_pu, cmd.q_des_pu
        clamped = []
        if env is not None:
            s = float(p.s_ratio[i])
            p_des, cp = _clamp(p_des, env.p_frac[0] * s, env.p_frac[1] * s)
            q_des, cq = _clamp(q_des, env.q_frac[0] * s, env.q_frac[1] * s)
            clamped += ["p_des"] * cp + ["q_des"] * cq
        if q_meas_pu is not None:
            self.q_trim += p.sharing_ki_per_s * self.h_s * (q_des - q_meas_pu) / p.s_ratio[i]
        dp_machine = (p_des - p.p_des0_pu[i]) / p.s_ratio[i]
        dq_machine = (q_des - p.q_des0_pu[i]) / p.s_ratio[i]
        omega_ref = p.omega_ref0_pu[i] + cmd.delta_f_pu + p.droop_f_pu[i] * dp_machine
        v_ref = p.v_ref0_pu[i] + cmd.delta_v_pu + p.droop_v_pu[i] * dq_machine + self.q_trim
        if env is not None:
            omega_ref, cw = _clamp(float(omega_ref), *env.omega_ref_pu)
            v_ref, cv = _clamp(float(v_ref), *env.v_ref_pu)
            clamped += ["omega_ref"] * cw + ["v_ref"] * cv
        for name in clamped:
            self.clamps[name] += 1
        self.last_clamped = clamped
        self.references = (float(omega_ref), float(v_ref))
        self.last_command_time_s = t_s
        self.last_sample_index = cmd.sample_index
        self.fallback = False
        return self.references

    def check_timeout(self, t_s: float) -> bool:
        """Fallback when commands stop: hold the last references (governor droop and AVR still act
        locally). Returns True when the LC is in fallback."""
        since = self.last_command_time_s if self.last_command_time_s is not None else 0.0
        if t_s - since > self.command_timeout_s:
            self.fallback = True
        return self.fallback


def references_from_commands(lcs: list[LocalController], cmds: list[Command], t_s: float,
                             q_meas_pu=None) -> np.ndarray:
    """Plant input vector u = [omega_ref of each generator, v_ref of each generator]."""
    qs = [None] * len(lcs) if q_meas_pu is None else list(q_meas_pu)
    refs = [lc.apply(c, t_s, q) for lc, c, q in zip(lcs, cmds, qs, strict=True)]
    return np.array([r[0] for r in refs] + [r[1] for r in refs])


def discrete_state_space(params: ControlParams, h_s: float):
    """(Ac, Bc, Cc, Dc) of MGC + LCs as a discrete LTI map from the sampled output deviations
    y = [f_pcc, v_pcc, P_1.., Q_1..] to input deviations u = [omega_ref.., v_ref..]:
    xi[k+1] = Ac xi[k] + Bc y[k],  u[k] = Cc xi[k] + Dc y[k], with xi = [MGC integrators, LC sharing
    trims] as they stand before sample k. Obtained by probing the code above (it is affine), so it
    is exact. The trims conserve sum_i s_i trim_i (their updates sum to zero): that direction is
    an eigenvalue of exactly 1 that nothing excites, so the trims are expressed in a basis of the
    invariant subspace sum_i s_i trim_i = 0 (n_gen - 1 states)."""
    ng = params.n_gen
    ny, nu, nxi = 2 + 2 * ng, 2 * ng, 2 + ng
    y_op = np.zeros(ny)  # any point will do: the map is affine

    def run(xi, dy):
        mgc = MicrogridController(params, h_s)
        mgc.state = xi[:2]
        lcs = [LocalController(params, g, h_s=h_s) for g in params.generators]
        for lc, trim in zip(lcs, xi[2:], strict=True):
            lc.q_trim = trim
        y = y_op + dy
        cmds = mgc.step(0, y[0], y[1], y[2:2 + ng], y[2 + ng:])
        u = references_from_commands(lcs, cmds, 0.0, q_meas_pu=y[2 + ng:])
        return np.concatenate([mgc.state, [lc.q_trim for lc in lcs]]), u

    xi0, u0 = run(np.zeros(nxi), np.zeros(ny))
    Ac, Cc = np.zeros((nxi, nxi)), np.zeros((nu, nxi))
    Bc, Dc = np.zeros((nxi, ny)), np.zeros((nu, ny))
    for j in range(nxi):
        e = np.zeros(nxi)
        e[j] = 1.0
        xi1, u1 = run(e, np.zeros(ny))
        Ac[:, j], Cc[:, j] = xi1 - xi0, u1 - u0
    for j in range(ny):
        e = np.zeros(ny)
        e[j] = 1.0
        xi1, u1 = run(np.zeros(nxi), e)
        Bc[:, j], Dc[:, j] = xi1 - xi0, u1 - u0
    # Basis of the trims' invariant subspace (orthonormal null space of s^T).
    null = np.linalg.svd(params.s_ratio[None, :])[2][1:].T
    T = np.zeros((nxi, nxi - 1))
    T[:2, :2] = np.eye(2)
    T[2:, 2:] = null
    Tp = T.T  # T has orthonormal columns
    return Tp @ Ac @ T, Tp @ Bc, Cc @ T, Dc
