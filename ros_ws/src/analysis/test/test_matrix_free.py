"""Tests of analysis.matrix_free against the dense NcsEvaluator (the reference: its own tests check it against
a hybrid ODE simulation) and against a closed form by decomposition for a block-diagonal plant of n = 3000."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import scipy.sparse as sp

from analysis.matrix_free import MatrixFreeEvaluator
from analysis.ncs import NcsEvaluator

RTOL = 1e-8


def sparse_plant(rng, n: int, m: int, p: int):
    """Stable-ish sparse A (most modes fast, a few slow ones), dense B, sparse C."""
    diag = -rng.uniform(1.0, 8.0, n)
    diag[:4] = -rng.uniform(0.1, 0.6, 4)
    S = sp.random_array((n, n), density=3.0 / n, rng=rng, data_sampler=rng.standard_normal) * 0.5
    A = (sp.diags_array(diag) + S).tocsr()
    B = rng.standard_normal((n, m))
    C = sp.random_array((p, n), density=0.2, rng=rng, data_sampler=rng.standard_normal).tocsr()
    return A, B, C


def dynamic_controller(rng, m: int, p: int, q: int = 2):
    Ac = np.diag(rng.uniform(0.3, 0.9, q))
    Ac[0, -1] = 0.1
    return Ac, 0.2 * rng.standard_normal((q, p)), 0.2 * rng.standard_normal((m, q)), -0.1 * rng.standard_normal((m, p))


def points(rng, h_lo=0.05, h_hi=0.6, n_random=3):
    """(h, τ): τ = 0 and τ = h exactly, then random τ up to 3h."""
    hs = rng.uniform(h_lo, h_hi, n_random + 2)
    pts = [(hs[0], 0.0), (hs[1], hs[1])]
    pts += [(h, rng.uniform(0.0, 3.0) * h) for h in hs[2:]]
    return pts


CASES = [  # (seed, n, m, p, dynamic)
    (11, 50, 1, 2, False),
    (12, 120, 2, 3, True),
    (13, 250, 3, 2, False),
    (14, 400, 2, 4, True),
]


@pytest.mark.parametrize("seed,n,m,p,dynamic", CASES)
def test_matrix_free_matches_dense_on_random_sparse_plants(seed, n, m, p, dynamic):
    rng = np.random.default_rng(seed)
    A, B, C = sparse_plant(rng, n, m, p)
    if dynamic:
        kw = dict(controller=dynamic_controller(rng, m, p))
    else:
        kw = dict(K=0.1 * rng.standard_normal((m, p)))
    mf = MatrixFreeEvaluator(A, B, C, dense_below=0, **kw)
    assert mf.method == "matrix-free"
    ref = NcsEvaluator(A.toarray(), B, C.toarray(), threads=1, **kw)
    for h, tau in points(rng):
        r = mf.rho_details(h, tau)
        want = ref.rho(h, tau)
        assert abs(r.rho - want) <= RTOL * want, (h, tau, r.rho, want)
        assert r.residual <= 1e-10 * max(1.0, r.rho), (h, tau, r.residual)
        assert r.size == mf.lifted_size(h, tau)
        assert abs(np.linalg.norm(r.vector) - 1.0) < 1e-12


def test_warm_start_gives_the_same_rho():
    rng = np.random.default_rng(5)
    A, B, C = sparse_plant(rng, 150, 2, 3)
    K = 0.1 * rng.standard_normal((2, 3))
    mf = MatrixFreeEvaluator(A, B, C, K=K, dense_below=0)
    ref = NcsEvaluator(A.toarray(), B, C.toarray(), K=K, threads=1)
    h = 0.3
    prev = mf.rho_details(h, 0.25)
    for tau in (0.26, 0.31, 0.62):  # 0.31 and 0.62 change the lifting depth d: v0 is padded
        warm = mf.rho_details(h, tau, v0=prev.vector)
        assert abs(warm.rho - ref.rho(h, tau)) <= RTOL * warm.rho
        assert warm.residual <= 1e-10
        prev = warm


def test_small_systems_take_the_dense_path_automatically():
    rng = np.random.default_rng(6)
    A, B, C = sparse_plant(rng, 60, 2, 3)
    K = 0.1 * rng.standard_normal((2, 3))
    auto = MatrixFreeEvaluator(A, B, C, K=K)
    assert auto.method == "dense"
    forced = MatrixFreeEvaluator(A, B, C, K=K, dense_below=0)
    for h, tau in [(0.2, 0.0), (0.2, 0.35)]:
        d = auto.rho_details(h, tau)
        assert d.method == "dense" and d.residual < 1e-12
        assert abs(auto.rho(h, tau) - forced.rho(h, tau)) <= RTOL * d.rho
        assert abs(d.rho - abs(d.eigenvalue)) <= 1e-10 * d.rho


def test_builtin_microgrid_matches_its_evaluator():
    from analysis.microgrid_ncs import build_microgrid_ncs
    from controllers.control_law import discrete_state_space

    mg = build_microgrid_ncs()
    lin = mg.lin
    exact = mg.evaluator("exact", threads=1)
    paper = mg.evaluator("paper", threads=1)
    mf_exact = MatrixFreeEvaluator(lin.A, lin.B, lin.C, controller=lambda h: discrete_state_space(mg.params, h),
                                   dense_below=0)
    mf_paper = MatrixFreeEvaluator(lin.A, lin.B, K=paper.K, dense_below=0)
    for h, tau in [(0.43, 0.31), (0.2, 0.0), (0.3, 0.3), (0.15, 0.4)]:
        for mf, ev in ((mf_exact, exact), (mf_paper, paper)):
            r = mf.rho_details(h, tau)
            assert abs(r.rho - ev.rho(h, tau)) <= RTOL * r.rho, (h, tau)
            assert r.residual <= 1e-10
    # the paper's operating point is stable with the exact controller
    assert mf_exact.rho(0.43, 0.31) < 1.0


def block_plant(rng, n_blocks: int):
    """Block-diagonal A of 3 × 3 stable blocks; inputs reach only blocks 0 and 1 (one input each) and the
    feedback reads only those blocks, so the lifted map decouples: its spectrum is the union of the two
    controlled blocks' lifted spectra and e^{A_i h} of every other block."""
    blocks = []
    for i in range(n_blocks):
        slow = i < 3  # blocks 0, 1 (controlled) and 2 (uncontrolled, slow) set the top of the spectrum
        sigma = -rng.uniform(0.2, 0.6) if slow else -rng.uniform(5.0, 20.0)
        if i == 2:
            sigma = -0.05  # slower than the controlled blocks: the uncontrolled part dominates at some points
        w = rng.uniform(0.5, 3.0)
        D = np.array([[sigma, w, 0.0], [-w, sigma, 0.0], [0.0, 0.0, 1.5 * sigma]])
        T = np.eye(3) + 0.3 * rng.standard_normal((3, 3))
        blocks.append(T @ D @ np.linalg.inv(T))
    A = sp.block_diag(blocks, format="csr")
    n = 3 * n_blocks
    B = np.zeros((n, 2))
    B[0:3, 0] = rng.standard_normal(3)
    B[3:6, 1] = rng.standard_normal(3)
    K = np.zeros((2, n))
    K[0, 0:3] = 0.8 * rng.standard_normal(3)
    K[1, 3:6] = 0.1 * rng.standard_normal(3)
    return blocks, A, B, K


