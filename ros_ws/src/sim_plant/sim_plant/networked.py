"""Networked microgrids: M copies of a case joined by tie lines, with their power flow and a sparse linear model.

Each copy ("mg1" .. "mgM") is the case's microgrid (its buses, lines, loads and generators with AVR and
governor, its PCC frequency measurement); copy i's loads are the case's scaled by a factor s_i (s_1 = 1, the
others drawn uniformly from [1 − spread, 1 + spread] with a seed), so the copies' operating points differ. Tie
lines join the tie bus (default: the PCC) of neighbouring copies, as a ring (M ≥ 3) or a chain, with one series
impedance on that bus's voltage base.

Power flow (the steady state of the controllers), frequency 1 p.u.: with one MGC per microgrid the tie-line
schedule is a net export of +x, −x, +x, ... p.u. (``tie_export_pu`` = x, default 0.05 = 50 kW) from copies
1 .. M − 1 (copy M takes the rest and the tie losses), each copy's PCC voltage is 1 p.u. and its generators
share P and Q by rating within the copy (fractions p_i, q_i); with one MGC for all, the PCC of mg1 is at 1 p.u.
and all generators of all copies share P and Q by rating (the ties then carry the imbalances, which accumulate
along a long chain or ring: with the default ties and spread this has no solution beyond a few tens of copies).
The angle reference is the PCC of mg1. Newton's method on the bus power mismatches; the Jacobian is sparse
(complex step on structurally independent column groups, `scipy.optimize._numdiff.approx_derivative` with its
column grouping) and factorised by SuperLU (`scipy.sparse.linalg.splu`). M = 1 is the case's own power flow.

The linear model is kept in descriptor form, x' = Fx x + Fy y + Fu u, 0 = Gx x + Gy y, outputs Hx x + Hy y,
all scipy.sparse (per-copy blocks are the complex-step Jacobians of `sim_plant.model.PlantModel` at the copy's
operating point, exact to rounding; the ties add a constant block to Gy). Eliminating y gives the state matrix
A = Fx − Fy Gy⁻¹ Gx, which is dense when the copies are coupled through the network, so it is never formed for
large M: `analysis.matrix_free.DescriptorOperator` applies it with one sparse LU of Gy. As in
`sim_plant.linearize`, the system's one absolute-angle mode (all angles shifted together) is removed by
referring every angle to the centre of inertia (or to mg1's first generator, the coordinates of
`sim_plant.linearize`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .case import Case, load_case
from .errors import CaseError
from .model import NG_STATES, Operating, PlantModel
from .network import LoadSet, Topology, admittance_matrix, bus_z_base_ohm
from .powerflow import PowerFlowResult, solve_power_flow, topology_with

TOPOLOGIES = ("ring", "chain")
MGC_MODES = ("per_microgrid", "single")
DEFAULT_TIE_R_OHM = 3.5  # about 0.2 + 0.65j p.u. on 4.16 kV, 1 MVA: a weak tie (ten times the 650-632 feeder)
DEFAULT_TIE_X_OHM = 11.3


@dataclass(frozen=True)
class NetworkSpec:
    """What to build (all fields are plain values, so a spec pickles cheaply to a Dask worker)."""

    n_microgrids: int = 2
    topology: str = "ring"
    tie_r_ohm: float = DEFAULT_TIE_R_OHM
    tie_x_ohm: float = DEFAULT_TIE_X_OHM
    tie_bus: str | None = None  # default: the case's PCC bus
    load_spread: float = 0.1
    seed: int = 0
    case: str = "ieee13_microgrid"
    loads: tuple[str, ...] | None = None  # served switchable loads (None: the case's default)
    mgc: str = "per_microgrid"
    # one MGC per copy: copy i < M exports ±this (alternating sign), system base. 0.05: with 0.1 Newton does not
    # converge for 286 copies (it does up to 200; not understood yet); 0.05 converges at 300 copies in 17
    # iterations.
    tie_export_pu: float = 0.05

    def check(self) -> None:
        if not isinstance(self.n_microgrids, int) or self.n_microgrids < 1:
            raise CaseError("n_microgrids", f"must be an integer >= 1 (got {self.n_microgrids!r})")
        if self.topology not in TOPOLOGIES:
            raise CaseError("topology", f"must be one of {TOPOLOGIES} (got {self.topology!r})")
        if self.mgc not in MGC_MODES:
            raise CaseError("mgc", f"must be one of {MGC_MODES} (got {self.mgc!r})")
        for name in ("tie_r_ohm", "tie_x_ohm"):
            v = getattr(self, name)
            if not math.isfinite(v) or v < 0:
                raise CaseError(name, f"must be finite and >= 0 ohm (got {v!r})")
        if self.tie_r_ohm == 0 and self.tie_x_ohm == 0:
            raise CaseError("tie_r_ohm", "the tie impedance must not be zero (r = x = 0 ohm)")
        if not math.isfinite(self.tie_export_pu):
            raise CaseError("tie_export_pu", f"must be finite (got {self.tie_export_pu!r})")
        if not (0.0 <= self.load_spread < 1.0):
            raise CaseError("load_spread", f"must be in [0, 1) (got {self.load_spread!r})")

    def tie_pairs(self) -> list[tuple[int, int]]:
        M = self.n_microgrids
        if M == 1:
            return []
        pairs = [(i, i + 1) for i in range(M - 1)]
        if self.topology == "ring" and M >= 3:
            pairs.append((M - 1, 0))
        return pairs

    def load_scales(self) -> np.ndarray:
        rng = np.random.default_rng(self.seed)
        s = 1.0 + self.load_spread * rng.uniform(-1.0, 1.0, self.n_microgrids)
        s[0] = 1.0
        return s


def _scaled_case(case: Case, scale: float, suffix: str) -> Case:
    loads = tuple(replace(ld, p_kw=ld.p_kw * scale, q_kvar=ld.q_kvar * scale) for ld in case.loads)
    return replace(case, loads=loads, name=f"{case.name}_{suffix}")


@dataclass
class NetworkedPowerFlow:
    v: np.ndarray  # complex bus voltages, copy-major (copy i's buses at i*nb .. (i+1)*nb − 1)
    p_ratio: np.ndarray  # P_g / S_g per copy (all equal with one MGC)
    q_ratio: np.ndarray  # Q_g / S_g per copy (all equal with one MGC)
    tie_p_pu: np.ndarray  # active power sent over each tie (system base), in spec.tie_pairs() order
    iterations: int
    mismatch_pu: float


@dataclass
class DescriptorModel:
    """x' = Fx x + Fy y + Fu u, 0 = Gx x + Gy y, outputs y_out = Hx x + Hy y (reduced state coordinates)."""

    Fx: sp.csr_array
    Fy: sp.csr_array
    Fu: sp.csr_array
    Gx: sp.csr_array
    Gy: sp.csc_array
    Hx: sp.csr_array
    Hy: sp.csr_array
    state_names: list[str]
    input_names: list[str]
    output_names: list[str]
    low_rank: tuple[np.ndarray, np.ndarray] | None = None  # (U, W): A = Fx − Fy Gy⁻¹ Gx − U Wᵀ
    meta: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.Fx.shape[0]

    def dense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(A, B, C) dense, for small systems and checks only (A is n × n)."""
        lu = spla.splu(self.Gy)
        sx = lu.solve(self.Gx.toarray())
        A = self.Fx.toarray() - self.Fy @ sx
        if self.low_rank is not None:
            A -= self.low_rank[0] @ self.low_rank[1].T
        return A, self.Fu.toarray(), self.Hx.toarray() - self.Hy @ sx


class NetworkedMicrogrids:
    """M copies of a case joined by tie lines: the models, the power flow, the operating point and the
    sparse linear model (`descriptor()`)."""

    def __init__(self, spec: NetworkSpec, reference: str = "coi"):
        spec.check()
        if reference not in ("coi", "machine"):
            raise CaseError("reference", f"must be 'coi' or 'machine' (got {reference!r})")
        self.spec = spec
        self.reference = reference
        base = load_case(spec.case) if isinstance(spec.case, str) else spec.case
        self.base_case = base
        M = self.M = spec.n_microgrids
        idx = base.bus_index()
        tie_bus = spec.tie_bus if spec.tie_bus is not None else base.pcc_bus
        if tie_bus not in idx:
            raise CaseError("tie_bus", f"{tie_bus!r} is not a bus of {base.name} (buses: {', '.join(idx)})")
        self.tie_bus_local = idx[tie_bus]
        self.scales = spec.load_scales()
        self.cases = [_scaled_case(base, float(s), f"mg{i + 1}") for i, s in enumerate(self.scales)]
        topo = topology_with(base, None if spec.loads is None else list(spec.loads))
        self.topologies = [Topology(dict(topo.loads_on), dict(topo.lines_closed)) for _ in range(M)]
        self.models = [PlantModel(c, t) for c, t in zip(self.cases, self.topologies, strict=True)]
        m0 = self.models[0]
        self.nb, self.ng, self.nx1 = m0.nb, m0.ng, m0.nx
        self.pcc_local = m0.pcc
        self.ties = spec.tie_pairs()
        zb = bus_z_base_ohm(base)[self.tie_bus_local]
        self.y_tie_pu = complex(zb / complex(spec.tie_r_ohm, spec.tie_x_ohm))
        self.pf: NetworkedPowerFlow | None = None
        self.ops: list[Operating] | None = None

    # --- names ------------------------------------------------------------------------------------
    def full_state_names(self) -> list[str]:
        return [f"{s}_mg{i + 1}" for i, m in enumerate(self.models) for s in m.state_names]

    def input_names(self) -> list[str]:
        return [f"{s}_mg{i + 1}" for i, m in enumerate(self.models) for s in m.input_names]

    def output_names(self) -> list[str]:
        names = []
        for i, m in enumerate(self.models):
            names += [f"{s}_mg{i + 1}" for s in m.output_names]
        return names + [f"p_tie_mg{i + 1}" for i in range(self.M)]

    # --- network ----------------------------------------------------------------------------------
    def tie_admittance(self) -> sp.csr_array:
        """Complex admittance matrix of the ties alone (NB × NB, p.u.)."""
        NB = self.M * self.nb
        r, c, v = [], [], []
        for a, b in self.ties:
            i, j = a * self.nb + self.tie_bus_local, b * self.nb + self.tie_bus_local
            r += [i, j, i, j]
            c += [i, j, j, i]
            v += [self.y_tie_pu, self.y_tie_pu, -self.y_tie_pu, -self.y_tie_pu]
        return sp.csr_array((np.array(v, dtype=complex), (r, c)), shape=(NB, NB))

    def admittance(self) -> sp.csr_array:
        blocks = [sp.csr_array(admittance_matrix(c, t)) for c, t in zip(self.cases, self.topologies, strict=True)]
        return (sp.block_diag(blocks, format="csr") + self.tie_admittance()).tocsr()

    # --- power flow -------------------------------------------------------------------------------
    def solve_power_flow(self, tol: float = 1e-10, max_iter: int = 30) -> NetworkedPowerFlow:
        M, nb = self.M, self.nb
        NB = M * nb
        Y = self.admittance()
        G, B = Y.real.tocsr(), Y.imag.tocsr()
        loadsets = [LoadSet(c) for c in self.cases]
        lp = np.concatenate([ls.p_pu for ls in loadsets])
        lq = np.concatenate([ls.q_pu for ls in loadsets])
        lexp = np.concatenate([ls.exponent for ls in loadsets])
        lon = np.concatenate([ls.on_mask(t) for ls, t in zip(loadsets, self.topologies, strict=True)])
        lbus = np.concatenate([ls.bus + i * nb for i, ls in enumerate(loadsets)])
        v_low2 = self.base_case.load_low_voltage_pu ** 2
        inc = sp.csr_array((np.ones(lbus.size), (lbus, np.arange(lbus.size))), shape=(NB, lbus.size))
        s_gen = np.concatenate([m.s_ratio for m in self.models])
        gbus = np.concatenate([m.gen_bus + i * nb for i, m in enumerate(self.models)])
        gen_inc = sp.csr_array((np.ones(gbus.size), (gbus, np.arange(gbus.size))), shape=(NB, gbus.size))
        single = self.spec.mgc == "single"
        nq = 1 if single else M
        q_of_gen = np.zeros(gbus.size, dtype=int) if single else np.repeat(np.arange(M), self.ng)
        p_of_gen = q_of_gen  # one MGC: one P fraction for all; one per copy: each copy balances itself
        ties = np.array(self.ties, dtype=int).reshape(-1, 2)
        ta, tb = ties[:, 0] * nb + self.tie_bus_local, ties[:, 1] * nb + self.tie_bus_local
        yt = self.y_tie_pu
        n_export = 0 if single else M - 1
        schedule = self.spec.tie_export_pu * (-1.0) ** np.arange(n_export)
        pcc = np.arange(M) * nb + self.pcc_local
        v_rows = pcc[:1] if single else pcc
        ref = pcc[0]
        vi_free = np.array([i for i in range(NB) if i != ref])
        nz = 2 * NB - 1 + 2 * nq

        def unpack(z):
            vr = z[:NB]
            vi = np.zeros(NB, dtype=z.dtype)
            vi[vi_free] = z[NB:2 * NB - 1]
            return vr, vi, z[2 * NB - 1:2 * NB - 1 + nq], z[2 * NB - 1 + nq:]

        def exports(vr, vi):
            """Active power sent out of each copy over its ties (real arithmetic: complex-step safe)."""
            dr, di = vr[ta] - vr[tb], vi[ta] - vi[tb]
            ir, ii = yt.real * dr - yt.imag * di, yt.imag * dr + yt.real * di
            out = np.zeros(M, dtype=vr.dtype)
            np.add.at(out, ties[:, 0], vr[ta] * ir + vi[ta] * ii)
            np.add.at(out, ties[:, 1], -(vr[tb] * ir + vi[tb] * ii))
            return out

        def mismatch(z):
            vr, vi, p, q = unpack(z)
            ir, ii = G @ vr - B @ vi, B @ vr + G @ vi
            lvr, lvi = vr[lbus], vi[lbus]
            v2 = lvr**2 + lvi**2
            # the LoadSet law (constant impedance below v_low), written out for the concatenated loads
            low = np.real(v2) < v_low2
            fac = np.where(low, self.base_case.load_low_voltage_pu ** (lexp - 2.0) + 0.0 * v2,
                           np.where(low, 1.0, v2) ** (0.5 * lexp - 1.0))
            pl, ql = lp * lon * fac, lq * lon * fac
            lir, lii = pl * lvr + ql * lvi, pl * lvi - ql * lvr
            p_load = inc @ (lvr * lir + lvi * lii)
            q_load = inc @ (lvi * lir - lvr * lii)
            p_gen = gen_inc @ (s_gen * p[p_of_gen])
            q_gen = gen_inc @ (s_gen * q[q_of_gen])
            dv = vr[v_rows] ** 2 + vi[v_rows] ** 2 - 1.0
            return np.concatenate([p_gen - p_load - (vr * ir + vi * ii), q_gen - q_load - (vi * ir - vr * ii), dv,
                                   exports(vr, vi)[:n_export] - schedule])

        # sparsity of d mismatch / d z
        S = ((abs(Y) > 0).astype(float) + sp.eye_array(NB)).tocsr()
        S.data[:] = 1.0
        Svi = S[:, vi_free]
        pcol = sp.csr_array((np.ones(gbus.size), (gbus, p_of_gen)), shape=(NB, nq))
        qcol = sp.csr_array((np.ones(gbus.size), (gbus, q_of_gen)), shape=(NB, nq))
        nv = v_rows.size
        vr_rows = sp.csr_array((np.ones(nv), (np.arange(nv), v_rows)), shape=(nv, NB))
        vi_rows = vr_rows.tocsc()[:, vi_free].tocsr()
        er, ec = [], []
        for k, (a, b) in enumerate(ties):
            for copy in (a, b):
                if copy < n_export:
                    er += [copy, copy]
                    ec += [ta[k], tb[k]]
        e_rows = sp.csr_array((np.ones(len(er)), (er, ec)), shape=(n_export, NB))
        e_rows.sum_duplicates()
        e_rows.data[:] = 1.0
        e_vi = e_rows.tocsc()[:, vi_free].tocsr()
        zero = lambda r, c: sp.csr_array((r, c))  # noqa: E731
        pattern = sp.block_array([[S, Svi, pcol, zero(NB, nq)],
                                  [S, Svi, zero(NB, nq), qcol],
                                  [vr_rows, vi_rows, zero(nv, nq), zero(nv, nq)],
                                  [e_rows, e_vi, zero(n_export, nq), zero(n_export, nq)]], format="csr")
        from scipy.optimize._numdiff import approx_derivative, group_columns

        groups = group_columns(pattern)
        # start: each copy's own (isolated) power flow, all PCC angles at 0
        iso = [solve_power_flow(c, t) for c, t in zip(self.cases, self.topologies, strict=True)]
        v0 = np.concatenate([r.v for r in iso])
        q0 = np.array([r.q_ratio for r in iso])
        p0 = np.array([r.p_ratio for r in iso])
        z = np.concatenate([v0.real, v0.imag[vi_free], [p0.mean()] if single else p0, [q0.mean()] if single else q0])
        assert z.size == nz
        err, it = np.inf, 0
        while it < max_iter:
            F = mismatch(z)
            err = float(np.max(np.abs(F)))
            if err < tol:
                break
            it += 1
            J = approx_derivative(mismatch, z, method="cs", sparsity=(pattern, groups))
            step = spla.splu(sp.csc_array(J)).solve(F)
            # a safeguard, not a line search: the step is halved only while it makes the mismatch more than twice
            # as large (measured: undamped, 286 copies with a 0.1 p.u. export schedule diverged to 1e26; halving
            # every step that does not decrease the mismatch stalled 143 and 286 copies at 5e-4 p.u.)
            norm = float(np.linalg.norm(F))
            for _ in range(12):
                z_new = z - step
                if np.all(np.isfinite(z_new)) and np.linalg.norm(mismatch(z_new)) < 2.0 * norm:
                    break
                step = step / 2
            z = z_new
            if not np.all(np.isfinite(z)):
                break
        if not err < tol:
            raise CaseError("powerflow", f"networked power flow (M = {M}) did not converge (max mismatch {err:.3e} "
                            f"p.u. after {it} iterations)")
        vr, vi, p, q = unpack(z)
        v = vr + 1j * vi
        tie_p = np.array([(v[i] * np.conj(self.y_tie_pu * (v[i] - v[j]))).real
                          for i, j in ((a * nb + self.tie_bus_local, b * nb + self.tie_bus_local)
                                       for a, b in self.ties)])
        self.pf = NetworkedPowerFlow(v, np.repeat(p, M) if single else p.copy(),
                                     np.repeat(q, M) if single else q.copy(), tie_p, it, err)
        return self.pf

    # --- operating point --------------------------------------------------------------------------
    def initialise(self) -> list[Operating]:
        """Each copy's states and inputs at the networked power flow (`PlantModel.initialise` per copy)."""
        pf = self.pf if self.pf is not None else self.solve_power_flow()
        ops = []
        for i, (m, c, t) in enumerate(zip(self.models, self.cases, self.topologies, strict=True)):
            v = pf.v[i * self.nb:(i + 1) * self.nb]
            res = PowerFlowResult(c, t, v, m.s_ratio * pf.p_ratio[i], m.s_ratio * pf.q_ratio[i], float(pf.p_ratio[i]),
                                  float(pf.q_ratio[i]), pf.iterations, pf.mismatch_pu)
            ops.append(m.initialise(res))
        self.ops = ops
        return ops

    def stacked(self, ops: list[Operating] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ops = self.ops if ops is None else ops
        return (np.concatenate([o.x for o in ops]), np.concatenate([o.y for o in ops]),
                np.concatenate([o.u for o in ops]))

    def _tie_currents(self, y: np.ndarray) -> np.ndarray:
        """The ties' contribution to the current balance g (the same (vr, vi) layout as `PlantModel.g`)."""
        M, nb = self.M, self.nb
        ys = y.reshape((M, 2 * nb) + y.shape[1:])
        Yt = self.tie_admittance()
        # real arithmetic on (vr, vi), so that a complex-step derivative passes through
        G, B = Yt.real.tocsr(), Yt.imag.tocsr()
        vr, vi = ys[:, :nb].reshape((M * nb,) + y.shape[1:]), ys[:, nb:].reshape((M * nb,) + y.shape[1:])
        out = np.zeros_like(ys)
        out[:, :nb] = -(G @ vr - B @ vi).reshape((M, nb) + y.shape[1:])
        out[:, nb:] = -(B @ vr + G @ vi).reshape((M, nb) + y.shape[1:])
        return out.reshape(y.shape)

    def residual(self, x: np.ndarray, y: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(f, g) of the whole networked DAE at stacked (x, y, u), copy-major."""
        nx1, ny1, nu1 = self.nx1, 2 * self.nb, 2 * self.ng
        fs, gs = [], []
        for i, m in enumerate(self.models):
            f, g = m.fg(x[i * nx1:(i + 1) * nx1], y[i * ny1:(i + 1) * ny1], u[i * nu1:(i + 1) * nu1])
            fs.append(f)
            gs.append(g)
        return np.concatenate(fs), np.concatenate(gs) + self._tie_currents(y)

    def tie_power_rows(self) -> sp.csr_array:
        """d p_tie_i / d y (M × NY): the active power sent out of copy i over all its ties, linearised at the
        operating point (p = Re(V_a conj(y_t (V_a − V_b))) per tie end)."""
        pf = self.pf
        M, nb = self.M, self.nb
        r, c, v = [], [], []
        yt = self.y_tie_pu
        for a, b in self.ties:
            for src, dst in ((a, b), (b, a)):
                i, j = src * nb + self.tie_bus_local, dst * nb + self.tie_bus_local
                Va, Vb = pf.v[i], pf.v[j]
                cur = yt * (Va - Vb)
                # dP = Re(dVa conj(I) + Va conj(yt (dVa − dVb))), dV = dvr + j dvi
                for col_bus, sgn in ((i, 1.0), (j, -1.0)):
                    own = 1.0 if col_bus == i else 0.0
                    d_r = own * np.conj(cur) + sgn * Va * np.conj(yt)
                    d_i = own * 1j * np.conj(cur) + sgn * Va * np.conj(1j * yt)
                    ib, loc = divmod(col_bus, nb)
                    r += [src, src]
                    c += [ib * 2 * nb + loc, ib * 2 * nb + nb + loc]
                    v += [d_r.real, d_i.real]
        return sp.csr_array((v, (r, c)), shape=(M, M * 2 * nb))

    # --- the linear model -------------------------------------------------------------------------
    def jacobians(self) -> dict[str, sp.csr_array]:
        """Fx, Fy, Fu, Gx, Gy, Hx, Hy of the whole DAE (`residual`, and outputs then p_tie per copy) at the
        operating point, in the models' own states (absolute angles), sparse."""
        from .linearize import _jacobians

        ops = self.ops if self.ops is not None else self.initialise()
        blocks = [_jacobians(m, o) for m, o in zip(self.models, ops, strict=True)]
        bd = lambda k: sp.block_diag([sp.csr_array(b[k]) for b in blocks], format="csr")  # noqa: E731
        Fx, Fy, Fu, Gx, Gy, Hx, Hy = bd(0), bd(1), bd(2), bd(3), bd(4), bd(6), bd(7)
        # the ties: g += −Y_t V in (vr, vi) form, copy-major
        Yt = self.tie_admittance().tocoo()
        nb = self.nb
        r, c, v = [], [], []
        for i, j, y in zip(Yt.row, Yt.col, Yt.data, strict=True):
            (bi, li), (bj, lj) = divmod(int(i), nb), divmod(int(j), nb)
            ri, ii = bi * 2 * nb + li, bi * 2 * nb + nb + li
            cr, ci = bj * 2 * nb + lj, bj * 2 * nb + nb + lj
            r += [ri, ri, ii, ii]
            c += [cr, ci, cr, ci]
            v += [-y.real, y.imag, -y.imag, -y.real]
        Gy = (Gy + sp.csr_array((v, (r, c)), shape=Gy.shape)).tocsc()
        Hy = sp.vstack([Hy, self.tie_power_rows()], format="csr")
        Hx = sp.vstack([Hx, sp.csr_array((self.M, Hx.shape[1]))], format="csr")
        return {"Fx": Fx, "Fy": Fy, "Fu": Fu, "Gx": Gx, "Gy": Gy.tocsr(), "Hx": Hx, "Hy": Hy}

    def descriptor(self) -> DescriptorModel:
        """The sparse linear model about the operating point, the absolute-angle mode removed."""
        J = self.jacobians()
        Fx, Fy, Fu, Gx, Hx, Hy = J["Fx"], J["Fy"], J["Fu"], J["Gx"], J["Hx"], J["Hy"]
        Gy = J["Gy"].tocsc()
        # the absolute-angle mode: every delta + 1, every washout state −1/(omega_b Tf)
        nx = Fx.shape[0]
        shift = np.zeros(nx)
        inertia = np.zeros(nx)
        for i, m in enumerate(self.models):
            shift[i * self.nx1:(i + 1) * self.nx1] = m.angle_shift_direction()
            inertia[i * self.nx1 + m.gen_state_index("delta")] = 2.0 * m.H * m.s_ratio
        p = 0  # delta of mg1's first generator: its coordinate is the one dropped
        names = self.full_state_names()
        keep = np.array([k for k in range(nx) if k != p])
        if self.reference == "machine":
            c, ref = np.eye(1, nx, p).ravel(), names[p].removeprefix("delta_")
        else:
            c, ref = inertia, "coi"
        # z = (I − v cᵀ/(cᵀv)) x without its p-th entry (angles against the reference c·x/c·v), and
        # x = v s + Ti z with Ti = (I − e_p cᵀ/c_p)[:, keep]; since A v = 0 the z dynamics are
        # (I − v cᵀ/cᵀv)[keep] A Ti. With c = e_p this is sim_plant.linearize's transform; with c the
        # machines' inertias (centre of inertia, the default) the rank-one row term v cᵀA/(cᵀv) has entries
        # omega_b·c_j/Σc instead of omega_b, so the 1-norm of A (which sets the cost of expm_multiply) does not
        # grow with the number of machines. The rank-one term is kept as a factor pair, not multiplied out.
        cv = float(c @ shift)
        Ti = (sp.eye_array(nx, format="csr") - sp.csr_array(np.eye(nx, 1, -p)) @ sp.csr_array(c[None, :] / c[p]))
        Ti = Ti.tocsc()[:, keep].tocsr()
        for blk, what in ((Fy, "Fy"), (Fu, "Fu")):
            leak = float(np.max(np.abs((sp.csr_array(c[None, :]) @ blk).toarray()), initial=0.0))
            if leak > 1e-12 * max(1.0, float(np.max(np.abs(blk.data), initial=0.0))):
                raise RuntimeError(f"the angle reference row c has a non-zero product with {what} ({leak:.3g}): "
                                   "the rank-one reduction assumes the angle states depend on x only")
        row = (sp.csr_array(c[None, :]) @ Fx @ Ti).toarray().ravel() / cv
        state_names = [(f"{s}_rel_{ref}" if (s.startswith("delta_") or s.startswith("xf_pcc")) else s)
                       for k, s in enumerate(names) if k != p]
        zero_mode = float(np.max(np.abs(Fx @ shift - Fy @ spla.splu(Gy).solve(Gx @ shift)), initial=0.0))
        return DescriptorModel(
            Fx=(Fx[keep] @ Ti).tocsr(), Fy=Fy[keep].tocsr(), Fu=Fu[keep].tocsr(),
            Gx=(Gx @ Ti).tocsr(), Gy=Gy, Hx=(Hx @ Ti).tocsr(), Hy=Hy,
            state_names=state_names, input_names=self.input_names(), output_names=self.output_names(),
            low_rank=(shift[keep][:, None], row[:, None]),
            meta={"case": self.base_case.name, "n_microgrids": self.M, "topology": self.spec.topology,
                  "tie_ohm": [self.spec.tie_r_ohm, self.spec.tie_x_ohm], "mgc": self.spec.mgc,
                  "load_scales": self.scales.tolist(), "angle_reference": ref, "dropped_state": names[p],
                  "zero_mode_residual": zero_mode, "ties": self.ties,
                  "tie_p_pu": None if self.pf is None else self.pf.tie_p_pu.tolist()},
        )


def build_networked(spec: NetworkSpec, reference: str = "coi") -> tuple[NetworkedMicrogrids, DescriptorModel]:
    """The networked microgrids and their linear model; `reference`: angles against the centre of inertia
    ("coi") or against mg1's first machine ("machine", sim_plant.linearize's coordinates at M = 1)."""
    net = NetworkedMicrogrids(spec, reference)
    net.solve_power_flow()
    net.initialise()
    return net, net.descriptor()


def state_count(n_microgrids: int, case: str = "ieee13_microgrid") -> int:
    """n of the reduced model of M copies (NG_STATES per generator + 2 per copy, one angle removed)."""
    c = load_case(case)
    return n_microgrids * (len(c.generators) * NG_STATES + 2) - 1
