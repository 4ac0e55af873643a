"""Networked microgrids (sim_plant.networked, analysis.large_ncs), the descriptor operator, mgncs boundary and its
Dask distribution (issue 13 items 1, 3, 4). References: the built-in model and power flow, central finite
differences of the nonlinear DAE, dense matrices, `compute_region`."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import scipy.sparse as sp

from analysis.boundary import BoundarySettings, trace_boundary, write_boundary_outputs
from analysis.large_ncs import networked_ncs
from analysis.matrix_free import DescriptorOperator
from analysis.microgrid_ncs import build_microgrid_ncs
from analysis.region import compute_region
from sim_plant.networked import NetworkedMicrogrids, NetworkSpec, build_networked, state_count
from sim_plant.powerflow import solve_power_flow

POINTS = [(0.43, 0.31), (0.2, 0.5), (0.6, 0.1), (0.1, 0.0), (0.3, 0.3)]  # τ > h and τ = h included


@pytest.fixture(scope="module")
def builtin():
    return build_microgrid_ncs()


def test_one_copy_is_the_builtin_model(builtin):
    net, d = build_networked(NetworkSpec(n_microgrids=1), reference="machine")
    pf = solve_power_flow(net.cases[0], net.topologies[0])
    assert np.max(np.abs(net.pf.v - pf.v)) < 1e-10
    A, B, C = d.dense()
    ref = builtin.lin
    assert np.max(np.abs(A - ref.A)) <= 1e-12 * np.max(np.abs(ref.A))
    assert np.array_equal(B, ref.B)
    assert np.max(np.abs(C[:-1] - ref.C)) <= 1e-10 * np.max(np.abs(ref.C))  # the last row: p_tie (no ties)
    assert d.n == ref.A.shape[0] == state_count(1)
    ev_ref = builtin.evaluator("exact")
    for reference in ("machine", "coi"):
        ev = networked_ncs(NetworkSpec(n_microgrids=1), reference=reference).evaluator()
        for h, tau in POINTS:
            assert abs(ev.rho(h, tau) - ev_ref.rho(h, tau)) < 1e-10


def test_networked_power_flow_and_operating_point():
    spec = NetworkSpec(n_microgrids=4, topology="ring", load_spread=0.2, seed=3)
    net, d = build_networked(spec)
    pf = net.pf
    x, y, u = net.stacked()
    f, g = net.residual(x, y, u)
    assert np.max(np.abs(f)) < 1e-9 and np.max(np.abs(g)) < 1e-9  # an equilibrium of the whole DAE
    pcc = np.arange(4) * net.nb + net.pcc_local
    assert np.allclose(np.abs(pf.v[pcc]), 1.0, atol=1e-10)  # one MGC per copy: every PCC at 1 p.u.
    assert abs(np.angle(pf.v[pcc[0]])) < 1e-12
    assert len(net.ties) == 4
    export = np.zeros(4)  # the schedule: copies 1..3 export +x, -x, +x p.u.
    for (a, b), p_ab in zip(net.ties, pf.tie_p_pu, strict=True):
        i, j = a * net.nb + net.tie_bus_local, b * net.nb + net.tie_bus_local
        export[a] += p_ab
        export[b] += (pf.v[j] * np.conj(net.y_tie_pu * (pf.v[j] - pf.v[i]))).real
    x_pu = spec.tie_export_pu
    assert x_pu > 0 and np.max(np.abs(export[:3] - [x_pu, -x_pu, x_pu])) < 1e-9
    assert abs(export.sum()) < 1e-2  # the 4th copy takes the rest: minus the tie losses
    assert np.ptp(pf.p_ratio) > 0.05 and pf.iterations >= 2  # the copies' dispatches differ; Newton did work
    assert d.n == state_count(4) == 4 * 35 - 1
    assert len(d.state_names) == d.n and "omega_G2_mg3" in d.state_names
    assert NetworkSpec(n_microgrids=4, topology="chain").tie_pairs() == [(0, 1), (1, 2), (2, 3)]


def test_single_mgc_power_flow():
    net = NetworkedMicrogrids(NetworkSpec(n_microgrids=3, mgc="single", load_spread=0.2))
    pf = net.solve_power_flow()
    net.initialise()
    f, g = net.residual(*net.stacked())
    assert np.max(np.abs(f)) < 1e-9 and np.max(np.abs(g)) < 1e-9
    assert np.ptp(pf.p_ratio) == 0.0 and np.ptp(pf.q_ratio) == 0.0  # dispatch by rating over all copies
    assert abs(abs(pf.v[net.pcc_local]) - 1.0) < 1e-10 and np.max(np.abs(pf.tie_p_pu)) > 1e-3


def test_sparse_jacobians_against_finite_differences():
    net = NetworkedMicrogrids(NetworkSpec(n_microgrids=3, load_spread=0.2))
    net.solve_power_flow()
    net.initialise()
    J = net.jacobians()
    x, y, u = net.stacked()
    eps = 1e-6

    def fd(which: int, k: int):
        z = [x.copy(), y.copy(), u.copy()]
        z[which][k] += eps
        fp, gp = net.residual(*z)
        z[which][k] -= 2 * eps
        fm, gm = net.residual(*z)
        return (fp - fm) / (2 * eps), (gp - gm) / (2 * eps)

    rng = np.random.default_rng(0)
    for which, (fn, gn) in enumerate((("Fx", "Gx"), ("Fy", "Gy"), ("Fu", None))):
        size = (x, y, u)[which].size
        for k in rng.choice(size, min(25, size), replace=False):
            df, dg = fd(which, int(k))
            col_f = J[fn][:, [k]].toarray().ravel()
            assert np.max(np.abs(col_f - df)) <= 1e-6 * max(1.0, np.max(np.abs(df))), (fn, k)
            if gn is not None:
                col_g = J[gn][:, [k]].toarray().ravel()
                assert np.max(np.abs(col_g - dg)) <= 1e-6 * max(1.0, np.max(np.abs(dg))), (gn, k)


def test_descriptor_operator_against_dense():
    rng = np.random.default_rng(1)
    n, ny = 40, 25
    Fx = sp.random_array((n, n), density=0.1, rng=rng) - 3 * sp.eye_array(n)
    Fy = sp.random_array((n, ny), density=0.1, rng=rng)
    Gx = sp.random_array((ny, n), density=0.1, rng=rng)
    Gy = sp.random_array((ny, ny), density=0.1, rng=rng) + 4 * sp.eye_array(ny)
    U, W = rng.standard_normal((n, 1)), rng.standard_normal((n, 1))
    op = DescriptorOperator(Fx, Fy, Gx, Gy, low_rank=(U, W))
    A = Fx.toarray() - Fy.toarray() @ np.linalg.solve(Gy.toarray(), Gx.toarray()) - U @ W.T
    v = rng.standard_normal(n)
    assert np.allclose(op @ v, A @ v, rtol=1e-13, atol=1e-13)
    assert np.allclose(op.T @ v, A.T @ v, rtol=1e-13, atol=1e-13)
    assert np.allclose(op.toarray(), A, rtol=1e-13, atol=1e-13)
    assert np.allclose(op.diagonal(), np.diag(A), rtol=1e-13, atol=1e-13)
    assert np.allclose(op.column_abs_sums(), np.abs(A).sum(axis=0), rtol=1e-13, atol=1e-13)


def test_matrix_free_networked_against_dense():
    large = networked_ncs(NetworkSpec(n_microgrids=2, load_spread=0.2))
    dense = large.evaluator(dense_below=10**6)
    mf = large.evaluator(dense_below=0)
    assert dense.method == "dense" and mf.method == "matrix-free"
    for h, tau in ((0.1, 0.15),):  # τ > h; a small h keeps expm_multiply cheap (its cost grows as h·‖A‖)
        d = mf.rho_details(h, tau)
        r = dense.rho(h, tau)
        assert abs(d.rho - r) <= 1e-8 * r
        assert d.residual < 1e-9  # large_ncs: shift-and-invert without refinement (docs/ncs.md)


def _builtin_region_rows(builtin, hs, tol):
    res = compute_region(builtin.evaluator("exact"), hs, np.linspace(0.0, 1.0, 41), progress=False, tol_s=tol)
    rows = {}
    for b in res.boundary:
        rows.setdefault(round(b["h_s"], 12), []).append((b["tau_low_s"], b["tau_high_s"], b["low_at_grid_edge"],
                                                          b["high_at_grid_edge"]))
    return rows


def test_boundary_agrees_with_region_on_the_builtin_case(builtin):
    hs = np.linspace(0.1, 0.6, 6)
    tol = 1e-5
    ref = _builtin_region_rows(builtin, hs, tol)
    got = trace_boundary({"kind": "case"}, hs, BoundarySettings(tau_max_s=1.0, n_scan=21, tol_s=tol), progress=False)
    worst = 0.0
    for r in got.rows:
        want = ref[round(r["h_s"], 12)]
        assert len(r["intervals"]) == len(want)
        for (lo, hi, le, he), (wlo, whi, wle, whe) in zip(r["intervals"], want, strict=True):
            assert (le, he) == (wle, whe)
            worst = max(worst, abs(lo - wlo), abs(hi - whi))
    assert worst < 1e-4
    assert any(len(r["intervals"]) == 2 for r in got.rows) or any(not r["intervals"][0][2] for r in got.rows)


def test_boundary_on_dask_two_workers_equals_one_worker(tmp_path):
    hs = np.linspace(0.2, 0.5, 4)
    st = BoundarySettings(tau_max_s=0.8, n_scan=9, tol_s=1e-4)
    # two networked copies (n = 69, the dense path: the matrix-free one costs seconds per point)
    source = {"kind": "large", "spec": {"n_microgrids": 2}, "tie_bias_pu": None}
    csvs = []
    for workers in (1, 2):
        res = trace_boundary(source, hs, st, workers=workers, progress=False)
        assert res.engine["workers"] == workers
        write_boundary_outputs(res, tmp_path / f"w{workers}", plot=False)
        csvs.append((tmp_path / f"w{workers}" / "boundary.csv").read_text())
    assert csvs[0] == csvs[1]
    rows = list(csv.DictReader(csvs[0].splitlines()))
    assert {float(r["h_s"]) for r in rows} == set(hs.tolist())
    assert any(r["tau_upper_s"] and r["upper_at_edge"] == "0" for r in rows)  # a refined boundary, not only edges


def test_boundary_command_files_and_errors(tmp_path, capsys):
    from analysis.cli import main

    assert main(["boundary", "--h", "0.2:0.5:3", "--tau-scan", "9", "--out", str(tmp_path / "b")]) == 0
    for name in ("boundary.csv", "boundary.json", "boundary.png"):
        assert (tmp_path / "b" / name).stat().st_size > 0
    assert main(["boundary", "--h", "0.5:0.2:3", "--out", str(tmp_path / "c")]) == 2
    assert "--h" in capsys.readouterr().err
    assert main(["boundary", "--large", "2", "--tie", "1", "--out", str(tmp_path / "c")]) == 2
    assert "--tie" in capsys.readouterr().err
    assert main(["boundary", "--large", "0", "--out", str(tmp_path / "c")]) == 2