def test_sparse_A_is_never_densified_and_block_decomposition_holds():
    rng = np.random.default_rng(21)
    blocks, A, B, K = block_plant(rng, 1000)
    n = A.shape[0]
    assert n == 3000
    mf = MatrixFreeEvaluator(A, B, K=K)  # n ≥ 200: the matrix-free path is chosen by itself
    assert mf.method == "matrix-free"
    ctrl = [NcsEvaluator(blocks[j], B[3 * j : 3 * j + 3, j : j + 1], K=K[j : j + 1, 3 * j : 3 * j + 3], threads=1)
            for j in range(2)]
    winners = set()
    for h, tau in [(0.4, 0.0), (0.4, 0.4), (0.3, 0.7), (0.5, 1.3)]:
        tracemalloc.start()
        r = mf.rho_details(h, tau)
        peak_bytes = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak_bytes < 8e6, peak_bytes  # n² doubles would be 72 MB
        free = max(float(np.max(np.exp(np.linalg.eigvals(blk).real * h))) for blk in blocks[2:])
        parts = [free] + [ev.rho(h, tau) for ev in ctrl]
        want = max(parts)
        assert abs(r.rho - want) <= RTOL * want, (h, tau, r.rho, want)
        assert r.residual <= 1e-10
        winners.add(int(np.argmax(parts)))
    assert winners == {0, 1, 2}  # each part (uncontrolled, controlled block 0, 1) is dominant somewhere


