"""Tests of analysis.ncs against independent references: brute-force hybrid ODE simulation, hand-derived
closed forms (scalar and double-integrator plants) and a straightforward per-point implementation.
No number here is copied from the code's own output."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp
from scipy.optimize import linear_sum_assignment

from analysis.ncs import (
    ModalFallbackWarning,
    NcsEvaluator,
    dominant_eigenvalue,
    equivalent_matrix_corrected,
    equivalent_matrix_printed,
    spectral_radius,
    transition_matrix_dynamic,
    transition_matrix_static,
    van_loan,
)

# ----------------------------------------------------------------------------------------------
# independent references
# ----------------------------------------------------------------------------------------------


def random_system(rng, n=None, m=None, unstable=None):
    """Random (A, B, K): eigenvalues with real parts in [-3, 1] (stable or not), moderate norms."""
    n = int(rng.integers(2, 9)) if n is None else n
    m = int(rng.integers(1, 4)) if m is None else m
    unstable = bool(rng.integers(0, 2)) if unstable is None else unstable
    re = -rng.uniform(0.1, 3.0, n)
    if unstable:
        re[0] = rng.uniform(0.05, 1.0)
    D = np.diag(re)
    for i in range(0, n - 1, 3):  # some oscillatory pairs σ ± iω
        w = rng.uniform(0.5, 4.0)
        D[i + 1, i + 1] = D[i, i]
        D[i, i + 1], D[i + 1, i] = w, -w
    T = rng.standard_normal((n, n)) + 2 * np.eye(n)
    A = T @ D @ np.linalg.inv(T)
    B = rng.standard_normal((n, m))
    K = 0.5 * rng.standard_normal((m, n))
    return A, B, K


def hybrid_simulation(A, B, controller, x0, u_past, h, tau, n_steps):
    """Integrate ẋ = Ax + Bu piecewise with DOP853 (rtol = atol = 1e-12).

    Input u_j (j ≥ 0) is computed by ``controller(x(jh))`` at t = jh and applied from jh + τ until the
    next input is applied; the inputs u_{-1}, u_{-2}, … (``u_past[i]`` = u_{-1-i}) were applied at
    (-1-i)h + τ. Returns x at t = 0, h, …, n_steps·h and the computed inputs."""
    inputs = {-1 - i: np.asarray(u, float) for i, u in enumerate(u_past)}
    t_end = n_steps * h
    events = sorted({k * h for k in range(n_steps + 1)}
                    | {j * h + tau for j in range(-len(u_past), n_steps + 1) if 0 < j * h + tau < t_end})
    merged = [events[0]]
    for t in events[1:]:
        if t - merged[-1] > 1e-13 * max(1.0, t_end):
            merged.append(t)
    x = np.asarray(x0, float).copy()
    xs, us = [x.copy()], []
    for a, b in zip(merged[:-1], merged[1:], strict=True):
        k_here = round(a / h)
        if abs(a - k_here * h) <= 1e-12 * h and len(us) == k_here:  # a sample instant
            u_k = np.asarray(controller(x.copy()), float)
            us.append(u_k)
            inputs[k_here] = u_k
        active = max(j for j in inputs if j * h + tau <= a + 1e-12 * h)
        u = inputs[active]
        sol = solve_ivp(lambda t, y, u=u: A @ y + B @ u, (a, b), x, method="DOP853", rtol=1e-12,
                        atol=1e-12 * max(1.0, float(np.max(np.abs(x)))))
        assert sol.success
        x = sol.y[:, -1]
        if abs(b - round(b / h) * h) <= 1e-12 * h:
            xs.append(x.copy())
    return np.array(xs), us


def static_controller(K):
    return lambda x: -K @ x


def check_against_simulation(M, A, B, controller, xi_dim, x0, xi0, h, tau, n_steps, tol):
    n, m = B.shape
    d = (M.shape[0] - n - xi_dim) // m
    assert M.shape[0] == n + xi_dim + d * m
    rng = np.random.default_rng(1)
    u_past = [rng.standard_normal(m) for _ in range(d)]
    z = np.concatenate([x0, xi0] + u_past)
    xs, _ = hybrid_simulation(A, B, controller, x0, u_past, h, tau, n_steps)
    worst = 0.0
    for k in range(1, n_steps + 1):
        z = M @ z
        err = np.linalg.norm(z[:n] - xs[k]) / max(np.linalg.norm(xs[k]), np.linalg.norm(z), 1e-300)
        worst = max(worst, err)
    assert worst < tol, f"relative error {worst:.3e} at h={h}, tau={tau}"
    return worst


def int_exp(a, t):
    """∫_0^t e^{as} ds for a scalar a (limit t at a = 0)."""
    return t if a == 0 else math.expm1(a * t) / a


# ----------------------------------------------------------------------------------------------
# exact transition matrix vs brute-force simulation
# ----------------------------------------------------------------------------------------------


def test_static_transition_matrix_matches_hybrid_simulation_on_60_random_systems():
    rng = np.random.default_rng(20240601)
    worst = 0.0
    kinds = {"stable": 0, "unstable": 0}
    special = [0.0, 1.0, 2.0, 3.0]  # τ = 0, h, 2h, 3h exactly for the first systems
    for trial in range(60):
        A, B, K = random_system(rng)
        kinds["unstable" if np.max(np.linalg.eigvals(A).real) > 0 else "stable"] += 1
        h = float(rng.uniform(0.05, 0.5))
        ratio = special[trial] if trial < len(special) else float(rng.uniform(0.0, 3.0))
        tau = ratio * h
        M = transition_matrix_static(A, B, K, h, tau)
        x0 = rng.standard_normal(A.shape[0])
        worst = max(worst, check_against_simulation(M, A, B, static_controller(K), 0, x0, np.zeros(0), h,
                                                    tau, n_steps=5, tol=1e-9))
    assert kinds["stable"] >= 10 and kinds["unstable"] >= 10, kinds


def test_dynamic_transition_matrix_matches_hybrid_simulation():
    rng = np.random.default_rng(77)
    for _ in range(12):
        A, B, _ = random_system(rng)
        n, m = B.shape
        p = int(rng.integers(1, n + 1))
        q = int(rng.integers(0, 4))
        C = rng.standard_normal((p, n))
        Ac = 0.5 * rng.standard_normal((q, q))
        Bc = rng.standard_normal((q, p))
        Cc = 0.5 * rng.standard_normal((m, q))
        Dc = 0.5 * rng.standard_normal((m, p))
        h = float(rng.uniform(0.05, 0.5))
        tau = float(rng.uniform(0.0, 3.0)) * h
        M = transition_matrix_dynamic(A, B, C, Ac, Bc, Cc, Dc, h, tau)
        xi0 = rng.standard_normal(q)
        state = {"xi": xi0.copy()}

        def controller(x, state=state, C=C, Ac=Ac, Bc=Bc, Cc=Cc, Dc=Dc):
            y = C @ x
            u = Cc @ state["xi"] + Dc @ y
            state["xi"] = Ac @ state["xi"] + Bc @ y
            return u

        x0 = rng.standard_normal(n)
        check_against_simulation(M, A, B, controller, q, x0, xi0, h, tau, n_steps=5, tol=1e-9)


def test_dynamic_form_reduces_to_static_gain():
    rng = np.random.default_rng(3)
    for _ in range(10):
        A, B, K = random_system(rng)
        n, m = B.shape
        h = float(rng.uniform(0.05, 0.5))
        for ratio in (0.0, 0.3, 1.0, 1.7, 2.0, 2.9):
            Ms = transition_matrix_static(A, B, K, h, ratio * h)
            Md = transition_matrix_dynamic(A, B, np.eye(n), np.zeros((0, 0)), np.zeros((0, n)),
                                           np.zeros((m, 0)), -K, h, ratio * h)
            np.testing.assert_allclose(Md, Ms, rtol=0, atol=1e-14)


def test_tau_zero_has_no_delayed_input_term():
    rng = np.random.default_rng(5)
    A, B, K = random_system(rng, n=4, m=2)
    h = 0.3
    M = transition_matrix_static(A, B, K, h, 0.0)
    assert M.shape == (6, 6)
    assert np.all(M[:4, 4:] == 0.0)  # Γ1(0) = 0 exactly
    E, G = van_loan(A, B, h)
    np.testing.assert_allclose(M[:4, :4], E - G @ K, atol=1e-13)
    # so the spectrum is eig(Φ − ΓK) plus m zeros
    lam = np.sort_complex(np.linalg.eigvals(M))
    ref = np.sort_complex(np.concatenate([np.linalg.eigvals(E - G @ K), np.zeros(2)]))
    np.testing.assert_allclose(lam, ref, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# closed forms
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("a", [-1.3, 0.0, 0.7])
@pytest.mark.parametrize("ratio", [0.0, 0.25, 1.0])
def test_scalar_plant_closed_form_tau_up_to_h(a, ratio):
    b, k, h = 0.8, 1.9, 0.4
    tau = ratio * h
    # x_{k+1} = e^{ah} x_k + b∫_0^{h−τ}e^{as}ds u_k + b e^{a(h−τ)}∫_0^τ e^{as}ds u_{k−1},  u_k = −k x_k
    g0 = b * int_exp(a, h - tau)
    g1 = b * math.exp(a * (h - tau)) * int_exp(a, tau)
    ref = np.array([[math.exp(a * h) - g0 * k, g1], [-k, 0.0]])
    M = transition_matrix_static([[a]], [[b]], [[k]], h, tau)
    np.testing.assert_allclose(M, ref, rtol=1e-13, atol=1e-15)
    # spectral radius from the quadratic λ² − (e^{ah} − g0 k) λ + g1 k = 0
    p, q = math.exp(a * h) - g0 * k, g1 * k
    disc = complex(p * p - 4 * q) ** 0.5
    rho = max(abs((p + disc) / 2), abs((p - disc) / 2))
    assert spectral_radius(M) == pytest.approx(rho, rel=1e-12)
    assert NcsEvaluator([[a]], [[b]], K=[[k]]).rho(h, tau) == pytest.approx(rho, rel=1e-12)


@pytest.mark.parametrize("a", [-0.9, 0.0, 0.5])
def test_scalar_plant_closed_form_tau_between_h_and_2h(a):
    b, k, h = 1.1, 0.7, 0.3
    tau = 1.6 * h
    tp = tau - h  # u_j acts from (j+1)h + tp
    # x_{k+1} = e^{ah} x_k + b e^{a(h−tp)}∫_0^{tp} u_{k−2} + b∫_0^{h−tp} u_{k−1}; state [x, u_{k−1}, u_{k−2}]
    g_new = b * int_exp(a, h - tp)
    g_old = b * math.exp(a * (h - tp)) * int_exp(a, tp)
    ref = np.array([[math.exp(a * h), g_new, g_old], [-k, 0.0, 0.0], [0.0, 1.0, 0.0]])
    np.testing.assert_allclose(transition_matrix_static([[a]], [[b]], [[k]], h, tau), ref, rtol=1e-13,
                               atol=1e-15)


def test_double_integrator_singular_A():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    K = np.array([[2.0, 1.5]])
    h = 0.5
    E, G = van_loan(A, B, h)
    np.testing.assert_allclose(E, [[1, h], [0, 1]], atol=1e-15)
    np.testing.assert_allclose(G, [[h * h / 2], [h]], atol=1e-15)
    for tau in (0.0, 0.2, 0.5, 0.8, 1.3):
        d = 1 if tau <= h else math.ceil(tau / h)
        tp = tau - (d - 1) * h

        def gam(t):
            return np.array([[t * t / 2], [t]])

        Phi = np.array([[1, h], [0, 1]])
        G0 = gam(h - tp)
        G1 = np.array([[1, h - tp], [0, 1]]) @ gam(tp)
        N = 2 + d
        ref = np.zeros((N, N))
        ref[:2, :2] = Phi
        if d == 1:
            ref[:2, :2] -= G0 @ K
            ref[:2, 2:3] = G1
        else:
            ref[:2, 2 + d - 2 : 2 + d - 1] = G0
            ref[:2, 2 + d - 1 : 2 + d] = G1
        ref[2, :2] = -K
        for i in range(1, d):
            ref[2 + i, 2 + i - 1] = 1.0
        M = transition_matrix_static(A, B, K, h, tau)
        np.testing.assert_allclose(M, ref, atol=1e-14)
        # the evaluator falls back to expm (A is defective) and says so
        with pytest.warns(ModalFallbackWarning):
            ev = NcsEvaluator(A, B, K=K)
        assert ev.method == "expm" and "defective" in ev.method_reason
        assert ev.rho(h, tau) == pytest.approx(spectral_radius(ref), rel=1e-12)


def test_singular_but_diagonalisable_A_stays_on_the_fast_path():
    rng = np.random.default_rng(11)
    T = rng.standard_normal((4, 4)) + 2 * np.eye(4)
    A = T @ np.diag([0.0, -1.0, -2.0, 0.3]) @ np.linalg.inv(T)  # structural zero mode
    B = rng.standard_normal((4, 2))
    K = 0.4 * rng.standard_normal((2, 4))
    ev = NcsEvaluator(A, B, K=K)
    assert ev.method == "modal"
    for h, tau in [(0.2, 0.0), (0.3, 0.1), (0.4, 0.4), (0.25, 0.6)]:
        assert ev.rho(h, tau) == pytest.approx(spectral_radius(transition_matrix_static(A, B, K, h, tau)),
                                               rel=1e-10)


# ----------------------------------------------------------------------------------------------
# continuity across τ = h, 2h
# ----------------------------------------------------------------------------------------------


def test_rho_continuous_across_multiples_of_h():
    rng = np.random.default_rng(8)
    for _ in range(15):
        A, B, K = random_system(rng)
        h = float(rng.uniform(0.1, 0.5))
        ev = NcsEvaluator(A, B, K=K)
        for j in (1, 2):
            eps = 1e-9 * h
            below = spectral_radius(transition_matrix_static(A, B, K, h, j * h - eps))
            at = spectral_radius(transition_matrix_static(A, B, K, h, j * h))
            above = spectral_radius(transition_matrix_static(A, B, K, h, j * h + eps))
            assert abs(above - below) < 1e-6 and abs(at - below) < 1e-6, (j, below, at, above)
            r = ev.rho_row(h, [j * h - eps, j * h, j * h + eps])
            assert np.ptp(r) < 1e-6
        # and the non-negligible spectra themselves agree just below and just above τ = h
        lo = np.linalg.eigvals(transition_matrix_static(A, B, K, h, h))
        hi = np.linalg.eigvals(transition_matrix_static(A, B, K, h, h * (1 + 1e-12)))
        assert matched_distance(lo, hi, floor=1e-6) < 1e-6


# ----------------------------------------------------------------------------------------------
# the paper's equivalent matrix (Eq. 5) and its erratum
# ----------------------------------------------------------------------------------------------


def matched_distance(a, b, floor=1e-9):
    """Largest distance between optimally matched eigenvalues, ignoring those with |λ| < floor.
    Returns inf when the numbers of remaining eigenvalues differ."""
    a = a[np.abs(a) >= floor]
    b = b[np.abs(b) >= floor]
    if a.size != b.size:
        return math.inf
    cost = np.abs(a[:, None] - b[None, :])
    r, c = linear_sum_assignment(cost)
    return float(np.max(cost[r, c] / np.maximum(1.0, np.abs(a[r])))) if a.size else 0.0


def test_corrected_equivalent_matrix_has_the_exact_nonzero_spectrum():
    rng = np.random.default_rng(42)
    for _ in range(40):
        A, B, K = random_system(rng)
        h = float(rng.uniform(0.05, 0.5))
        tau = float(rng.uniform(0.0, 1.0)) * h
        exact = np.linalg.eigvals(transition_matrix_static(A, B, K, h, tau))
        corrected = np.linalg.eigvals(equivalent_matrix_corrected(A, B, K, h, tau))
        assert matched_distance(exact, corrected) < 1e-9


def test_printed_equivalent_matrix_is_wrong():
    """Eq. 5 as printed gives other eigenvalues, and wrong stability verdicts at many points."""
    rng = np.random.default_rng(43)
    spectra_differ = verdicts = wrong = 0
    for _ in range(30):
        A, B, K = random_system(rng)
        for _ in range(5):
            h = float(rng.uniform(0.05, 0.6))
            tau = float(rng.uniform(0.0, 1.0)) * h
            exact = np.linalg.eigvals(transition_matrix_static(A, B, K, h, tau))
            printed = np.linalg.eigvals(equivalent_matrix_printed(A, B, K, h, tau))
            spectra_differ += matched_distance(exact, printed) > 1e-6
            verdicts += 1
            wrong += (np.max(np.abs(exact)) < 1) != (np.max(np.abs(printed)) < 1)
    assert spectra_differ == verdicts  # never the right spectrum
    assert wrong >= 3  # and wrong stability verdicts (here about 4 % of random points; see docs/ncs.md)


def test_equivalent_matrix_rejects_singular_A_and_long_delay():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    with pytest.raises(ValueError, match="non-singular"):
        equivalent_matrix_corrected(A, [[0], [1]], [[1, 1]], 0.2, 0.1)
    with pytest.raises(ValueError, match="tau <= h"):
        equivalent_matrix_corrected(-np.eye(2), [[0], [1]], [[1, 1]], 0.2, 0.3)


# ----------------------------------------------------------------------------------------------
# the fast evaluator vs the straightforward per-point implementation
# ----------------------------------------------------------------------------------------------


def straightforward_rho(A, B, K, h, tau):
    """Per point: scipy expm for the Van Loan integrals (τ ≤ h only), then numpy eigvals."""
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = A, B
    Eh = scipy.linalg.expm(aug * h)
    Ea = scipy.linalg.expm(aug * (h - tau))
    Phi, Gh, G0 = Eh[:n, :n], Eh[:n, n:], Ea[:n, n:]
    G1 = Gh - G0  # ∫_{h−τ}^{h}
    M = np.block([[Phi - G0 @ K, G1], [-K, np.zeros((m, m))]])
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def test_fast_evaluator_matches_straightforward_on_a_grid():
    rng = np.random.default_rng(99)
    for _ in range(6):
        A, B, K = random_system(rng, n=int(rng.integers(4, 11)), m=int(rng.integers(1, 4)))
        ev = NcsEvaluator(A, B, K=K)
        assert ev.method == "modal", ev.method_reason
        hs = np.linspace(0.02, 0.8, 9)
        rs = np.linspace(0.0, 1.0, 11)
        fast = ev.rho_grid(hs, rs, relative=True)
        assert ev.n_eig_evals == hs.size * rs.size
        ref = np.array([[straightforward_rho(A, B, K, h, r * h) for r in rs] for h in hs])
        np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(fast < 1, ref < 1)
        # absolute τ beyond h (lifting) against the exact matrix
        ts = np.linspace(0.0, 1.2, 7)
        hs_abs = [0.2, 0.35, 0.5]
        fast_abs = ev.rho_grid(hs_abs, ts)
        ref_abs = np.array([[spectral_radius(transition_matrix_static(A, B, K, h, t)) for t in ts]
                            for h in hs_abs])
        np.testing.assert_allclose(fast_abs, ref_abs, rtol=1e-9, atol=1e-12)


def test_decoupled_modes_and_rank_deficient_controller_are_reduced_exactly():
    """Uncontrollable and unobservable modes (here: a lead-lag with equal time constants and a sensor
    state nobody reads) and a controller driving 3 inputs through 2 directions are removed from the
    eigenvalue problem; the full spectrum (deflated eigenvalues added back) must equal the exact one."""
    rng = np.random.default_rng(11)
    for trial in range(8):
        A0, B0, _ = random_system(rng, n=5, m=2, unstable=bool(trial % 2))
        n0 = A0.shape[0]
        # append 2 uncontrollable states (they drive the plant, nothing drives them) and 1 unobservable
        # state (driven by u, read by nobody)
        A = np.zeros((n0 + 3, n0 + 3))
        A[:n0, :n0] = A0
        A[n0:n0 + 2, n0:n0 + 2] = [[-5.0, 1.0], [-1.0, -5.0]]
        A[:n0, n0:n0 + 2] = rng.standard_normal((n0, 2))
        A[-1, -1] = -7.0 if trial % 3 else 0.8  # an unstable hidden mode must still be found
        B = np.zeros((n0 + 3, 3))
        B[:n0, :2] = B0
        B[:n0, 2] = B0 @ [0.4, -1.1]  # third input parallel to the first two
        B[-1] = rng.standard_normal(3)
        C = np.zeros((4, n0 + 3))
        C[:, : n0 + 2] = rng.standard_normal((4, n0 + 2))
        Ac, Bc = 0.8 * np.eye(2), 0.2 * rng.standard_normal((2, 4))
        W = rng.standard_normal((3, 2))  # 3 inputs in 2 directions
        Cc, Dc = W @ (0.3 * rng.standard_normal((2, 2))), W @ (0.2 * rng.standard_normal((2, 4)))
        ev = NcsEvaluator(A, B, C, controller=(Ac, Bc, Cc, Dc))
        assert ev.method == "modal"
        assert ev.n_decoupled == 3, ev.method_reason
        for h, tau in [(0.1, 0.0), (0.3, 0.12), (0.25, 0.25), (0.2, 0.47)]:
            full = np.linalg.eigvals(transition_matrix_dynamic(A, B, C, Ac, Bc, Cc, Dc, h, tau))
            got = ev.eigvals(h, tau)
            assert got.size == full.size
            # zeros of nilpotent Jordan blocks come out of eigvals as ~ε^(1/3): compare the rest
            assert matched_distance(got, full, floor=1e-4) < 1e-9
            assert ev.rho(h, tau) == pytest.approx(np.max(np.abs(full)), rel=1e-10)
            assert ev.transition_matrix(h, tau).shape[0] < full.size  # the problem solved is smaller


def test_fast_evaluator_dynamic_controller_and_callable_controller():
    rng = np.random.default_rng(5)
    A, B, _ = random_system(rng, n=6, m=2)
    C = rng.standard_normal((3, 6))
    Ac, Bc = 0.9 * np.eye(2), 0.3 * rng.standard_normal((2, 3))
    Cc, Dc = 0.3 * rng.standard_normal((2, 2)), 0.3 * rng.standard_normal((2, 3))
    ev = NcsEvaluator(A, B, C, controller=(Ac, Bc, Cc, Dc))
    ev_h = NcsEvaluator(A, B, C, controller=lambda h: (Ac, h * Bc, Cc, Dc))
    for h, tau in [(0.1, 0.0), (0.3, 0.2), (0.3, 0.3), (0.2, 0.5)]:
        ref = spectral_radius(transition_matrix_dynamic(A, B, C, Ac, Bc, Cc, Dc, h, tau))
        assert ev.rho(h, tau) == pytest.approx(ref, rel=1e-10)
        ref_h = spectral_radius(transition_matrix_dynamic(A, B, C, Ac, h * Bc, Cc, Dc, h, tau))
        assert ev_h.rho(h, tau) == pytest.approx(ref_h, rel=1e-10)
        assert ev.with_gain(1.7).rho(h, tau) == pytest.approx(
            spectral_radius(transition_matrix_dynamic(A, B, C, Ac, Bc, 1.7 * Cc, 1.7 * Dc, h, tau)), rel=1e-10)


def test_evaluator_static_gain_equals_dynamic_form_and_gain_scaling():
    rng = np.random.default_rng(6)
    A, B, K = random_system(rng, n=5, m=2)
    n, m = B.shape
    ev_s = NcsEvaluator(A, B, K=K)
    ev_d = NcsEvaluator(A, B, controller=(np.zeros((0, 0)), np.zeros((0, n)), np.zeros((m, 0)), -K))
    ev_2 = ev_s.with_gain(2.0)
    for h, tau in [(0.1, 0.05), (0.4, 0.4), (0.2, 0.7)]:
        assert ev_d.rho(h, tau) == pytest.approx(ev_s.rho(h, tau), rel=1e-12)
        assert ev_2.rho(h, tau) == pytest.approx(spectral_radius(transition_matrix_static(A, B, 2 * K, h, tau)),
                                                 rel=1e-10)


def test_ill_conditioned_modal_form_falls_back():
    A = np.array([[-1.0, 1e4], [0.0, -1.0 - 1e-9]])  # nearly defective
    with pytest.warns(ModalFallbackWarning, match="ill conditioned|defective"):
        ev = NcsEvaluator(A, [[0.0], [1.0]], K=[[0.0, 1e-4]])
    assert ev.method == "expm"
    with pytest.raises(ValueError, match="modal fast path impossible"):
        NcsEvaluator(A, [[0.0], [1.0]], K=[[0.0, 1e-4]], method="modal")


def test_dominant_eigenvalue_and_spectral_radius():
    M = np.array([[0.0, -0.9], [0.9, 0.0]])  # ±0.9i
    assert spectral_radius(M) == pytest.approx(0.9)
    assert dominant_eigenvalue(M) == pytest.approx(0.9j)
    assert dominant_eigenvalue(np.diag([0.5, -1.2, 1.0])) == pytest.approx(-1.2)
    ev = NcsEvaluator([[0.0]], [[1.0]], K=[[3.0]])  # x_{k+1} = (1 − 3h) x_k at τ = 0
    assert ev.dominant(0.5, 0.0) == pytest.approx(-0.5)
    assert isinstance(ev.dominant(0.5, 0.0), complex)


@pytest.mark.parametrize("h, tau", [(0.0, 0.1), (-0.1, 0.0), (0.1, -1e-3), (math.nan, 0.1), (0.1, math.inf)])
def test_bad_h_tau_rejected(h, tau):
    A, B, K = -np.eye(2), np.ones((2, 1)), np.ones((1, 2))
    with pytest.raises(ValueError):
        transition_matrix_static(A, B, K, h, tau)
    with pytest.raises(ValueError):
        NcsEvaluator(A, B, K=K).rho(h, tau)


def test_bad_matrices_rejected():
    with pytest.raises(ValueError, match="K has shape"):
        transition_matrix_static(-np.eye(2), np.ones((2, 1)), np.ones((2, 2)), 0.1, 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        NcsEvaluator([[math.nan]], [[1.0]], K=[[1.0]])
    with pytest.raises(ValueError, match="exactly one"):
        NcsEvaluator([[-1.0]], [[1.0]])


def test_threads_do_not_change_results():
    rng = np.random.default_rng(12)
    A, B, K = random_system(rng, n=8, m=3)
    hs, rs = np.linspace(0.05, 0.5, 4), np.linspace(0, 1, 33)
    a = NcsEvaluator(A, B, K=K, threads=1).rho_grid(hs, rs, relative=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        b = NcsEvaluator(A, B, K=K, threads=2).rho_grid(hs, rs, relative=True)
    np.testing.assert_allclose(a, b, rtol=1e-14, atol=0)
