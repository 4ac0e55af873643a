"""Nonlinear time-domain simulation of the plant DAE with held inputs and discrete events.

Implicit trapezoidal rule on the full DAE (as PSAT and ANDES do): A-stable, so fast exciter
time constants do not force small steps. Chord Newton iterations keep the complex-step Jacobian
of (f, g) and refresh it only when convergence slows or after events; the Newton matrix of each
step size is built from it and factorised. A step that still fails is halved down to
``dt_min_s`` and then reported as divergence, naming the time and the variable, instead of
returning NaN.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg.lapack import dgetrf, dgetrs

from .errors import SimulationDiverged
from .jacobian import complex_step_jacobian
from .model import Operating, PlantModel

# Physical plausibility bounds: beyond them the run is declared diverged.
OMEGA_DEV_MAX_PU = 0.3
V_MAX_PU = 3.0
# A Newton matrix is reused for steps within this relative size of its own (the next short step
# after an input change has a new size every time; 1 % costs fewer iterations than it saves).
H_REUSE = 0.01
# Chord Newton: a step is accepted without evaluating its last residual once the measured
# contraction per iteration times the residual is below RATE_SAFETY * tol; the Jacobian is
# refreshed when the contraction is worse than RATE_REFRESH (tuned on the restoration scenario).
RATE_SAFETY = 0.5
RATE_REFRESH = 0.01


@dataclass
class PlantState:
    """Everything needed to continue a run: time, states, network solution and the frame."""

    t_s: float
    x: np.ndarray
    y: np.ndarray
    theta_ref: float
    frame_angle: float = 0.0
    frame_speed: float = 1.0

    def copy(self) -> PlantState:
        return PlantState(self.t_s, self.x.copy(), self.y.copy(), self.theta_ref, self.frame_angle,
                          self.frame_speed)


@dataclass
class SolverStats:
    steps: int = 0
    newton_iterations: int = 0
    jacobians: int = 0
    step_halvings: int = 0
    events: int = 0


@dataclass
class Trace:
    """Samples recorded at every internal step: time, outputs (model.output_names) and states."""

    t_s: list[float] = field(default_factory=list)
    outputs: list[np.ndarray] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    inputs: list[np.ndarray] = field(default_factory=list)


class Simulator:
    """Advance a :class:`PlantModel` over intervals with inputs held constant."""

    def __init__(self, model: PlantModel, dt_s: float = 0.02, dt_min_s: float = 1e-4, tol: float = 1e-9,
                 op: Operating | None = None):
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        self.model = model
        self.dt_s, self.dt_min_s, self.tol = dt_s, dt_min_s, tol
        op = model.initialise() if op is None else op
        self.u0 = op.u.copy()
        self.state = PlantState(0.0, op.x.copy(), op.y.copy(), model.theta_ref, model.frame_angle,
                                model.frame_speed)
        self.stats = SolverStats()
        self._speed_weights = (model.H * model.s_ratio / np.dot(model.H, model.s_ratio)).tolist()
        self._jac = None   # (d(f, g)/dz, limiter status it was taken with)
        self._rate = None  # contraction per iteration of the chord Newton method with it
        self._lu: dict[float, tuple] = {}  # step size -> LU factors of its Newton matrix
        self._lu_last = None  # (step size, LU) used last
        self._diag_x = (np.arange(model.nx), np.arange(model.nx))
        self._vr_lo, self._vr_hi = float(np.max(model.vr_min)), float(np.min(model.vr_max))
        self._no_held = np.zeros(model.ng, dtype=bool)
        self._f0 = None    # (u, f) at the last accepted point
        self.solve_network()

    # --- public API -----------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self.state.t_s

    def apply_event(self, name: str) -> None:
        """Apply a named case event at the current time; states are continuous, the network jumps."""
        self.model.apply_event(name)
        dead = self.model.deenergised_nodes()
        if dead.size:
            self.state.y[dead] = 0.0
            self.state.y[self.model.nb + dead] = 0.0
        self.stats.events += 1
        self._jac = None
        self._lu.clear()
        self._lu_last = None
        self._f0 = None
        self.solve_network()

    def advance(self, u: np.ndarray, t_end_s: float, trace: Trace | None = None,
                on_step: Callable[[PlantState], None] | None = None) -> PlantState:
        """Integrate from the current time to ``t_end_s`` with inputs ``u`` held; returns the state."""
        u = np.asarray(u, dtype=float)
        if u.shape != (self.model.nu,):
            raise ValueError(f"u has shape {u.shape}, expected ({self.model.nu},) = {self.model.input_names}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"u contains non-finite values: {u}")
        span = t_end_s - self.state.t_s
        if span < -1e-12:
            raise ValueError(f"t_end_s = {t_end_s} is before the current time {self.state.t_s}")
        if span <= 1e-12:
            return self.state
        n = max(1, math.ceil(span / self.dt_s - 1e-9))
        rows: list = []
        try:
            for i in range(n):
                # Land exactly on t_end_s: the last step ends there by construction.
                t_next = t_end_s if i == n - 1 else self.state.t_s + span / n
                self._step_to(t_next, u)
                if trace is not None:
                    rows.append((self.state.t_s, self.state.x.copy(), self.state.y))
                if on_step is not None:
                    on_step(self.state)
        finally:
            if rows:  # outputs of all steps in one batched call (also for a run that diverged)
                out = self.model.outputs(np.stack([r[1] for r in rows], 1), np.stack([r[2] for r in rows], 1))
                out = out.T.copy()
                u_rec = u.copy()
                for k, (t, x, _) in enumerate(rows):
                    trace.t_s.append(t)
                    trace.outputs.append(out[k])
                    trace.states.append(x)
                    trace.inputs.append(u_rec)
        return self.state

    def outputs(self) -> np.ndarray:
        return self.model.outputs(self.state.x, self.state.y)

    # --- internals ------------------------------------------------------------------------------
    def solve_network(self) -> None:
        """Solve g(x, y) = 0 for y at the current x (after events or at start)."""
        m, s = self.model, self.state
        m.theta_ref, m.frame_angle, m.frame_speed = s.theta_ref, s.frame_angle, s.frame_speed
        y = s.y.copy()
        for _ in range(30):
            r = m.g(s.x, y)
            if np.max(np.abs(r)) < 1e-10:
                break
            y = y - self._network_newton_step(s.x, y, r)
            if not np.all(np.isfinite(y)):
                break
        else:
            r = m.g(s.x, y)
        if not np.max(np.abs(r)) < 1e-8:
            self._diverged(s.t_s, y, np.abs(r), "failed to solve the network")
        s.y = y

    # --- linear algebra (dense LAPACK here; sim_plant.networked_sim overrides these with sparse LU) -------
    def _network_newton_step(self, x: np.ndarray, y: np.ndarray, r: np.ndarray) -> np.ndarray:
        m = self.model
        gy = complex_step_jacobian(lambda yy: m.g(x if yy.ndim == 1 else np.repeat(x[:, None], yy.shape[1], 1), yy),
                                   y)
        return np.linalg.solve(gy, r)

    def _jacobian(self, z0: np.ndarray, u: np.ndarray):
        """d(f, g)/d(x, y) at z0."""
        m, nx = self.model, self.model.nx
        return complex_step_jacobian(lambda zz: np.concatenate(m.fg(zz[:nx], zz[nx:], u)), z0)

    def _factor(self, jac, hh: float):
        """LU factors of the Newton matrix [I - hh Jx; Jy-rows] of the trapezoidal step."""
        M = jac.copy()
        M[:self.model.nx] *= -hh
        M[self._diag_x] += 1.0
        return dgetrf(M, overwrite_a=True)[:2]  # LAPACK: no wrapper overhead

    def _solve(self, lu, r: np.ndarray) -> np.ndarray:
        # LAPACK directly: scipy's lu_solve wrapper costs more than the solve at this size
        return dgetrs(lu[0], lu[1], r)[0]

    def _f_along(self, jac, dz: np.ndarray) -> np.ndarray:
        """df = d f/dz · dz (the x rows of the Jacobian)."""
        return jac[:self.model.nx] @ dz

    def _step_to(self, t_next: float, u: np.ndarray) -> None:
        h = t_next - self.state.t_s
        done = 0.0
        while done < h - 1e-15:
            sub = h - done
            while not self._try_step(sub, u):
                sub *= 0.5
                self.stats.step_halvings += 1
                if sub < self.dt_min_s:
                    s = self.state
                    self._diverged(s.t_s, s.x, np.abs(self.model.f(s.x, s.y, u)),
                                   f"Newton iterations did not converge even with step {sub:.2e} s")
            done += sub
        self.state.t_s = t_next

    def _try_step(self, h: float, u: np.ndarray) -> bool:
        m, s = self.model, self.state
        nx = m.nx
        m.theta_ref = s.theta_ref
        # Move the frame with the machines (inertia-weighted mean speed), held over the step.
        speed = sum(w * o for w, o in zip(self._speed_weights, s.x[m.s_omega].tolist(), strict=True))
        m.frame_speed, m.frame_angle = speed, s.frame_angle
        key = u.tobytes()
        if self._f0 is not None and self._f0[0] == key:
            f0 = self._f0[1].copy()
            f0[m.s_delta] += m.omega_b * (self._f0[2] - speed)  # same point, new frame speed
        else:
            m.vr_held = None
            f0 = m.f(s.x, s.y, u)
        # Limiter status at the start of the step, held over it (re-decided at the next step).
        vr = s.x[m.s_vr]
        if self._vr_inside(vr):
            held = self._no_held
        else:
            fvr = f0[m.s_vr]
            held = ((vr >= m.vr_max) & (fvr >= 0)) | ((vr <= m.vr_min) & (fvr <= 0))
            if held.any():
                f0[m.s_vr] = np.where(held, 0.0, fvr)
        m.vr_held = held
        held_key = held.tobytes()
        phi_next = s.frame_angle + m.omega_b * (speed - 1.0) * h
        m.frame_angle = phi_next
        hh = 0.5 * h
        base = s.x + hh * f0  # trapezoidal rule: x1 - h/2 f1 - (x0 + h/2 f0) = 0

        def res(z):
            f, g = m.fg(z[:nx], z[nx:], u)
            return np.concatenate((z[:nx] - hh * f - (base if z.ndim == 1 else base[:, None]), g)), f

        z0 = np.concatenate((s.x, s.y))
        # The residual at the start point is known without evaluating it: (-h f0 - h/2 df/dphi
        # dphi, g = 0), the frame angle phi moving over the step. The chord step from there (a
        # linearly implicit predictor) is exact for the linear blocks, input jumps included.
        rhs = np.zeros(z0.size)
        rhs[:nx] = h * f0 + (hh * (phi_next - s.frame_angle)) * m.df_dframe_angle
        for attempt in range(2):
            # Chord Newton: the Jacobian of (f, g) is kept until convergence slows (or events), and
            # the Newton matrix of a step size is built from it and factorised (cheap next to a
            # Jacobian); input changes at random instants make every short step a new size.
            if attempt == 1 or self._jac is None or self._jac[1] != held_key:
                self._jac = (self._jacobian(z0, u), held_key)
                self._lu.clear()
                self._lu_last = None
                self._rate = None
                self.stats.jacobians += 1
            # The steps of an interval differ in size only by rounding: try the last one first.
            last = self._lu_last
            lu = last[1] if last is not None and abs(last[0] - h) <= 1e-9 * h else None
            if lu is None:
                lu = self._lu.get(h)
            if lu is None:
                near = [k for k in self._lu if abs(k - h) <= H_REUSE * h]
                if near:
                    lu = self._lu[min(near, key=lambda k: abs(k - h))]
                    self._lu_last = (h, lu)
            if lu is None:
                if len(self._lu) > 16:
                    self._lu.clear()
                lu = self._lu[h] = self._factor(self._jac[0], hh)
                self._lu_last = (h, lu)
            zz = z0 + self._solve(lu, rhs)
            rate = self._rate if attempt == 0 else None
            r_last = None
            for it in range(10):
                r, f = res(zz)
                r_max = float(np.abs(r).max())
                if r_max < self.tol:
                    return self._converged(zz, f, h, key, speed, phi_next, it)
                if not math.isfinite(r_max):
                    break
                if r_last is not None:
                    rate = r_max / r_last if rate is None or it == 1 else max(rate, r_max / r_last)
                    self._rate = rate
                r_last = r_max
                dz = self._solve(lu, r)
                zz -= dz
                self.stats.newton_iterations += 1
                if rate is not None and rate < 0.1 and rate * r_max < RATE_SAFETY * self.tol:
                    # The chord iteration contracts by ``rate`` per step: the residual after this
                    # correction is below the tolerance (the rate test of DASSL-type solvers), so
                    # accept without evaluating it, with f moved along the Jacobian.
                    return self._converged(zz, f - self._f_along(self._jac[0], dz), h, key, speed, phi_next, it)
        self._rate = None
        return False

    def _converged(self, zz, f, h, key, speed, phi_next, it) -> bool:
        s = self.state
        if it > 3 or (self._rate is not None and self._rate > RATE_REFRESH):
            self._jac = None  # slow convergence: the Jacobian is stale
        self._f0 = (key, f, speed)
        s.frame_angle, s.frame_speed = phi_next, speed
        self._accept(zz, h)
        return True

    def _accept(self, z: np.ndarray, h: float) -> None:
        m, s = self.model, self.state
        nb = m.nb
        x, y = z[: m.nx], z[m.nx:]
        # A regulator that crossed its limit during the step stops at the limit.
        vr = x[m.s_vr]
        if not self._vr_inside(vr) and ((vr >= m.vr_max).any() or (vr <= m.vr_min).any()):
            x[m.s_vr] = np.clip(vr, m.vr_min, m.vr_max)
            self._f0 = None  # the limiter status may change: re-evaluate f at the next step
        m.vr_held = None
        s.x, s.y = x, y
        s.theta_ref = float(m.pcc_angle(y))
        m.theta_ref = s.theta_ref
        self.stats.steps += 1
        omega = x[m.s_omega]
        w = omega.tolist()  # 3 values: Python's min/max cost less than numpy reductions
        if max(w) - 1.0 > OMEGA_DEV_MAX_PU or 1.0 - min(w) > OMEGA_DEV_MAX_PU:
            bad = np.flatnonzero(np.abs(omega - 1.0) > OMEGA_DEV_MAX_PU)
            self._diverged(s.t_s + h, x, np.abs(x), "left the plausible range", index=m.i_omega[bad[0]])
        if 2.0 * (y * y).max() > V_MAX_PU * V_MAX_PU:  # |V|^2 <= 2 max(Vr^2, Vi^2): exact test only then
            vm = np.hypot(y[:nb], y[nb:])
            bad = np.flatnonzero(vm > V_MAX_PU)
            if bad.size:
                raise SimulationDiverged(s.t_s + h, f"|V_{m.node_names[bad[0]]}|", float(vm[bad[0]]),
                                         "left the plausible range")

    def _vr_inside(self, vr: np.ndarray) -> bool:
        """Every AVR regulator strictly inside its limits (cheaper than the comparisons per limit)."""
        v = vr.tolist()
        return self._vr_lo < min(v) and max(v) < self._vr_hi

    def _diverged(self, t: float, values: np.ndarray, score: np.ndarray, reason: str,
                  index: int | None = None) -> None:
        m = self.model
        names = m.state_names if values.size == m.nx else m.algebraic_names
        if index is None:
            bad = np.flatnonzero(~np.isfinite(values))
            index = int(bad[0]) if bad.size else int(np.argmax(score))
        raise SimulationDiverged(t, names[index], float(values[index]), reason)
