"""Networked microgrids as a networked control system (issue 13): the sparse plant of
`sim_plant.networked` with one exact MGC + LC controller per microgrid, for `MatrixFreeEvaluator`.

* Plant: the descriptor model (sparse Fx, Fy, Fu, Gx, Gy, Hx, Hy); A = Fx − Fy Gy⁻¹ Gx and the measurement
  C = Hx − Hy Gy⁻¹ Gx are applied as `DescriptorOperator`s sharing one LU of Gy, never formed.
* Controller: copy i's MGC + LCs are `controllers.control_law.discrete_state_space` of that copy's parameters
  (the per-copy parameters agree: the copies differ only in their loads), stacked block-diagonally
  (scipy.sparse), on copy i's measurements [f_pcc, v_pcc, P_G.., Q_G..].
* Tie-line bias. With M > 1 frequency is common to all copies, so M PI integrators on it have an
  (M − 1)-dimensional set of equilibria (any split of the load between the copies): the closed loop would
  have M − 1 eigenvalues of exactly 1 at every (h, τ). Multi-area practice removes them with the area control
  error ACE_i = ΔP_tie,i + β_i Δf: here MGC i measures f_pcc,i + ΔP_tie,i / β_i instead of f_pcc,i (ΔP_tie,i the
  active power sent out of copy i over its ties, system base; β_i = Σ_g S_g/(S_base R_g), the copy's governor
  frequency response, times TIE_BIAS_FACTOR = 10 by default: see there), so the equilibrium is unique: the
  schedule is the power flow's tie flows.
  `tie_bias_pu=0` turns it off (and shows the neutral modes). M = 1 has no ties: the built-in loop exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from controllers.control_law import control_params_from_case, discrete_state_space
from controllers.networked_loop import TIE_BIAS_FACTOR
from sim_plant.networked import DescriptorModel, NetworkedMicrogrids, NetworkSpec, build_networked

from .matrix_free import DescriptorOperator, MatrixFreeEvaluator

# Below this many states the dense evaluator is used: on these plants it was faster at every size where both
# were measured (bench/large.py, (0.43 s, 0.31 s), with the shift-and-invert exponential: n = 1014 dense 1.4 s
# against 9-28 s matrix-free, n = 1994 4.6 s against 22 s; with the Taylor one 53 s and 134 s), since ARPACK
# needs ~900-1,400 applications of the map on the clustered spectrum of M similar copies, each ~24 sparse
# solves. Above it the dense path is not tried (n² memory, n³ time).
LARGE_DENSE_BELOW = 2100


@dataclass
class LargeNcs:
    net: NetworkedMicrogrids
    model: DescriptorModel
    A: DescriptorOperator
    B: sp.csr_array
    C: DescriptorOperator
    tie_bias_pu: np.ndarray  # β_i per copy (p.u. power per p.u. frequency); 0: no tie-line bias
    name: str

    def controller(self, h_s: float):
        """(Ac, Bc, Cc, Dc) of all copies' MGC + LCs at h (block diagonal, sparse)."""
        return _stacked_controller(self._params, self.net.M, h_s)

    def evaluator(self, dense_below: int = LARGE_DENSE_BELOW, **kw) -> MatrixFreeEvaluator:
        """ARPACK defaults for these plants: k = 6 in a Krylov space of 160 at tol 1e-10. The M copies put
        clusters of nearly equal eigenvalues at the top of the spectrum; measured at M = 29 (n = 1014),
        (0.2 s, 0.1 s): ncv 30, tol 0 (the matrix_free default) 1734 applications; ncv 80, tol 1e-10: 950,
        ρ within 1.2e-14 of the dense value (residual 2.4e-14); k = 1 (ncv 60) 448 but ρ off by 5.7e-9.
        ARPACK on the dense lifted matrix (same seeded start) at (0.43, 0.31), (0.2, 0.1), (0.1, 0.15) s:
        ncv 80: 1162, 1310, 2179 applications; ncv 160: 770, 772, 1836; ncv 240: 5677, 923, 1400; k = 12 with
        ncv 160: 878, 886, 1609; all within 1.2e-13 of the dense ρ."""
        kw.setdefault("ncv", 160)
        # the shift-and-invert exponential without its refinement step: measured at n = 1014, (0.43, 0.31) and
        # (0.1, 0.15) s: ρ within 4.4e-15 and 4.9e-13 of the dense value, residual certificates 3.7e-10 and
        # 3.2e-10 (1e-14 with it), 9.2 s and 12.5 s per evaluation against 14 s with it
        kw.setdefault("expm_refine", False)
        kw.setdefault("tol", 1e-10)
        return MatrixFreeEvaluator(self.A, self.B, self.C, controller=self.controller, dense_below=dense_below,
                                   name=self.name, **kw)