@pytest.mark.parametrize("kwargs,match", [
    (dict(A=np.ones((3, 4))), r"A must be square \(got shape \(3, 4\)\)"),
    (dict(B=np.ones((4, 1))), r"B has shape \(4, 1\)"),
    (dict(A=sp.csr_array(np.diag([-1.0, np.nan, -1.0]))), r"A \(shape \(3, 3\)\) has non-finite"),
    (dict(B=np.array([[1.0], [np.inf], [0.0]])), r"B \(shape \(3, 1\)\) has non-finite"),
    (dict(C=np.ones((2, 5))), r"C has shape \(2, 5\)"),
    (dict(K=np.ones((2, 3))), r"K has shape \(2, 3\)"),
    (dict(K=None, controller=(np.eye(2), np.ones((2, 3)), np.ones((1, 3)), np.ones((1, 3)))),
     r"Cc has shape \(1, 3\)"),
])
def test_bad_matrices_rejected_with_name_and_shape(kwargs, match):
    args = dict(A=-np.eye(3), B=np.ones((3, 1)), C=None, K=np.ones((1, 3)))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        MatrixFreeEvaluator(args.pop("A"), args.pop("B"), **args)


def test_bad_h_tau_rejected():
    mf = MatrixFreeEvaluator(-np.eye(3), np.ones((3, 1)), K=np.ones((1, 3)), dense_below=0)
    for h, tau in [(0.0, 0.1), (0.1, -0.1), (np.nan, 0.1), (0.1, np.inf)]:
        with pytest.raises(ValueError):
            mf.rho(h, tau)


def test_public_expm_multiply_fallback_gives_the_same_rho(monkeypatch):
    import analysis.matrix_free as mfm

    rng = np.random.default_rng(7)
    A, B, C = sparse_plant(rng, 80, 2, 3)
    K = 0.1 * rng.standard_normal((2, 3))
    fast = MatrixFreeEvaluator(A, B, C, K=K, dense_below=0).rho(0.3, 0.45)
    monkeypatch.setattr(mfm, "_fragment_3_1", None)  # as if scipy's internals were absent
    slow = MatrixFreeEvaluator(A, B, C, K=K, dense_below=0).rho(0.3, 0.45)
    assert abs(fast - slow) <= RTOL * fast


# ----------------------------------------------------------------------------------------------
# the shift-and-invert Krylov exponential (one LU per h) against scipy.linalg.expm
# ----------------------------------------------------------------------------------------------

SAI_RTOL = 1e-11  # claimed in docs/ncs.md for the default tol 1e-12


def stiff_sparse(rng, n: int):
    """Sparse, non-normal, stable and stiff: real modes −1e4 .. −0.1, 20 lightly damped pairs up to ±20j."""
    diag = -np.logspace(-1, 4, n)
    A = sp.diags_array(diag).tolil()
    for i in range(0, 40, 2):  # 20 lightly damped pairs
        w = rng.uniform(2.0, 20.0)
        A[i, i] = A[i + 1, i + 1] = -rng.uniform(0.1, 2.0)
        A[i, i + 1], A[i + 1, i] = w, -w
    # strictly upper-triangular coupling beyond the 2 × 2 blocks: non-normal, the eigenvalues stay those above
    R = sp.triu(sp.random_array((n, n), density=4.0 / n, rng=rng, data_sampler=rng.standard_normal), k=2) * 20.0
    return (A.tocsr() + R).tocsr()


def test_shift_invert_exponential_against_expm_on_a_stiff_sparse_matrix():
    import scipy.linalg

    from analysis.matrix_free import ShiftInvertExpm

    rng = np.random.default_rng(21)
    n, m = 300, 3
    A = stiff_sparse(rng, n)
    B = rng.standard_normal((n, m))
    assert abs(A).sum(axis=0).max() > 1e4  # stiff: the Taylor method would need thousands of products at t = 0.5
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = A.toarray(), B
    sai = ShiftInvertExpm(A, B, 0.5)
    plain = ShiftInvertExpm(A, None, 0.5)
    for t in (0.5, 0.2):  # t = t_max (as the evaluator uses it) and below
        v = rng.standard_normal(n + m)
        want = scipy.linalg.expm(aug * t) @ v
        got = sai(v, t)
        assert np.linalg.norm(got - want) <= SAI_RTOL * np.linalg.norm(want), t
        want_x = scipy.linalg.expm(A.toarray() * t) @ v[:n]
        assert np.linalg.norm(plain(v[:n], t) - want_x) <= SAI_RTOL * np.linalg.norm(want_x), t
    # Arnoldi steps per action (each two solves): 50 here, where the Taylor method needs ‖tA‖₁ ≈ 5,000 products
    assert sai.n_solves / 2 / 2 <= 60
    with pytest.raises(ValueError, match="outside"):
        sai(v, 0.6)
    np.testing.assert_array_equal(sai(v, 0.0), v)


