"""mgncs montecarlo (analysis.montecarlo): seeds, the estimate and its interval, the link's distribution for the
mean-square analysis, bad input, and the acceptance of issue 11 item 5: the runs on a real dask.distributed
LocalCluster of processes give exactly (==) the numbers of one worker, with no worker process left behind,
also after Ctrl-C.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace

import numpy as np
import psutil
import pytest

from analysis import montecarlo as mc
from analysis.cli import main
from analysis.scenario import load_scenario
from controllers.network_model import LegConfig, LinkConfig


def _children() -> set[int]:
    """Live child processes of this one, without multiprocessing's resource tracker (it lives as long as we do,
    whatever the cluster does)."""
    out = set()
    for p in psutil.Process().children(recursive=True):
        try:
            if p.status() != psutil.STATUS_ZOMBIE and "resource_tracker" not in " ".join(p.cmdline()):
                out.add(p.pid)
        except psutil.NoSuchProcess:
            pass
    return out


def _wait_gone(pids: set[int], timeout_s: float = 10.0) -> set[int]:
    t_end = time.monotonic() + timeout_s
    alive = set(pids)
    while alive and time.monotonic() < t_end:
        alive = {p for p in alive if _alive(p)}
        time.sleep(0.1)
    return alive


def _alive(pid: int) -> bool:
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


# --- seeds ------------------------------------------------------------------------------------------------
def test_run_seeds_depend_on_the_base_seed_and_the_index_only():
    a = [mc.run_seed(7, i) for i in range(50)]
    assert a == [mc.run_seed(7, i) for i in range(50)]
    assert a[10:20] == [mc.run_seed(7, i) for i in range(10, 20)]  # not on how many runs or which come first
    assert len(set(a)) == 50 and all(0 <= s < 2**32 for s in a)
    assert a != [mc.run_seed(8, i) for i in range(50)]
    # a seed reaches every phase's link (that is where the random streams come from)
    sc = load_scenario("latency_step_h040")
    seeded = mc.with_seed(sc, 123)
    assert seeded.seed == 123 and all(ph.link.seed == 123 for ph in seeded.phases)


def test_the_run_is_the_free_response_of_the_last_phase():
    sc, changes = mc.montecarlo_scenario(load_scenario("latency_step_h040"), 80.0, 1e-2)
    assert sc.duration_s == 80.0 and sc.events == () and len(sc.phases) == 2
    (kick,) = sc.perturbations
    assert (kick.at_s, kick.delta_f_pu, kick.delta_v_pu) == (50.0, 1e-2, 1e-2)
    assert changes["perturbations_dropped"] == ["integrator_kick at 50 s"]
    sc, changes = mc.montecarlo_scenario(load_scenario("restoration"), 30.0, 1e-3)
    assert changes["events_dropped"] == ["restore_671 at 300 s", "restore_675 at 600 s"]
    assert sc.perturbations[0].at_s == 0.0


# --- the estimate --------------------------------------------------------------------------------------------
def _synthetic(lam=-0.2, n=200, sigma=0.3, seed=1):
    """||x_i(t_k)||² = exp(lam t) * Z_i with log Z_i ~ N(0, sigma²): E = exp(lam t + sigma²/2), rate lam."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, 100, 0.5)
    z = np.exp(rng.normal(0.0, sigma, size=(n, 1)) + rng.normal(0.0, 0.05, size=(n, t.size)))
    return t, np.exp(lam * t)[None, :] * z


def test_estimate_finds_a_known_rate_inside_its_interval_and_is_reproducible():
    t, S = _synthetic()
    a = mc.estimate(t, S, 0.0, 0.5, base_seed=3, bootstrap=400)
    b = mc.estimate(t, S.copy(), 0.0, 0.5, base_seed=3, bootstrap=400)
    assert a["growth_rate_per_s"] == b["growth_rate_per_s"] and a["ci_per_s"] == b["ci_per_s"]
    lo, hi = a["ci_per_s"]
    assert lo < -0.2 < hi and hi - lo < 0.01
    dlo, dhi = a["delta_method_ci_per_s"]
    assert abs((dhi - dlo) - (hi - lo)) < 0.5 * (hi - lo)  # the two intervals agree in width
    assert a["rho2_per_step"] == pytest.approx(math.exp(-0.2 * 0.5), rel=1e-3)
    assert a["almost_sure_rate_per_s"] == pytest.approx(-0.2, abs=2e-3)
    assert a["effective_runs_min"] > 0.8 * 200 and a["heavy_tail_warning"] == ""
    # a spread of log ||x||² that grows with t: the mean rests on a few runs, and the estimate says so
    rng = np.random.default_rng(2)
    heavy = np.exp(-0.2 * t)[None, :] * np.exp(rng.normal(0.0, 1.0, size=(200, 1)) * np.sqrt(t)[None, :])
    h = mc.estimate(t, heavy, 50.0, 0.5, base_seed=3, bootstrap=50)
    assert h["effective_runs_min"] < 10 and "rare runs" in h["heavy_tail_warning"]
    # another bootstrap seed moves the interval a little, not the estimate
    c = mc.estimate(t, S, 0.0, 0.5, base_seed=4, bootstrap=400)
    assert c["growth_rate_per_s"] == a["growth_rate_per_s"] and c["ci_per_s"] != a["ci_per_s"]