# β = this × the copy's governor response Σ S_g/(S_base R_g). With the response itself (factor 1) the MGCs'
# fast PI (seconds, not the minutes of utility AGC) acting on the tie-flow term destabilises the tie flows:
# measured on 3 copies (ring, default ties) ρ(0.2 s, 0.1 s) = 1.0175 and ρ(0.43 s, 0.31 s) = 1.2502, while the
# isolated microgrid has 0.98559 and 0.96929. With factor 10 ρ equals the isolated values to 10 digits there.
# (the constant lives in controllers.networked_loop, shared with the simulators)

_CTRL_CACHE: dict = {}


def _stacked_controller(params, M: int, h_s: float):
    key = (id(params), M, float(h_s))
    hit = _CTRL_CACHE.get(key)
    if hit is None:
        eye = sp.eye_array(M, format="csr")
        hit = tuple(sp.kron(eye, sp.csr_array(X), format="csr") for X in discrete_state_space(params, h_s))
        if len(_CTRL_CACHE) > 32:
            _CTRL_CACHE.clear()
        _CTRL_CACHE[key] = hit
    return hit


def measurement_selector(net: NetworkedMicrogrids, tie_bias_pu: np.ndarray) -> sp.csr_array:
    """S with controller measurement = S · (descriptor outputs): copy i's own outputs, f_pcc,i + p_tie,i/β_i."""
    M, ng = net.M, net.ng
    per = 2 + 2 * ng
    r, c, v = list(range(M * per)), list(range(M * per)), [1.0] * (M * per)
    for i in range(M):
        if M > 1 and tie_bias_pu[i] > 0:
            r.append(i * per)  # f_pcc of copy i
            c.append(M * per + i)  # p_tie of copy i
            v.append(1.0 / tie_bias_pu[i])
    return sp.csr_array((v, (r, c)), shape=(M * per, M * per + M))


def networked_ncs(spec: NetworkSpec, tie_bias_pu: float | None = None, reference: str = "coi") -> LargeNcs:
    """The networked microgrids of `spec` with their controllers (see the module docstring)."""
    net, model = build_networked(spec, reference)
    if spec.mgc != "per_microgrid":
        raise ValueError(f"mgc={spec.mgc!r}: only one MGC per microgrid ('per_microgrid') is implemented in the "
                         "NCS model")
    params = []
    for m, op in zip(net.models, net.ops, strict=True):
        y0 = np.asarray(m.outputs(op.x, op.y), float)
        params.append(control_params_from_case(m.case, op.u, y0))
    # the linear controller depends only on ratings, droops and gains: the same in every copy
    p0 = params[0]
    if tie_bias_pu is None:
        beta = np.full(net.M, TIE_BIAS_FACTOR * float(np.sum(p0.s_ratio / p0.droop_f_pu)))
    else:
        if not np.isfinite(tie_bias_pu) or tie_bias_pu < 0:
            raise ValueError(f"tie_bias_pu must be finite and >= 0 (got {tie_bias_pu!r})")
        beta = np.full(net.M, float(tie_bias_pu))
    A = DescriptorOperator(model.Fx, model.Fy, model.Gx, model.Gy, low_rank=model.low_rank)
    S = measurement_selector(net, beta)
    C = DescriptorOperator(S @ model.Hx, S @ model.Hy, model.Gx, lu=A.lu)
    name = f"{net.M} x {net.base_case.name} ({spec.topology}, n = {model.n})"
    out = LargeNcs(net, model, A, model.Fu.tocsr(), C, beta, name)
    out._params = p0
    return out