def test_shift_invert_exponential_on_a_descriptor_operator():
    import scipy.linalg

    from analysis.matrix_free import DescriptorOperator, ShiftInvertExpm

    rng = np.random.default_rng(22)
    n, ny, m = 60, 30, 2
    Fx = sp.random_array((n, n), density=0.1, rng=rng, data_sampler=rng.standard_normal) * 30 - 50 * sp.eye_array(n)
    Fy = sp.random_array((n, ny), density=0.1, rng=rng, data_sampler=rng.standard_normal) * 10
    Gx = sp.random_array((ny, n), density=0.1, rng=rng, data_sampler=rng.standard_normal) * 10
    Gy = sp.random_array((ny, ny), density=0.1, rng=rng) * 100 + 1e3 * sp.eye_array(ny)  # badly scaled, as a network
    U, W = rng.standard_normal((n, 1)), rng.standard_normal((n, 1))
    op = DescriptorOperator(Fx, Fy, Gx, Gy, low_rank=(U, W))
    Ad = op.toarray()
    B = rng.standard_normal((n, m))
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = Ad, B
    sai = ShiftInvertExpm(op, B, 0.4)
    for t in (0.4, 0.1):
        v = rng.standard_normal(n + m)
        want = scipy.linalg.expm(aug * t) @ v
        assert np.linalg.norm(sai(v, t) - want) <= SAI_RTOL * np.linalg.norm(want), t
    with pytest.raises(ValueError, match="Gy"):
        ShiftInvertExpm(DescriptorOperator(Fx, Fy, Gx, lu=op.lu), B, 0.4)


def test_shift_invert_and_taylor_maps_give_the_same_rho():
    rng = np.random.default_rng(23)
    A, B, C = sparse_plant(rng, 120, 2, 3)
    ctl = dynamic_controller(rng, 2, 3)
    sai = MatrixFreeEvaluator(A, B, C, controller=ctl, dense_below=0)
    tay = MatrixFreeEvaluator(A, B, C, controller=ctl, dense_below=0, expm="taylor")
    assert sai.expm == "shift-invert" and tay.expm == "taylor"
    ref = NcsEvaluator(A.toarray(), B, C.toarray(), controller=ctl, threads=1)
    for h, tau in ((0.3, 0.0), (0.3, 0.3), (0.25, 0.6)):
        a, b = sai.rho_details(h, tau), tay.rho_details(h, tau)
        want = ref.rho(h, tau)
        assert abs(a.rho - want) <= RTOL * want and abs(b.rho - want) <= RTOL * want
        assert a.residual <= 1e-10  # the certificate applies the map by the Taylor method
    assert sai.n_expm_fallbacks == 0
    with pytest.raises(ValueError, match="expm"):
        MatrixFreeEvaluator(A, B, C, controller=ctl, expm="pade")


def test_shift_invert_map_equals_the_dense_lifted_matrix():
    """The operator itself (not only its ρ) against the dense lifted matrix, τ = 0, τ′ < h, τ = h and τ > h."""
    from analysis.ncs import transition_matrix_dynamic

    rng = np.random.default_rng(24)
    A, B, C = sparse_plant(rng, 90, 2, 3)
    mf = MatrixFreeEvaluator(A, B, C, controller=dynamic_controller(rng, 2, 3), dense_below=0)
    for h, tau in ((0.3, 0.0), (0.3, 0.1), (0.3, 0.3), (0.3, 0.75)):
        Kx, Kxi, Ac, BcC = mf._blocks(h)
        M = transition_matrix_dynamic(A.toarray(), B, np.eye(90), Ac, BcC, Kxi, Kx, h, tau)
        op = mf.operator(h, tau)
        assert op.shape == M.shape
        for _ in range(3):
            z = rng.standard_normal(M.shape[0])
            want = M @ z
            assert np.linalg.norm(op @ z - want) <= 1e-11 * np.linalg.norm(want), (h, tau)
