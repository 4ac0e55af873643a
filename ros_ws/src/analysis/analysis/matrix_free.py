"""Matrix-free spectral radius of the lifted networked-control map, for large sparse plants (issue 13, item 2).

`MatrixFreeEvaluator` computes the same ρ(h, τ) as `analysis.ncs.NcsEvaluator` (the lifted transition
matrix of docs/ncs.md, "Exact transition matrix": state z_k = [x_k; ξ_k; u_{k−1}; …; u_{k−d}],
τ = (d−1)·h + τ′ with 0 < τ′ ≤ h, τ′ = 0 only for τ = 0) without forming any dense n × n matrix:

* one application of the map integrates ẋ = Ax + Bu over [kh, (k+1)h), on which the held input is u_old
  on [0, τ′) (u_{k−1} for d = 1, u_{k−d} otherwise) and u_new on [τ′, h) (u_k, resp. u_{k−d+1}):
  x_{k+1} = e^{Ah}x_k + G_old u_old + G_new u_new. By default (`expm="shift-invert"`) e^{Ah}x is the
  shift-and-invert Krylov action of `ShiftInvertExpm` (one sparse LU per h) and the thin n × m terms
  G_new = Γ(h − τ′), G_old = Γ(h) − Γ(h − τ′) are computed once per (h, τ) by the Al-Mohy–Higham truncated
  Taylor action of `scipy.sparse.linalg.expm_multiply` on the augmented [[A, B], [0, 0]] (Van Loan).
  `expm="taylor"` instead integrates both pieces by that Taylor action in every application (its step
  parameters depend only on t, so they are computed once per (h, τ): scipy's internals when present, the
  public `expm_multiply` otherwise);
* the controller part (u_k = Kx x_k + Kxi ξ_k, ξ_{k+1} = Ac ξ_k + BcC x_k, the input memory shifted by
  one) costs O((m + q)·n);
* ARPACK (`scipy.sparse.linalg.eigs`, which="LM") on that `LinearOperator` finds the dominant
  eigenvalues; every ρ comes with the residual ‖Φv − λv‖/‖v‖ of its eigenvector as a certificate (the map
  applied by the Taylor method there, so the certificate also covers the shift-and-invert approximation).

Below `dense_below` states (default 200) it delegates to `NcsEvaluator`: for small n a dense modal form
or expm of an (n + m)-square matrix and a LAPACK eigenvalue problem cost well under a millisecond, while
each ARPACK run needs tens of operator applications, each of them tens of sparse products plus Python
overhead, so the dense path is faster there. `dense_below=0` forces the matrix-free path.

Depends on numpy and scipy only.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg

from .ncs import NcsEvaluator, split_delay, transition_matrix_dynamic

try:  # the step selection of expm_multiply, to do it once per (h, τ) instead of once per application
    from scipy.sparse.linalg._expm_multiply import (
        LazyOperatorNormInfo,
        _expm_multiply_simple_core,
        _fragment_3_1,
    )
except ImportError:  # pragma: no cover - other scipy versions: the public function (slower, same result)
    LazyOperatorNormInfo = _expm_multiply_simple_core = _fragment_3_1 = None

__all__ = ["MatrixFreeEvaluator", "RhoDetails", "DENSE_BELOW"]

DENSE_BELOW = 200  # states; below this the dense NcsEvaluator is faster (see the module docstring)


@dataclass
class RhoDetails:
    """ρ at one (h, τ) with its certificate."""

    rho: float  # dominant eigenvalue modulus
    eigenvalue: complex  # the dominant eigenvalue (of a conjugate pair the one with Im ≥ 0)
    vector: np.ndarray  # its eigenvector in the lifted state [x; ξ; u_{k−1}; …; u_{k−d}] (complex, unit norm)
    residual: float  # ‖Φv − λv‖ / ‖v‖, Φ the lifted map (a backward-error certificate)
    n_applications: int  # applications of the lifted map (ARPACK's plus one for the residual)
    method: str  # "matrix-free" or "dense"
    size: int  # dimension n + q + d·m of the lifted state


# ----------------------------------------------------------------------------------------------
# input checking: ValueError naming the matrix and its shape
# ----------------------------------------------------------------------------------------------


def _finite(name: str, M) -> None:
    data = M.data if scipy.sparse.issparse(M) else M
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{name} (shape {M.shape}) has non-finite entries")


def _matrix(name: str, M, shape: tuple[int | None, int | None] = (None, None), sparse_ok: bool = False):
    """A 2-D float matrix (a CSR array when `sparse_ok` and M is sparse; dense otherwise)."""
    if scipy.sparse.issparse(M):
        M = scipy.sparse.csr_array(M, dtype=float) if sparse_ok else M.toarray().astype(float)
    else:
        try:
            M = np.asarray(M, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be a numeric matrix") from exc
    if M.ndim != 2:
        raise ValueError(f"{name} must be a 2-D matrix (got shape {M.shape})")
    for axis, want in enumerate(shape):
        if want is not None and M.shape[axis] != want:
            raise ValueError(f"{name} has shape {M.shape}, expected {tuple('*' if w is None else w for w in shape)}")
    _finite(name, M)
    return M


def _h_tau(h_s, tau_s) -> tuple[float, float]:
    h, tau = float(h_s), float(tau_s)
    if not math.isfinite(h) or h <= 0.0:
        raise ValueError(f"reporting period h must be finite and > 0 s (got {h_s!r})")
    if not math.isfinite(tau) or tau < 0.0:
        raise ValueError(f"delay tau must be finite and >= 0 s (got {tau_s!r})")
    return h, tau


# ----------------------------------------------------------------------------------------------
# the action of e^{Mt} with the step parameters cached per t
# ----------------------------------------------------------------------------------------------


class _ExpmAction:
    """v ↦ e^{Mt} v for a fixed sparse M (the augmented [[A, B], [0, 0]]) and several fixed t."""

    def __init__(self, M: scipy.sparse.csr_array | None = None, *, A_op=None, B=None):
        if M is not None:
            self.M = M
            self.N = M.shape[0]
            self.trace = float(M.diagonal().sum())
            self.mu = self.trace / self.N
            # the same shift by the mean eigenvalue (trace/N) that expm_multiply does
            self.Ms = (M - self.mu * scipy.sparse.eye_array(self.N, format="csr")).tocsr()
            self.norm1 = float(abs(self.Ms).sum(axis=0).max()) if self.Ms.nnz else 0.0
        else:  # A given as an operator: the augmented generator as an operator, exact trace and 1-norm
            self.M = None
            self.N = A_op.shape[0] + B.shape[1]
            self.trace, self.norm1 = _operator_diag_and_norm(A_op, B)
            self.mu = self.trace / self.N
            self.Ms = _AugmentedOperator(A_op, B, self.mu)
        self._params: dict[float, tuple[int, int]] = {}

    def _steps(self, t: float) -> tuple[int, int]:
        hit = self._params.get(t)
        if hit is None:
            if t * self.norm1 == 0.0:
                hit = (0, 1)
            else:
                info = LazyOperatorNormInfo(t * self.Ms, A_1_norm=t * self.norm1, ell=2)
                hit = _fragment_3_1(info, 1, 2.0**-53, ell=2)
            if len(self._params) > 64:
                self._params.clear()
            self._params[t] = hit
        return hit

    def __call__(self, v: np.ndarray, t: float) -> np.ndarray:
        if t == 0.0:
            return v
        if _fragment_3_1 is None:  # scipy without the internals (tested by monkeypatching)
            if self.M is None:
                op = _AugmentedOperator(self.Ms.A, self.Ms.B, 0.0) * t
                return scipy.sparse.linalg.expm_multiply(op, v, traceA=self.trace * t)
            return scipy.sparse.linalg.expm_multiply(self.M * t, v, traceA=self.trace * t)
        m_star, s = self._steps(t)
        return _expm_multiply_simple_core(self.Ms, v, t, self.mu, m_star, s, 2.0**-53)


# ----------------------------------------------------------------------------------------------
# a state matrix given in descriptor form (large networked plants)
# ----------------------------------------------------------------------------------------------


class DescriptorOperator(scipy.sparse.linalg.LinearOperator):
    """v ↦ (Fx − Fy Gy⁻¹ Gx − U Wᵀ) v for sparse Fx, Fy, Gx, Gy, with one SuperLU factorisation of Gy.

    The Kron reduction of a DAE x' = Fx x + Fy y, 0 = Gx x + Gy y. When the algebraic part couples
    everything (a meshed network) the reduced matrix is dense, while its factors are sparse: this applies
    it (and its transpose, by a transposed solve, which expm_multiply's norm estimates need) without
    forming it. Also the output map Hx − Hy Gy⁻¹ Gx: pass Hx, Hy as Fx, Fy and `lu=` the same factor.
    `low_rank=(U, W)` (n × k each, k small) subtracts U Wᵀ: a rank-k change of coordinates (such as the
    removal of an absolute-angle mode) that would fill a sparse Fx if it were multiplied out."""

    def __init__(self, Fx, Fy, Gx, Gy=None, *, lu=None, low_rank=None):
        self.Fx = scipy.sparse.csr_array(Fx, dtype=float)
        self.Fy = scipy.sparse.csr_array(Fy, dtype=float)
        self.Gx = scipy.sparse.csr_array(Gx, dtype=float)
        self.Gy = None if Gy is None else scipy.sparse.csc_array(Gy, dtype=float)
        if lu is None:
            if Gy is None:
                raise ValueError("give Gy or its factorisation lu")
            Gy = scipy.sparse.csc_array(Gy, dtype=float)
            if Gy.shape[0] != Gy.shape[1] or Gy.shape[0] != self.Gx.shape[0]:
                raise ValueError(f"Gy has shape {Gy.shape}, expected ({self.Gx.shape[0]}, {self.Gx.shape[0]})")
            lu = scipy.sparse.linalg.splu(Gy)
        self.lu = lu
        nr, nc = self.Fx.shape
        if self.Fy.shape != (nr, self.Gx.shape[0]) or self.Gx.shape[1] != nc:
            raise ValueError(f"descriptor blocks do not fit: Fx {self.Fx.shape}, Fy {self.Fy.shape}, "
                             f"Gx {self.Gx.shape}")
        super().__init__(dtype=np.dtype(float), shape=(nr, nc))
        self._diag = self._norm1 = None
        self.U = self.W = None
        if low_rank is not None:
            U, W = (np.asarray(X.toarray() if scipy.sparse.issparse(X) else X, dtype=float) for X in low_rank)
            U, W = U.reshape(nr, -1), W.reshape(nc, -1)
            if U.shape[1] != W.shape[1]:
                raise ValueError(f"low_rank: U {U.shape} and W {W.shape} must have the same number of columns")
            self.U, self.W = U, W

    def _lr(self, V, adjoint: bool = False):
        if self.U is None:
            return 0.0
        return self.W @ (self.U.T @ V) if adjoint else self.U @ (self.W.T @ V)

    def _solve(self, b, trans="N"):
        if np.iscomplexobj(b):  # SuperLU holds a real factor
            return self.lu.solve(np.ascontiguousarray(b.real), trans) + 1j * self.lu.solve(
                np.ascontiguousarray(b.imag), trans)
        return self.lu.solve(np.ascontiguousarray(b), trans)

    def _matvec(self, v):
        v = np.asarray(v).reshape(-1)
        return self.Fx @ v - self.Fy @ self._solve(self.Gx @ v) - self._lr(v)

    def _matmat(self, V):
        return self.Fx @ V - self.Fy @ self._solve(self.Gx @ V) - self._lr(V)

    def _rmatvec(self, v):
        v = np.asarray(v).reshape(-1)
        return self.Fx.T @ v - self.Gx.T @ self._solve(self.Fy.T @ v, "T") - self._lr(v, True)

    def _rmatmat(self, V):
        return self.Fx.T @ V - self.Gx.T @ self._solve(self.Fy.T @ V, "T") - self._lr(V, True)

    def _adjoint(self):
        return _Adjoint(self)

    def columns(self, chunk: int = 256):
        """(j0, dense block of columns j0 .. j0 + chunk − 1) over all columns: O(n·chunk) memory."""
        n = self.shape[1]
        for j0 in range(0, n, chunk):
            j1 = min(n, j0 + chunk)
            E = scipy.sparse.csr_array((np.ones(j1 - j0), (np.arange(j0, j1), np.arange(j1 - j0))), shape=(n, j1 - j0))
            block = (self.Fx @ E).toarray() - self.Fy @ self._solve((self.Gx @ E).toarray())
            if self.U is not None:
                block -= self.U @ self.W[j0:j1].T
            yield j0, block

    def _stats(self) -> None:
        """Exact diagonal and column 1-norms, column block by column block (square operators)."""
        n = self.shape[0]
        diag, colsum = np.empty(n), np.empty(n)
        for j0, block in self.columns():
            j1 = j0 + block.shape[1]
            diag[j0:j1] = block[np.arange(j0, j1), np.arange(j1 - j0)]
            colsum[j0:j1] = np.abs(block).sum(axis=0)
        self._diag, self._colsum = diag, colsum

    def diagonal(self) -> np.ndarray:
        if self._diag is None:
            self._stats()
        return self._diag

    def column_abs_sums(self) -> np.ndarray:
        if self._diag is None:
            self._stats()
        return self._colsum

    def toarray(self) -> np.ndarray:
        """The dense matrix (small systems and checks only)."""
        out = np.empty(self.shape)
        for j0, block in self.columns():
            out[:, j0:j0 + block.shape[1]] = block
        return out


class _Adjoint(scipy.sparse.linalg.LinearOperator):
    def __init__(self, op):
        self.op = op
        super().__init__(dtype=op.dtype, shape=(op.shape[1], op.shape[0]))

    def _matvec(self, v):
        return self.op._rmatvec(v)

    def _matmat(self, V):
        return self.op._rmatmat(V)

    def _rmatvec(self, v):
        return self.op._matvec(v)

    def _rmatmat(self, V):
        return self.op._matmat(V)

    def _adjoint(self):
        return self.op


class _AugmentedOperator(scipy.sparse.linalg.LinearOperator):
    """[[A, B], [0, 0]] − μI for an operator A (the Van Loan generator, shifted as expm_multiply shifts it)."""

    def __init__(self, A, B, mu: float):
        self.A, self.B, self.mu = A, B, float(mu)
        self.n, self.m = A.shape[0], B.shape[1]
        N = self.n + self.m
        super().__init__(dtype=np.dtype(float), shape=(N, N))

    def _matmat(self, V):
        n = self.n
        out = -self.mu * np.asarray(V, dtype=np.result_type(V, float))
        out[:n] += self.A @ V[:n] + self.B @ V[n:]
        return out

    def _matvec(self, v):
        return self._matmat(np.asarray(v).reshape(-1, 1)).reshape(-1)

    def _rmatmat(self, V):
        n = self.n
        out = -self.mu * np.asarray(V, dtype=np.result_type(V, float))
        out[:n] += self.A.T @ V[:n]
        out[n:] += self.B.T @ V[:n]
        return out

    def _rmatvec(self, v):
        return self._rmatmat(np.asarray(v).reshape(-1, 1)).reshape(-1)

    def _adjoint(self):
        return _Adjoint(self)


def _operator_diag_and_norm(A, B) -> tuple[float, float]:
    """trace(A) and the exact 1-norm of [[A, B], [0, 0]] − (trace/N)·I for an operator A (DescriptorOperator:
    its exact diagonal and column sums; another LinearOperator: from its columns, n applications)."""
    n, m = A.shape[0], B.shape[1]
    N = n + m
    if isinstance(A, DescriptorOperator):
        diag = A.diagonal()
        trace = float(diag.sum())
        mu = trace / N
        col = A.column_abs_sums() - np.abs(diag) + np.abs(diag - mu)
    else:
        cols = np.column_stack([A @ e for e in np.eye(n)])
        diag = np.diag(cols).copy()
        trace = float(diag.sum())
        mu = trace / N
        col = np.abs(cols).sum(axis=0) - np.abs(diag) + np.abs(diag - mu)
    Bcol = np.asarray(abs(B).sum(axis=0)).ravel() + abs(mu)
    return trace, float(max(col.max(initial=0.0), Bcol.max(initial=0.0)))


# ----------------------------------------------------------------------------------------------
# the action of e^{Mt} by shift-and-invert (rational) Krylov: one sparse LU per h
# ----------------------------------------------------------------------------------------------


class ShiftInvertExpm:
    """v ↦ e^{Mt} v, M = [[A, B], [0, 0]] (the Van Loan generator), for 0 ≤ t ≤ t_max, by the shift-and-invert
    Krylov method of van den Eshof & Hochbruck (2006, SIAM J. Sci. Comput. 27, 1438): Arnoldi on
    (I − γM)⁻¹ gives V_k, H_k, and e^{Mt} v ≈ ‖v‖ V_k exp((t/γ)(I − H_k⁻¹)) e₁. Its convergence depends on γ
    and t/γ, not on ‖M‖, so a stiff A (‖A‖₁ ≈ 1,200 on the networked microgrids, where the Taylor method of
    expm_multiply needs ~150 products per piece) costs ~15-30 Arnoldi steps (each a refined solve: 2 solves).
    scipy has no rational Krylov exponential (expm_multiply is polynomial), hence this hand-written one.

    (I − γM)⁻¹ [a; b] = [(I − γA)⁻¹ (a + γ B b); b], and (I − γA) is factored once:
    * A a `DescriptorOperator` (A = Fx − Fy Gy⁻¹ Gx − U Wᵀ): one SuperLU of [[I − γFx, −γFy], [Gx, Gy]] (sparse,
      the Kron reduction never formed) and the rank-k term by Sherman–Morrison–Woodbury;
    * A a sparse matrix: one SuperLU of I − γA.

    Stopping rule: the 2-norm difference of two successive approximations below `tol` times the norm of the
    latest one (the a-posteriori estimate of the paper's §4: the Krylov error decreases geometrically, so the
    last change bounds it up to a factor close to one); `max_dim` without it raises RuntimeError, caught by the
    caller, which then uses the Taylor method for that vector. `n_solves` counts the sparse solves.
    refine=False skips the refinement step (half the solves): on the networked microgrids (n = 1014) e^{Ah}x
    is then off by ~6e-11 relative, ρ by ≤ 5e-13 from the dense value and the certificate (Taylor) 3-4e-10.
    The evaluator uses it at t = t_max only. With γ fixed, a t well below t_max can need more steps, not fewer:
    on the stiff test matrix of test_matrix_free (‖A‖₁ = 1e4, t_max = 0.5; tol 1e-13, checks every step) 50
    steps at t = 0.5 and 0.2, 75 at 0.05 and more than 80 at 0.013. With the defaults (tol 1e-12, checks every
    second step): 42 and 46 steps at t = 0.5 and 0.2, errors 2.7e-13 and 3.1e-13 against scipy.linalg.expm;
    networked microgrids n = 1014, t_max = 0.43 s: 24 steps at t = 0.43 s, 22 at 0.2 and 0.05 s, errors
    ≤ 2e-14 (with refinement).
    """

    def __init__(self, A, B=None, t_max: float = 1.0, *, gamma: float | None = None, tol: float = 1e-12,
                 max_dim: int = 80, refine: bool = True):
        if B is None:  # e^{At} alone
            B = np.zeros((A.shape[0], 0))
        self.n, self.m = A.shape[0], B.shape[1]
        self.t_max = float(t_max)
        # γ = t_max/20: measured on the networked microgrids (n = 1014, t = t_max = 0.43 s, tol 1e-13, checks
        # every step): 42 Arnoldi steps at γ = t/5, 30 at t/10, 24 at t/20 without refinement; with it 30, 24
        # (t/10, t/20)
        self.gamma = float(gamma) if gamma is not None else self.t_max / 20.0
        self.tol, self.max_dim = float(tol), int(max_dim)
        self.B = B.toarray() if scipy.sparse.issparse(B) else np.asarray(B, dtype=float)
        self.A = A
        self.refine = bool(refine)
        self.n_solves = 0
        g = self.gamma
        if isinstance(A, DescriptorOperator):
            ny = A.Gx.shape[0]
            n = self.n
            if A.Gy is None:  # SuperLU keeps no matrix: the operator must have been built from Gy
                raise ValueError("ShiftInvertExpm needs the DescriptorOperator's Gy (built with Gy=, not lu=)")
            K = scipy.sparse.block_array([[scipy.sparse.eye_array(n) - g * A.Fx, -g * A.Fy], [A.Gx, A.Gy]],
                                         format="csc")
            self._lu = scipy.sparse.linalg.splu(K)
            self._ny = ny
            self._solve0 = self._solve_descriptor
            if A.U is not None:
                SU = self._solve_descriptor(A.U)
                self._U, self._W, self._SU = A.U, A.W, SU
                self._cap = np.linalg.inv(np.eye(A.U.shape[1]) / g + A.W.T @ SU)
            else:
                self._U = None
        else:
            S = (scipy.sparse.eye_array(self.n) - g * scipy.sparse.csc_array(A)).tocsc()
            self._lu = scipy.sparse.linalg.splu(S)
            self._solve0 = lambda r: self._lu.solve(np.ascontiguousarray(r))
            self._U = None

    def _solve_descriptor(self, r):
        r = np.asarray(r, dtype=float)
        rhs = np.zeros((self.n + self._ny,) + r.shape[1:])
        rhs[: self.n] = r
        return self._lu.solve(rhs)[: self.n]

    def _solve(self, r: np.ndarray) -> np.ndarray:
        w = self._solve0(r)
        if self._U is not None:
            w = w - self._SU @ (self._cap @ (self._W.T @ w))
        return w

    def _shift_invert(self, z: np.ndarray) -> np.ndarray:
        """(I − γM)⁻¹ z on [x; u], with one step of iterative refinement on I − γA."""
        n = self.n
        self.n_solves += 2 if self.refine else 1
        out = np.empty_like(z)
        out[n:] = z[n:]
        r = z[:n] + self.gamma * (self.B @ z[n:])
        w = self._solve(r)
        if not self.refine:
            out[:n] = w
            return out
        # The factor of the descriptor matrix is backward stable for that (badly scaled: condition ~5e7 on the
        # networked microgrids) matrix, not for I − γA: alone it left errors of 3e-12 per solve and 6e-11 in
        # e^{Mt}v (n = 1014). One refinement step with the residual from A's own matvec brings it to 1.4e-15.
        w += self._solve(r - (w - self.gamma * (self.A @ w)))
        out[:n] = w
        return out

    def __call__(self, v: np.ndarray, t: float) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        if t == 0.0:
            return v.copy()
        if t < 0 or t > self.t_max * (1 + 1e-12):
            raise ValueError(f"t = {t!r} outside [0, {self.t_max!r}] of this factorisation")
        beta = float(np.linalg.norm(v))
        if beta == 0.0:
            return np.zeros_like(v)
        kmax = self.max_dim
        V = np.empty((kmax + 1, v.size))
        H = np.zeros((kmax + 1, kmax))
        V[0] = v / beta
        prev = None
        ratio = t / self.gamma
        for j in range(kmax):
            w = self._shift_invert(V[j])
            # classical Gram-Schmidt twice (CGS2): two BLAS calls instead of j inner products
            c = V[: j + 1] @ w
            w -= c @ V[: j + 1]
            c2 = V[: j + 1] @ w
            w -= c2 @ V[: j + 1]
            H[: j + 1, j] = c + c2
            hn = float(np.linalg.norm(w))
            H[j + 1, j] = hn
            k = j + 1
            breakdown = hn <= 1e-14 * float(np.abs(H[: k, j]).sum())
            # the check every second step from k = 4: the small expm and inverse cost about one sparse solve
            if (k >= 4 and k % 2 == 0) or breakdown:
                Hk = H[:k, :k]
                c = scipy.linalg.expm(ratio * (np.eye(k) - np.linalg.inv(Hk)))[:, 0]
                # V has orthonormal rows, so the change of the approximation is the change of its coefficients
                done = breakdown or (prev is not None and np.linalg.norm(c[: prev.size] - prev) ** 2
                                     + np.linalg.norm(c[prev.size:]) ** 2 <= (self.tol * np.linalg.norm(c)) ** 2)
                if done:
                    return beta * (c @ V[:k])
                prev = c
            V[k] = w / hn
        raise RuntimeError(f"shift-and-invert Krylov exponential did not converge in {kmax} steps")


# ----------------------------------------------------------------------------------------------
# the evaluator
# ----------------------------------------------------------------------------------------------


def _pick(ev: np.ndarray) -> int:
    """Index of the eigenvalue of largest modulus; of a conjugate pair the one with Im ≥ 0."""
    mod = np.abs(ev)
    cand = np.flatnonzero(mod >= mod.max() * (1.0 - 1e-12))
    return int(cand[np.argmax(ev[cand].imag)])


class MatrixFreeEvaluator:
    """Spectral radius of the lifted NCS map for a sparse plant, by ARPACK on the operator.

    Parameters
    ----------
    A : plant matrix (n × n), scipy.sparse or dense; kept sparse (never densified on the matrix-free path).
    B : input matrix (n × m); stored dense (m is small).
    C : measurement y_k = C x(kh) (p × n), sparse or dense; default the identity (kept implicit).
    K : static feedback u_k = −K y_k (m × p). Give either K or `controller`.
    controller : (Ac, Bc, Cc, Dc) of ξ_{k+1} = Ac ξ_k + Bc y_k, u_k = Cc ξ_k + Dc y_k, or a callable
        h_s ↦ (Ac, Bc, Cc, Dc), as for `NcsEvaluator`.
    dense_below : below this many states (n) delegate to `NcsEvaluator` (faster for small dense problems:
        see the module docstring); 0 forces the matrix-free path.
    k, ncv, tol, maxiter : passed to ARPACK: k eigenvalues of largest modulus wanted (default 6, Krylov
        space ncv = max(2k + 1, 30)). More than the one needed because ARPACK can settle on the wrong
        member of a cluster: on the built-in microgrid at (0.15 s, 0.4 s) the top moduli are 0.98908
        (real) and a pair at 0.98707, and k = 2 with ncv = 20 returned the pair. The residual certifies
        an eigenpair, not that it is the dominant one.

    expm : how the applications integrate the plant: "shift-invert" (`ShiftInvertExpm`: e^{Ah}x by rational
        Krylov, one sparse LU per h, and the thin input terms once per (h, τ)), "taylor" (expm_multiply on both
        pieces of the period, every application) or "auto" (shift-invert when A is a sparse matrix or a
        `DescriptorOperator`). expm_tol, expm_refine: `ShiftInvertExpm`'s tol and refine.
        The residual certificate always applies the map by the Taylor method, so it also covers the error of
        the shift-and-invert approximation.

    `n_applications` counts applications of the lifted map over the evaluator's life.
    """

    def __init__(self, A, B, C=None, K=None, controller: Sequence | Callable | None = None, *,
                 dense_below: int = DENSE_BELOW, k: int = 6, ncv: int | None = None, tol: float = 0.0,
                 maxiter: int | None = None, name: str | None = None, expm: str = "auto",
                 expm_tol: float = 1e-12, expm_refine: bool = True):
        self._A_is_op = isinstance(A, scipy.sparse.linalg.LinearOperator)
        if not self._A_is_op:
            A = _matrix("A", A, sparse_ok=True)
        if A.shape[0] != A.shape[1]:
            raise ValueError(f"A must be square (got shape {A.shape})")
        n = A.shape[0]
        B = _matrix("B", B, (n, None), sparse_ok=True)
        m = B.shape[1]
        self.n, self.m = n, m
        self.A, self.B = A, B
        if isinstance(C, scipy.sparse.linalg.LinearOperator):
            if C.shape[1] != n:
                raise ValueError(f"C has shape {C.shape}, expected (*, {n})")
            self.C = C
        else:
            self.C = None if C is None else _matrix("C", C, (None, n), sparse_ok=True)
        p = n if self.C is None else self.C.shape[0]
        if (K is None) == (controller is None):
            raise ValueError("give exactly one of K (static feedback) or controller=(Ac, Bc, Cc, Dc)")
        self.K = None if K is None else _matrix("K", K, (m, p))
        self.controller = controller
        if controller is not None and not callable(controller) and len(controller) != 4:
            raise ValueError("controller must be (Ac, Bc, Cc, Dc) or a callable h_s -> (Ac, Bc, Cc, Dc)")
        self._blocks_cache: dict[float, tuple] = {}
        self._ctrl_cache: dict[float, tuple] = {}
        if controller is not None and not callable(controller):
            self._ctrl(1.0)  # check the shapes now
        self.dense_below = int(dense_below)
        self.k, self.ncv, self.tol, self.maxiter = int(k), ncv, float(tol), maxiter
        self.name = name
        self.n_applications = 0
        self.method = "dense" if n < self.dense_below else "matrix-free"
        self._dense: NcsEvaluator | None = None
        self._expm: _ExpmAction | None = None
        if expm not in ("auto", "shift-invert", "taylor"):
            raise ValueError(f"expm must be 'auto', 'shift-invert' or 'taylor' (got {expm!r})")
        sai_ok = isinstance(A, DescriptorOperator) or not self._A_is_op
        if expm == "shift-invert" and not sai_ok:
            raise ValueError("expm='shift-invert' needs A as a sparse matrix or a DescriptorOperator")
        self.expm = "shift-invert" if expm == "auto" and sai_ok else ("taylor" if expm == "auto" else expm)
        self.expm_tol, self.expm_refine = float(expm_tol), bool(expm_refine)
        self._sai_cache: dict[float, ShiftInvertExpm] = {}
        self._thin_cache: dict[tuple, object] = {}  # Γ(h) of the current h, the thin terms of the current (h, τ)
        self.n_expm_fallbacks = 0  # shift-and-invert runs that did not converge (the Taylor method was used)

    # -- controller blocks -----------------------------------------------------------------------

    def _ctrl(self, h: float) -> tuple:
        """(Dc, Cc, Ac, Bc) at h on the measurement y = C x (sparse where given sparse); static K is
        Dc = −K with no ξ."""
        hit = self._ctrl_cache.get(h)
        if hit is not None:
            return hit
        m = self.m
        p = self.n if self.C is None else self.C.shape[0]
        if self.K is not None:
            out = (-self.K, np.zeros((m, 0)), np.zeros((0, 0)), np.zeros((0, p)))
        else:
            ctrl = self.controller(h) if callable(self.controller) else self.controller
            if len(ctrl) != 4:
                raise ValueError("controller must be (Ac, Bc, Cc, Dc)")
            Ac = ctrl[0] if scipy.sparse.issparse(ctrl[0]) else np.asarray(ctrl[0], dtype=float)
            q = 0 if np.prod(Ac.shape) == 0 else Ac.shape[0]
            Ac = _matrix("Ac", Ac.reshape(0, 0) if q == 0 else Ac, (q, q), sparse_ok=True)
            Bc = _matrix("Bc", np.zeros((0, p)) if q == 0 else ctrl[1], (q, p), sparse_ok=True)
            Cc = _matrix("Cc", np.zeros((m, 0)) if q == 0 else ctrl[2], (m, q), sparse_ok=True)
            Dc = _matrix("Dc", ctrl[3], (m, p), sparse_ok=True)
            out = (Dc, Cc, Ac, Bc)
        if len(self._ctrl_cache) > 64:
            self._ctrl_cache.clear()
        self._ctrl_cache[h] = out
        return out

    def _n_xi(self, h: float) -> int:
        return self._ctrl(h)[2].shape[0]

    @staticmethod
    def _dense_of(M) -> np.ndarray:
        if isinstance(M, scipy.sparse.linalg.LinearOperator):
            return M.toarray() if hasattr(M, "toarray") else M @ np.eye(M.shape[1])
        return M.toarray() if scipy.sparse.issparse(M) else np.asarray(M)

    def _dense_A(self) -> np.ndarray:
        if getattr(self, "_A_dense", None) is None:
            self._A_dense = self._dense_of(self.A)
        return self._A_dense

    def _blocks(self, h: float) -> tuple:
        """(Kx, Kxi, Ac, BcC) dense at h, for the dense path: u_k = Kx x_k + Kxi ξ_k, ξ_{k+1} = Ac ξ_k + BcC x_k."""
        hit = self._blocks_cache.get(h)
        if hit is not None:
            return hit
        Dc, Cc, Ac, Bc = (self._dense_of(X) for X in self._ctrl(h))
        C = np.eye(self.n) if self.C is None else self._dense_of(self.C)
        out = (Dc @ C, Cc, Ac, Bc @ C)
        if len(self._blocks_cache) > 64:
            self._blocks_cache.clear()
        self._blocks_cache[h] = out
        return out

    # -- the dense delegate -----------------------------------------------------------------------

    def _dense_evaluator(self) -> NcsEvaluator:
        if self._dense is None:
            A, B = self._dense_A(), self._dense_of(self.B)
            C = None if self.C is None else self._dense_of(self.C)
            if self.K is not None:
                self._dense = NcsEvaluator(A, B, C, K=self.K, threads=1, name=self.name)
            else:
                ctl = self.controller
                dense_ctl = (lambda h: tuple(self._dense_of(X) for X in ctl(h))) if callable(ctl) else \
                    tuple(self._dense_of(X) for X in ctl)
                self._dense = NcsEvaluator(A, B, C, controller=dense_ctl, threads=1, name=self.name)
        return self._dense

    def _dense_details(self, h: float, tau: float) -> RhoDetails:
        ev = self._dense_evaluator()
        Kx, Kxi, Ac, BcC = self._blocks(h)
        # the full lifted matrix in the original coordinates (the form the eigenvector is reported in):
        # static K is C = I, Dc = Kx, no ξ; a dynamic controller is C = I with Bc = BcC, Dc = Kx
        M = transition_matrix_dynamic(self._dense_A(), self._dense_of(self.B), np.eye(self.n), Ac, BcC, Kxi, Kx,
                                      h, tau)
        w, V = np.linalg.eig(M)
        i = _pick(w)
        v = V[:, i] / np.linalg.norm(V[:, i])
        res = float(np.linalg.norm(M @ v - w[i] * v))
        return RhoDetails(ev.rho(h, tau), complex(w[i]), v, res, 0, "dense", M.shape[0])

    # -- the operator -----------------------------------------------------------------------------

    def _action(self) -> _ExpmAction:
        if self._expm is None:
            m = self.m
            if self._A_is_op:
                self._expm = _ExpmAction(A_op=self.A, B=self.B)
            else:
                aug = scipy.sparse.block_array([[self.A, scipy.sparse.csr_array(self.B)],
                                                [None, scipy.sparse.csr_array((m, m))]], format="csr")
                self._expm = _ExpmAction(aug)
        return self._expm

    def lifted_size(self, h_s: float, tau_s: float) -> int:
        """n + q + d·m at (h, τ)."""
        h, tau = _h_tau(h_s, tau_s)
        return self.n + self._n_xi(h) + split_delay(h, tau)[0] * self.m

    def _sai(self, h: float) -> ShiftInvertExpm:
        hit = self._sai_cache.get(h)
        if hit is None:
            if len(self._sai_cache) >= 2:  # one boundary task walks one h: keep little
                self._sai_cache.clear()
            A = self.A if self._A_is_op else scipy.sparse.csc_array(self.A)
            hit = self._sai_cache[h] = ShiftInvertExpm(A, None, h, tol=self.expm_tol, refine=self.expm_refine)
        return hit

    def _gamma_block(self, t: float) -> np.ndarray:
        """Γ(t) = ∫₀ᵗ e^{As} ds B (n × m) by the Taylor action on the m columns at once (accurate to rounding)."""
        n, m = self.n, self.m
        Z = np.zeros((n + m, m))
        Z[n:] = np.eye(m)
        return np.asarray(self._action()(Z, t))[:n]

    def _thin(self, h: float, tp: float) -> tuple[np.ndarray, np.ndarray]:
        """(G_old, G_new), n × m: x_{k+1} = e^{Ah} x_k + G_old u_old + G_new u_new, G_new = Γ(h − τ′) and
        G_old = e^{A(h − τ′)} Γ(τ′) = Γ(h) − Γ(h − τ′) (split the integral at h − τ′). Γ(h) once per h, Γ(h − τ′)
        once per (h, τ′): the applications of the map need one exponential each instead of two."""
        key = (h, tp)
        hit = self._thin_cache.get(key)
        if hit is not None:
            return hit
        gh = self._thin_cache.get((h, "gamma_h"))
        if gh is None:
            gh = self._gamma_block(h)
        G_new = gh if tp == 0.0 else self._gamma_block(h - tp)
        G_old = gh - G_new  # absolute error ~ rounding of Γ(h): what the dense path's blocks carry too
        self._thin_cache.clear()
        self._thin_cache[(h, "gamma_h")] = gh
        self._thin_cache[key] = hit = (np.ascontiguousarray(G_old), np.ascontiguousarray(G_new))
        return hit

    def operator(self, h_s: float, tau_s: float, expm: str | None = None) -> scipy.sparse.linalg.LinearOperator:
        """The lifted map at (h, τ) as a real LinearOperator on [x; ξ; u_{k−1}; …; u_{k−d}].

        expm "shift-invert": one rational Krylov e^{Ah}x per application plus the thin input terms of `_thin`;
        "taylor": the two pieces [0, τ′), [τ′, h) by expm_multiply's Taylor method (default: the evaluator's)."""
        h, tau = _h_tau(h_s, tau_s)
        if (expm or self.expm) == "shift-invert":
            return self._operator_sai(h, tau)
        return self._operator_taylor(h, tau)

    def _operator_sai(self, h: float, tau: float) -> scipy.sparse.linalg.LinearOperator:
        d, tp = split_delay(h, tau)
        Dc, Cc, Ac, Bc = self._ctrl(h)
        n, m, q = self.n, self.m, Ac.shape[0]
        N = n + q + d * m
        C = self.C
        sai = self._sai(h)
        G_old, G_new = self._thin(h, tp)

        def expAh(x):
            try:
                return sai(x, h)
            except RuntimeError:
                self.n_expm_fallbacks += 1
                return np.asarray(self._action()(np.concatenate([x, np.zeros(m)]), h))[:n]

        def matvec(z):
            z = np.asarray(z, dtype=float).ravel()
            self.n_applications += 1
            x, xi = z[:n], z[n : n + q]
            us = z[n + q :].reshape(d, m)  # us[i] = u_{k−1−i}
            y_meas = x if C is None else C @ x
            u_new = Dc @ y_meas + Cc @ xi
            old, new = (us[0], u_new) if d == 1 else (us[d - 1], us[d - 2])
            out = np.empty(N)
            out[:n] = expAh(x) + G_old @ old + G_new @ new
            if q:
                out[n : n + q] = Ac @ xi + Bc @ y_meas
            out[n + q : n + q + m] = u_new
            out[n + q + m :] = us[: d - 1].ravel()
            return out

        return scipy.sparse.linalg.LinearOperator((N, N), matvec=matvec, dtype=float)

    def _operator_taylor(self, h: float, tau: float) -> scipy.sparse.linalg.LinearOperator:
        d, tp = split_delay(h, tau)
        Dc, Cc, Ac, Bc = self._ctrl(h)
        n, m, q = self.n, self.m, Ac.shape[0]
        N = n + q + d * m
        C = self.C
        act = self._action()
        t_old, t_new = tp, h - tp  # the pieces [0, τ′) and [τ′, h)
        buf = np.empty(n + m)

        def matvec(z):
            z = np.asarray(z, dtype=float).ravel()
            self.n_applications += 1
            x, xi = z[:n], z[n : n + q]
            us = z[n + q :].reshape(d, m)  # us[i] = u_{k−1−i}
            y_meas = x if C is None else C @ x
            u_new = Dc @ y_meas + Cc @ xi
            old, new = (us[0], u_new) if d == 1 else (us[d - 1], us[d - 2])
            buf[:n], buf[n:] = x, old
            y = np.array(act(buf.copy(), t_old))
            y[n:] = new  # the held input switches at τ′; the state carries over
            y = act(y, t_new)
            out = np.empty(N)
            out[:n] = y[:n]
            if q:
                out[n : n + q] = Ac @ xi + Bc @ y_meas
            out[n + q : n + q + m] = u_new
            out[n + q + m :] = us[: d - 1].ravel()
            return out

        return scipy.sparse.linalg.LinearOperator((N, N), matvec=matvec, dtype=float)

    @staticmethod
    def _adapt_v0(v0, n_keep: int, N: int) -> np.ndarray | None:
        """A real ARPACK start vector of length N from a previous (possibly complex, other-size) eigenvector:
        Re + Im spans the pair's invariant subspace; the x, ξ part is kept, the input memory padded/cut."""
        if v0 is None:
            return None
        v = np.asarray(v0)
        v = (v.real + v.imag) if np.iscomplexobj(v) else v.astype(float)
        v = v.ravel()
        out = np.zeros(N)
        out[: min(N, v.size)] = v[: min(N, v.size)]
        if not np.all(np.isfinite(out)) or not np.any(out):
            return None
        return out

    def _matrix_free_details(self, h: float, tau: float, v0) -> RhoDetails:
        op = self.operator(h, tau)
        N = op.shape[0]
        start = self.n_applications
        if N <= self.k + 1:  # too small for ARPACK: the columns of the map (only for tiny forced cases)
            M = np.column_stack([op.matvec(e) for e in np.eye(N)])
            w, V = np.linalg.eig(M)
        else:
            v0 = self._adapt_v0(v0, self.n + self._n_xi(h), N)
            ncv = self.ncv if self.ncv is not None else min(N - 1, max(2 * self.k + 1, 30))
            try:
                w, V = scipy.sparse.linalg.eigs(op, k=self.k, which="LM", v0=v0, ncv=ncv, tol=self.tol,
                                                maxiter=self.maxiter)
            except scipy.sparse.linalg.ArpackNoConvergence:  # one retry with a larger Krylov space
                w, V = scipy.sparse.linalg.eigs(op, k=self.k, which="LM", v0=v0, ncv=min(N - 1, 2 * ncv),
                                                tol=self.tol, maxiter=self.maxiter)
        i = _pick(w)
        lam = complex(w[i])
        v = V[:, i] / np.linalg.norm(V[:, i])
        # the certificate applies the map by the Taylor method (accurate to rounding), not by the shift-and-invert
        # approximation ARPACK worked with: it also bounds that approximation's error
        cert = self._operator_taylor(h, tau) if self.expm == "shift-invert" else op
        Pv = cert.matvec(v.real) + 1j * cert.matvec(v.imag) if np.iscomplexobj(v) else cert.matvec(v)
        res = float(np.linalg.norm(Pv - lam * v))
        return RhoDetails(abs(lam), lam, v, res, self.n_applications - start, "matrix-free", N)

    # -- public -----------------------------------------------------------------------------------

    def rho_details(self, h_s: float, tau_s: float, v0=None) -> RhoDetails:
        """ρ at (h, τ) with its eigenvalue, eigenvector, residual and the number of map applications.

        `v0`: a previous point's eigenvector (any lifted size) as the ARPACK start (warm start)."""
        h, tau = _h_tau(h_s, tau_s)
        if self.method == "dense":
            return self._dense_details(h, tau)
        return self._matrix_free_details(h, tau, v0)

    def rho(self, h_s: float, tau_s: float, v0=None) -> float:
        """Dominant eigenvalue modulus of the lifted map at (h, τ) (the same map as NcsEvaluator.rho)."""
        h, tau = _h_tau(h_s, tau_s)
        if self.method == "dense":
            return self._dense_evaluator().rho(h, tau)
        return self._matrix_free_details(h, tau, v0).rho
