"""The nonlinear networked-microgrid plant and its time-domain simulator with sparse linear algebra.

`NetworkedPlantModel` is the DAE of `sim_plant.networked.NetworkedMicrogrids` (M copies of a case joined by
tie lines) with the interface `sim_plant.simulate.Simulator` integrates: x' = f(x, y, u), 0 = g(x, y).

* Layout. x: copy-major (copy i's `PlantModel` states at i·nx1 .. (i+1)·nx1 − 1); y: the real parts of all
  bus voltages of all copies (copy-major), then all imaginary parts, so that y[:nb], y[nb:] are Vr, Vi as in
  `PlantModel` (the simulator's voltage checks and network events rely on it); u: copy-major, each copy's
  [omega_ref.., v_ref..]. Outputs: each copy's [f_pcc, v_pcc, P_G.., Q_G..], then p_tie of every copy (the
  active power sent out of it over its ties, system base) — the names of `NetworkedMicrogrids`.
* Equations: every copy's own `PlantModel.fg` on its slice, plus the tie currents −Y_tie V in the current
  balance of the tie buses. One reference frame for all copies (the simulator moves it with the
  inertia-weighted mean speed of all machines); every copy's PCC angle is unwrapped around mg1's (the tie
  angles are far below 90°), its frequency block referred to its own initial PCC angle.
* Events: "mg<i>/<event of the case>" (e.g. "mg2/restore_671") changes copy i's network.

`NetworkedSimulator` is `Simulator` (the same implicit trapezoidal rule, chord Newton, step control,
limiter handling) with the Jacobian assembled sparse — each copy's block by complex step on that copy's
variables alone (exact to rounding, like the dense path), the ties a constant block — and the Newton matrix
factorised by SuperLU (`scipy.sparse.linalg.splu`). No dense (nx + ny)² matrix is formed.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import CaseError
from .jacobian import complex_step_jacobian
from .model import Operating
from .networked import NetworkedMicrogrids
from .simulate import Simulator


class NetworkedPlantModel:
    """The nonlinear DAE of networked microgrids (see the module docstring for the layout)."""

    def __init__(self, net: NetworkedMicrogrids):
        if net.ops is None:
            net.initialise()
        self.net = net
        self.models = net.models
        M = self.M = net.M
        m0 = self.models[0]
        self.nb1, self.ng1, self.nx1, self.nu1 = m0.nb, m0.ng, m0.nx, m0.nu
        self.nb, self.ng, self.nx, self.nu = M * m0.nb, M * m0.ng, M * m0.nx, M * m0.nu
        self.ny = 2 * self.nb
        self.case = net.base_case
        self.omega_b = m0.omega_b
        nb1, NB = self.nb1, self.nb
        self.x_sl = [slice(i * self.nx1, (i + 1) * self.nx1) for i in range(M)]
        self.u_sl = [slice(i * self.nu1, (i + 1) * self.nu1) for i in range(M)]
        self.y_idx = [np.concatenate([i * nb1 + np.arange(nb1), NB + i * nb1 + np.arange(nb1)]) for i in range(M)]
        cat = lambda name: np.concatenate([getattr(m, name) for m in self.models])  # noqa: E731
        self.H, self.s_ratio, self.vr_min, self.vr_max = cat("H"), cat("s_ratio"), cat("vr_min"), cat("vr_max")
        self.R = cat("R")
        off = lambda name: np.concatenate([m.gen_state_index(name) + i * self.nx1  # noqa: E731
                                           for i, m in enumerate(self.models)])
        self.s_omega = self.i_omega = off("omega")
        self.s_delta, self.s_vr = off("delta"), off("vr")
        self.gen_bus = np.concatenate([m.gen_bus + i * nb1 for i, m in enumerate(self.models)])
        self.df_dframe_angle = cat("df_dframe_angle")
        Yt = net.tie_admittance()
        self._Gt, self._Bt = Yt.real.tocsr(), Yt.imag.tocsr()
        # d(tie currents)/dy, in the (vr, vi) layout: a constant block of the Jacobian's g rows
        self.tie_jacobian = sp.block_array([[-self._Gt, self._Bt], [-self._Bt, -self._Gt]], format="csr")
        ties = np.array(net.ties, dtype=int).reshape(-1, 2)
        self._ta, self._tb = ties[:, 0] * nb1 + net.tie_bus_local, ties[:, 1] * nb1 + net.tie_bus_local
        self._tie_from, self._tie_to = ties[:, 0], ties[:, 1]
        self._vr_held = None
        self.theta_ref = m0.theta_ref
        self.frame_speed, self.frame_angle = m0.frame_speed, m0.frame_angle

    # --- state shared by the copies (one frame, one unwrapping reference) -------------------------
    @property
    def theta_ref(self) -> float:
        return self._theta_ref

    @theta_ref.setter
    def theta_ref(self, value: float) -> None:
        self._theta_ref = value
        for m in self.models:
            m.theta_ref = value

    @property
    def frame_speed(self) -> float:
        return self._frame_speed

    @frame_speed.setter
    def frame_speed(self, value: float) -> None:
        self._frame_speed = value
        for m in self.models:
            m.frame_speed = value

    @property
    def frame_angle(self) -> float:
        return self._frame_angle

    @frame_angle.setter
    def frame_angle(self, value: float) -> None:
        self._frame_angle = value
        for m in self.models:
            m.frame_angle = value

    @property
    def vr_held(self) -> np.ndarray | None:
        return self._vr_held

    @vr_held.setter
    def vr_held(self, held: np.ndarray | None) -> None:
        self._vr_held = held
        ng1 = self.ng1
        for i, m in enumerate(self.models):
            m.vr_held = None if held is None else held[i * ng1:(i + 1) * ng1]

    # --- names ------------------------------------------------------------------------------------
    @property
    def state_names(self) -> list[str]:
        return self.net.full_state_names()

    @property
    def input_names(self) -> list[str]:
        return self.net.input_names()

    @property
    def output_names(self) -> list[str]:
        return self.net.output_names()

    @property
    def node_names(self) -> list[str]:
        return [f"{b}_mg{i + 1}" for i, m in enumerate(self.models) for b in m.node_names]

    @property
    def algebraic_names(self) -> list[str]:
        return [f"vr_{b}" for b in self.node_names] + [f"vi_{b}" for b in self.node_names]

    @property
    def events(self) -> list[str]:
        return [f"mg{i + 1}/{e}" for i in range(self.M) for e in self.case.events]

    # --- equations --------------------------------------------------------------------------------
    def operating_point(self) -> Operating:
        x, y_cm, u = self.net.stacked()
        y = np.empty_like(y_cm)
        ny1 = 2 * self.nb1
        for i, idx in enumerate(self.y_idx):
            y[idx] = y_cm[i * ny1:(i + 1) * ny1]
        return Operating(x, y, u)

    def fg(self, x, y, u):
        fs = []
        g = np.empty(y.shape, dtype=np.result_type(x, y))
        for m, xs, us, yi in zip(self.models, self.x_sl, self.u_sl, self.y_idx, strict=True):
            f_i, g_i = m.fg(x[xs], y[yi], u[us])
            fs.append(f_i)
            g[yi] = g_i
        NB = self.nb
        vr, vi = y[:NB], y[NB:]
        g[:NB] -= self._Gt @ vr - self._Bt @ vi
        g[NB:] -= self._Bt @ vr + self._Gt @ vi
        return np.concatenate(fs), g

    def f(self, x, y, u):
        return self.fg(x, y, u)[0]

    def g(self, x, y):
        return self.fg(x, y, np.ones(self.nu))[1]

    def pcc_angle(self, y):
        """mg1's PCC angle in the frame (the unwrapping reference of every copy)."""
        return self.models[0].pcc_angle(y[self.y_idx[0]])

    def tie_powers(self, y) -> np.ndarray:
        """Active power sent out of each copy over its ties (system base), (M,) or (M, K)."""
        NB, yt = self.nb, self.net.y_tie_pu
        ta, tb = self._ta, self._tb
        vra, via, vrb, vib = y[ta], y[NB + ta], y[tb], y[NB + tb]
        dr, di = vra - vrb, via - vib
        ir, ii = yt.real * dr - yt.imag * di, yt.imag * dr + yt.real * di
        out = np.zeros((self.M,) + y.shape[1:], dtype=y.dtype)
        np.add.at(out, self._tie_from, vra * ir + via * ii)
        np.add.at(out, self._tie_to, -(vrb * ir + vib * ii))
        return out

    def outputs(self, x, y):
        parts = [m.outputs(x[xs], y[yi]) for m, xs, yi in zip(self.models, self.x_sl, self.y_idx, strict=True)]
        return np.concatenate(parts + [self.tie_powers(y)])

    def terminal_voltages(self, y) -> np.ndarray:
        return np.hypot(y[self.gen_bus], y[self.nb + self.gen_bus])

    # --- events -----------------------------------------------------------------------------------
    def apply_event(self, name: str) -> None:
        copy, sep, event = name.partition("/")
        i = int(copy[2:]) - 1 if sep and copy.startswith("mg") and copy[2:].isdigit() else -1
        if not 0 <= i < self.M or event not in self.case.events:
            raise CaseError("event", f"unknown event {name!r} of the networked plant (known: 'mg<i>/<event>', i in "
                            f"1..{self.M}, events: {', '.join(self.case.events)})")
        self.models[i].apply_event(event)

    def deenergised_nodes(self) -> np.ndarray:
        """Nodes with no path to any machine through the copies' networks and the ties."""
        from scipy.sparse.csgraph import connected_components

        nb1 = self.nb1
        blocks = [sp.csr_array((np.abs(m._W[:nb1, :nb1]) + np.abs(m._W[:nb1, nb1:2 * nb1])) > 0)
                  for m in self.models]
        adj = (sp.block_diag(blocks, format="csr") + (abs(self._Gt) + abs(self._Bt) > 0)).astype(bool)
        _, label = connected_components(adj, directed=False)
        live = np.isin(label, label[self.gen_bus])
        return np.flatnonzero(~live)

    # --- sparse Jacobians -------------------------------------------------------------------------
    def jacobian(self, x, y, u) -> sp.csr_array:
        """d(f, g)/d(x, y) (sparse): each copy's block by complex step on its own variables, plus the ties."""
        nx1 = self.nx1
        data, rows, cols = [], [], []
        for m, xs, us, yi in zip(self.models, self.x_sl, self.u_sl, self.y_idx, strict=True):
            ui = u[us]
            J = complex_step_jacobian(lambda zz, m=m, ui=ui: np.concatenate(m.fg(zz[:nx1], zz[nx1:], ui)),
                                      np.concatenate([x[xs], y[yi]]))
            g_idx = np.concatenate([np.arange(xs.start, xs.stop), self.nx + yi])
            r, c = np.nonzero(J)
            data.append(J[r, c])
            rows.append(g_idx[r])
            cols.append(g_idx[c])
        n = self.nx + self.ny
        tj = self.tie_jacobian.tocoo()
        data.append(tj.data)
        rows.append(self.nx + tj.row)
        cols.append(self.nx + tj.col)
        return sp.csr_array((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


class _SparseJacobian:
    __slots__ = ("J", "Jx")

    def __init__(self, J: sp.csr_array, nx: int):
        self.J, self.Jx = J, J[:nx]


class NetworkedSimulator(Simulator):
    """`Simulator` on a `NetworkedPlantModel`, with sparse Jacobians and SuperLU (see the module docstring)."""

    def __init__(self, model: NetworkedPlantModel, dt_s: float = 0.02, dt_min_s: float = 1e-4, tol: float = 1e-9,
                 op: Operating | None = None):
        nx, ny = model.nx, model.ny
        self._row_scale_ones = np.ones(nx + ny)
        self._eye_x = sp.diags_array(np.concatenate([np.ones(nx), np.zeros(ny)]), format="csr")
        super().__init__(model, dt_s, dt_min_s, tol, model.operating_point() if op is None else op)

    def _network_newton_step(self, x, y, r):
        m = self.model
        J = m.jacobian(x, y, np.ones(m.nu))  # g does not depend on u
        Jyy = J[m.nx:, m.nx:]
        return spla.splu(sp.csc_array(Jyy)).solve(r)

    def _jacobian(self, z0, u):
        m = self.model
        return _SparseJacobian(m.jacobian(z0[:m.nx], z0[m.nx:], u), m.nx)

    def _factor(self, jac, hh):
        J = jac.J.copy()
        scale = self._row_scale_ones.copy()
        scale[:self.model.nx] = -hh
        J.data *= np.repeat(scale, np.diff(J.indptr))
        return spla.splu(sp.csc_array(J + self._eye_x))

    def _solve(self, lu, r):
        return lu.solve(r)

    def _f_along(self, jac, dz):
        return jac.Jx @ dz


def build_networked_plant(spec) -> tuple[NetworkedMicrogrids, NetworkedPlantModel, Operating]:
    """The networked microgrids of a `NetworkSpec` at their operating point, as a simulator plant."""
    net = NetworkedMicrogrids(spec)
    net.solve_power_flow()
    net.initialise()
    model = NetworkedPlantModel(net)
    return net, model, model.operating_point()