def test_fit_window_stops_at_the_noise_floor_and_at_a_divergence():
    t = np.arange(0.0, 10.0, 1.0)
    m = np.exp(-4.0 * t)
    win, note = mc.fit_window(t, m, 2.0, 1e-12)
    assert list(win) == [2, 3, 4, 5, 6] and "noise floor" in note
    m2 = np.exp(0.1 * t)
    m2[7:] = np.inf
    win, note = mc.fit_window(t, m2, 0.0, 1e-12)
    assert win[-1] == 6 and "diverged" in note
    S = np.vstack([np.exp(-0.1 * t), np.where(t < 5, np.exp(-0.1 * t), np.inf)])
    est = mc.estimate(t, S, 4.0, 1.0, 0, bootstrap=20)
    assert est["growth_rate_per_s"] is None and "usable samples" in est["reason"]


# --- the link for the mean-square analysis -------------------------------------------------------------------
def test_total_delay_distribution_and_loss_of_a_link():
    pytest.importorskip("analysis.mean_square")
    link = LinkConfig(up=LegConfig(delay_s=0.05), down=LegConfig(delay_kind="normal", delay_s=0.26, delay_std_s=0.031))
    dist, notes = mc.total_delay_distribution(link, 0.43)
    assert dist.kind == "normal" and dist.mean_s == pytest.approx(0.31, abs=1e-9)
    dist, _ = mc.total_delay_distribution(LinkConfig(down=LegConfig(delay_s=0.2, jitter_s=0.1)), 0.43)
    assert dist.kind == "uniform" and dist.mean_s == pytest.approx(0.25, abs=1e-12)
    assert dist.delays_s.min() >= 0.2 - 1e-12 and dist.delays_s.max() <= 0.3 + 1e-12
    dist, _ = mc.total_delay_distribution(LinkConfig(down=LegConfig(delay_s=0.3)), 0.43)
    assert dist.kind == "constant" and dist.mean_s == 0.3
    both = LinkConfig(up=LegConfig(delay_kind="uniform", delay_min_s=0, delay_max_s=0.1),
                      down=LegConfig(delay_kind="normal", delay_s=0.2, delay_std_s=0.02))
    with pytest.raises(mc.NotComparable, match="both legs"):
        mc.total_delay_distribution(both, 0.43)
    loss, notes = mc.link_loss_model(LinkConfig(down=LegConfig(loss_probability=0.1)))
    assert (loss.kind, loss.p, loss.leg) == ("bernoulli", 0.1, "downlink") and notes
    with pytest.raises(mc.NotComparable, match="different loss"):
        mc.link_loss_model(LinkConfig(up=LegConfig(loss_probability=0.1), down=LegConfig(loss_probability=0.2)))
    sc = load_scenario("restoration")
    ref = mc.mean_square_reference(replace(sc, phases=(replace(sc.phases[0], link=both),)), 0.43)
    assert ref == {"available": False, "reason": ref["reason"]} and "both legs" in ref["reason"]


