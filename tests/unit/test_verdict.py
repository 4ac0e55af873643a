"""Verdict rule and the simulate command, against the analyser's spectral radius (not hard-coded)."""

import json

import numpy as np
import pytest

from analysis.cli import main
from analysis.microgrid_ncs import build_microgrid_ncs
from analysis.verdict import VerdictRule, growth_verdict, settling_time_s


def test_growth_rule_on_synthetic_signals():
    t = np.linspace(0, 100, 10001)
    decaying = 1 + 1e-3 * np.exp(-0.05 * t) * np.sin(5 * t)
    growing = 1 + 1e-5 * np.exp(0.05 * t) * np.sin(5 * t)
    limit_cycle = 1 + 0.05 * np.sin(5 * t)
    flat = np.ones_like(t)
    assert growth_verdict(t, decaying, flat, 0.0)["stable"]
    g = growth_verdict(t, growing, flat, 0.0)
    assert not g["stable"] and g["sigma_per_s"] == pytest.approx(0.05, rel=0.1)
    assert not growth_verdict(t, flat, limit_cycle, 0.0)["stable"]
    assert not growth_verdict(t, flat, flat, 0.0, diverged_at_s=42.0)["stable"]
    assert growth_verdict(t, flat, flat, 0.0, rule=VerdictRule(floor_pu=1e-9))["stable"]


def test_settling_time():
    t = np.linspace(0, 60, 6001)
    f = 1 + 0.01 * np.exp(-t / 5)  # within 1e-3 once exp(-t/5) < 0.1: t > 5 ln 10
    s = settling_time_s(t, f, np.ones_like(t), 0.0, 60.0, 1e-3)
    assert s == pytest.approx(5 * np.log(10), abs=0.02)
    assert settling_time_s(t, 1 + 0.01 * np.sin(t), np.ones_like(t), 0.0, 60.0) is None


@pytest.mark.slow
def test_simulate_command_verdicts_follow_the_analyser(tmp_path):
    import yaml

    ev = build_microgrid_ncs().evaluator("exact")
    h = 0.3
    taus = np.linspace(0.0, 0.6, 121)
    rho = ev.rho_row(h, taus)
    stable_tau = float(taus[np.argmin(rho)])
    unstable_tau = float(taus[np.argmax(rho)])
    assert rho.min() < 0.99 and rho.max() > 1.02  # the two points are well inside and outside
    verdicts = {}
    for label, tau in (("stable", stable_tau), ("unstable", unstable_tau)):
        f = tmp_path / f"{label}.yaml"
        f.write_text(yaml.safe_dump({
            "name": label, "duration_s": 60.0, "cyber": {"h_s": h, "down": {"delay_s": tau}},
            "perturbations": [{"at_s": 0.0, "kind": "integrator_kick", "delta_f_pu": 1e-4, "delta_v_pu": 1e-4}]}))
        out = tmp_path / label
        assert main(["simulate", str(f), "--out", str(out)]) == 0
        summary = json.loads((out / "summary.json").read_text())
        verdicts[label] = summary["verdict"]
        for name in ("timeseries.csv", "samples.csv", "pcc.png", "powers.png", "scenario.json"):
            assert (out / name).stat().st_size > 0
        assert summary["cyber"]["achieved_delay_s"]["mean"] == pytest.approx(tau, abs=1e-12)
    assert verdicts == {"stable": "stable", "unstable": "unstable"}