# --- bad input: exit 2, the option named, in a few seconds ------------------------------------------------------
@pytest.mark.parametrize("argv, words", [
    (["--runs", "0"], ["--runs", "0"]),
    (["--duration", "-5"], ["--duration"]),
    (["--workers", "0"], ["--workers"]),
    (["--bootstrap", "3"], ["--bootstrap"]),
    (["--duration", "10", "--fit-from", "20"], ["--fit-from"]),
    (["--duration", "0.5"], ["--duration"]),
], ids=["runs-0", "negative-duration", "workers-0", "few-resamples", "fit-after-end", "too-short"])
def test_bad_options_are_refused_naming_the_option(argv, words, tmp_path, capsys):
    t0 = time.monotonic()
    assert main(["montecarlo", "restoration", *argv, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert time.monotonic() - t0 < 5 and not (tmp_path / "o").exists()


def test_an_unknown_scenario_is_refused(tmp_path, capsys):
    assert main(["montecarlo", "no_such_scenario", "--out", str(tmp_path / "o")]) == 2
    assert "no_such_scenario" in capsys.readouterr().err


def test_an_unreachable_scheduler_is_refused_within_the_timeout(tmp_path, capsys):
    before = _children()
    t0 = time.monotonic()
    rc = main(["montecarlo", "restoration", "--runs", "2", "--duration", "5", "--no-rho2", "--scheduler",
               "tcp://127.0.0.1:1", "--connect-timeout", "2", "--out", str(tmp_path / "o")])
    wall = time.monotonic() - t0
    err = capsys.readouterr().err
    assert rc == 2 and "--scheduler tcp://127.0.0.1:1" in err and "cannot connect within 2 s" in err, err
    assert wall < 8, wall
    assert _children() <= before


# --- the acceptance: a real dask.distributed LocalCluster, 2 workers == 1 worker --------------------------------
@pytest.mark.slow
def test_local_cluster_with_two_workers_gives_exactly_the_numbers_of_one(tmp_path, capsys):
    from dask.distributed import Client, LocalCluster

    before = _children()
    settings = mc.MonteCarloSettings(runs=5, duration_s=12.0, bootstrap=200, rho2=False)
    sc = load_scenario("restoration")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=":0") as cluster, Client(cluster, set_as_default=False) as client:
        workers = _children() - before
        assert len(client.scheduler_info()["workers"]) == 2 and len(workers) >= 2
        two = mc.run_montecarlo(sc, settings, client=client, progress=False)
    assert not _wait_gone(workers), "worker processes left behind"
    assert two["engine"]["workers"] == 2
    # the command, on its own local cluster of one worker
    out = tmp_path / "one"
    assert main(["montecarlo", "restoration", "--runs", "5", "--duration", "12", "--bootstrap", "200", "--no-rho2",
                 "--workers", "1", "--no-progress", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "5 runs on 1 Dask worker(s)" in printed and "growth rate of E||x||^2" in printed
    one = json.loads((out / "montecarlo.json").read_text())
    assert one["engine"]["workers"] == 1
    assert mc.numbers(one) == mc.numbers(two)  # exactly: every number, every run
    est = one["estimate"]
    assert est["growth_rate_per_s"] < 0 and est["ci_per_s"][0] <= est["growth_rate_per_s"] <= est["ci_per_s"][1]
    assert [r["run"] for r in one["per_run"]] == list(range(5))
    assert [r["seed"] for r in one["per_run"]] == [mc.run_seed(7, i) for i in range(5)]
    assert one["deterministic"]["available"] and one["deterministic"]["rho"] == pytest.approx(0.9693, abs=1e-3)
    lines = (out / "montecarlo.csv").read_text().splitlines()
    assert lines[0] == "t_s,mean_sq,band_lo,band_hi,finite_runs,in_fit,fit_sq" and len(lines) == 1 + 28
    assert (out / "montecarlo.png").stat().st_size > 10_000
    assert not _wait_gone(_children() - before), "worker processes left behind by the command"


@pytest.mark.slow
def test_ctrl_c_closes_the_local_cluster(tmp_path):
    """Ctrl-C at a terminal (SIGINT to the whole process group) in the middle of the runs: exit 130, one line
    on stderr, and no worker process left."""
    cmd = [sys.executable, "-m", "analysis.cli", "montecarlo", "restoration", "--runs", "40", "--duration", "20",
           "--workers", "2", "--no-rho2", "--out", str(tmp_path / "o")]
    # SIGINT at its default in the child, as at a terminal: a test run started in the background of a
    # non-interactive shell has it ignored, and the child would inherit that
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"},
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        line = p.stderr.readline()  # the first progress line: the cluster is up and runs are going
        assert line.startswith("montecarlo: "), line
        kids = {c.pid for c in psutil.Process(p.pid).children(recursive=True)}
        assert len(kids) >= 2
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 130, err
    assert "interrupted" in err and "Traceback" not in err, err
    assert not _wait_gone(kids), "worker processes left behind"
    assert not (tmp_path / "o" / "montecarlo.json").exists()
