"""Hybrid simulator: event timing against the analyser's discrete map, network statistics, scenarios."""

import math

import numpy as np
import pytest
import yaml

from analysis.hybrid import HybridSimulation, LinearPlant, lifted_reference
from analysis.scenario import ScenarioError, builtin_scenarios, load_scenario, parse_scenario
from controllers.control_law import control_params_from_case
from controllers.network_model import CyberLink, DosWindow, Leg, LegConfig, LinkConfig
from sim_plant.case import load_case
from sim_plant.linearize import linearize
from sim_plant.model import PlantModel


@pytest.fixture(scope="module")
def plant():
    case = load_case()
    m = PlantModel(case)
    op = m.initialise()
    lin = linearize(m, op)
    return m, lin, control_params_from_case(case, op.u, lin.y0)


def _scenario(h, tau, n_samples, up=0.0):
    return parse_scenario({
        "name": "t", "duration_s": h * n_samples + 1e-9,
        "cyber": {"h_s": h, "up": {"delay_s": up}, "down": {"delay_s": tau - up}},
        "perturbations": [{"at_s": 0, "kind": "integrator_kick", "delta_f_pu": 1e-3, "delta_v_pu": -2e-3}]})


@pytest.mark.parametrize("h, tau, up", [(0.3, 0.0, 0.0), (0.3, 0.12, 0.05), (0.2, 0.2, 0.0), (0.2, 0.35, 0.1),
                                        (0.25, 0.61, 0.3)])
def test_inputs_switch_exactly_at_kh_plus_tau(plant, h, tau, up):
    """With a linear plant, x(kh) of the event simulator equals the lifted transition map of the analyser
    (which assumes the input computed at kh acts from kh + tau), for tau below, at and above h."""
    m, lin, params = plant
    sim = HybridSimulation(_scenario(h, tau, 25, up), LinearPlant(lin), params, m.output_names, m.input_names)
    xs = []
    on_sample = sim._on_sample

    def record(t, payload):
        if payload[0] == sim._phase_gen:
            xs.append(sim.plant.x.copy())
        on_sample(t, payload)

    sim._on_sample = record
    assert sim.run(None) is None
    ref, _ = lifted_reference(lin, params, h, tau, len(xs) - 1, xi0=(1e-3, -2e-3))
    assert len(xs) == 26
    assert np.max(np.abs(np.array(xs) - ref)) <= 1e-9 * np.max(np.abs(ref))
    # and every command was applied exactly tau after its sample
    delays = [t - s.sampled_s for s in sim.samples.values() for t in s.applied_s.values()]
    assert np.allclose(delays, tau, atol=1e-12)


def test_leg_statistics_match_the_configured_distributions():
    n = 20000
    leg = Leg("up/G1", LegConfig(delay_kind="normal", delay_s=0.31, delay_std_s=0.031, jitter_s=0.01,
                                 loss_probability=0.05), seed=3)
    out = [leg.transit(float(i)) for i in range(n)]
    delays = np.array([d - i for i, d in enumerate(out) if d is not None])
    lost = sum(d is None for d in out)
    # normal(0.31, 0.031) + uniform(0, 0.01): mean 0.315, variance 0.031^2 + 0.01^2 / 12
    assert delays.mean() == pytest.approx(0.315, abs=4 * math.sqrt(0.031**2 / n) + 1e-4)
    assert delays.std() == pytest.approx(math.sqrt(0.031**2 + 0.01**2 / 12), rel=0.03)
    assert lost / n == pytest.approx(0.05, abs=4 * math.sqrt(0.05 * 0.95 / n))
    assert leg.stats.sent == n and leg.stats.delivered + leg.stats.lost == n
    u = Leg("down/G2", LegConfig(delay_kind="uniform", delay_min_s=0.1, delay_max_s=0.3), seed=1)
    d = np.array([u.transit(0.0) for _ in range(n)])
    assert d.min() >= 0.1 and d.max() <= 0.3 and d.mean() == pytest.approx(0.2, abs=3e-3)
    tr = Leg("down/G3", LegConfig(delay_kind="trace", trace_s=(0.1, 0.2, 0.3)))
    assert [tr.transit(1.0) - 1.0 for _ in range(4)] == pytest.approx([0.1, 0.2, 0.3, 0.1])


def test_truncated_normal_never_negative_and_dos_windows():
    leg = Leg("x", LegConfig(delay_kind="normal", delay_s=0.01, delay_std_s=0.05,
                             dos=(DosWindow(10.0, 20.0, extra_delay_s=1.0), DosWindow(30.0, 40.0, loss=True))))
    before = [leg.transit(5.0) - 5.0 for _ in range(500)]
    during = [leg.transit(15.0) - 15.0 for _ in range(500)]
    blackout = [leg.transit(35.0) for _ in range(50)]
    assert min(before) >= 0.0
    assert min(during) >= 1.0
    assert all(b is None for b in blackout) and leg.stats.lost_dos == 50


def test_links_are_deterministic_per_seed_and_independent_of_order():
    cfg = LinkConfig(up=LegConfig(delay_kind="normal", delay_s=0.1, delay_std_s=0.02),
                     down=LegConfig(delay_kind="uniform", delay_min_s=0.0, delay_max_s=0.1), seed=42)
    a, b = CyberLink(cfg, ["PCC", "G1"]), CyberLink(cfg, ["PCC", "G1"])
    seq_a = [a.up["PCC"].transit(t) for t in range(10)] + [a.up["G1"].transit(t) for t in range(10)]
    seq_b_g1 = [b.up["G1"].transit(t) for t in range(10)]
    seq_b_pcc = [b.up["PCC"].transit(t) for t in range(10)]
    assert seq_a == seq_b_pcc + seq_b_g1
    c = CyberLink(LinkConfig(up=cfg.up, down=cfg.down, seed=43), ["PCC", "G1"])
    assert [c.up["PCC"].transit(t) for t in range(10)] != seq_b_pcc


def test_lost_reports_use_the_deadline_and_lost_commands_are_counted(plant):
    m, lin, params = plant
    sc = parse_scenario({"name": "lossy", "duration_s": 30.0, "seed": 5,
                         "cyber": {"h_s": 0.2, "up": {"loss_probability": 0.2}, "down": {"loss_probability": 0.1}}})
    sim = HybridSimulation(sc, LinearPlant(lin), params, m.output_names, m.input_names)
    assert sim.run(None) is None
    stats = sim.link.stats()
    assert stats["up"]["lost"] > 0 and stats["down"]["lost"] > 0
    assert stats["up"]["sent"] == stats["up"]["delivered"] + stats["up"]["lost"]
    assert sim.counters["incomplete_samples"] > 0
    applied = sum(len(s.applied_s) for s in sim.samples.values())
    assert applied == sim.counters["commands_applied"] == stats["down"]["delivered"] - sim.counters["stale_commands"]


def test_builtin_scenarios_load():
    names = builtin_scenarios()
    for expected in ("restoration", "latency_step_h040", "latency_step_h060", "heavy_load", "fault_recloser"):
        assert expected in names
    sc = load_scenario("restoration")
    assert sc.phases[0].h_s == 0.43 and sc.phases[0].link.nominal_total_delay_s == pytest.approx(0.31)
    assert [e.event for e in sc.events] == ["restore_671", "restore_675"]


BAD = [
    ({"duration_s": 10, "cyber": {"h_s": 0.1}}, "name", "missing required field"),
    ({"name": "x", "duration_s": -1, "cyber": {"h_s": 0.1}}, "duration_s", "must be > 0"),
    ({"name": "x", "duration_s": 10, "cyber": {"h_s": 0}}, "cyber[0].h_s", "must be > 0"),
    ({"name": "x", "duration_s": 10, "cyber": {"h_s": 0.1, "down": {"delay_s": -0.1}}}, "cyber[0].down.delay_s",
     "must be >= 0"),
    ({"name": "x", "duration_s": 10, "cyber": {"h_s": 0.1, "up": {"delay_kind": "pareto"}}},
     "cyber[0].up.delay_kind", "unknown delay kind"),
    ({"name": "x", "duration_s": 10, "cyber": {"h_s": 0.1, "up": {"loss_probability": 1.5}}},
     "cyber[0].up.loss_probability", "must be in [0, 1]"),
    ({"name": "x", "duration_s": 10, "cyber": {"h_s": 0.1}, "events": [{"at_s": 20, "event": "restore_671"}]},
     "events[0].at_s", "after the end"),
    ({"name": "x", "duration_s": 10, "cyber": {"h_s": 0.1, "down": {"dos": [{"start_s": 5, "end_s": 4}]}}},
     "cyber[0].down.dos[0].end_s", "must be after start_s"),
    ({"name": "x", "duration_s": 10, "cyber": {"h_s": 0.1, "delay": 0.3}}, "cyber[0].delay", "unknown field"),
    ({"name": "x", "duration_s": 10, "cyber": [{"start_s": 0, "h_s": 0.1}, {"start_s": 0, "h_s": 0.2}]},
     "cyber[1].start_s", "increasing order"),
]


@pytest.mark.parametrize("data, path, words", BAD)
def test_bad_scenarios_give_clear_errors(data, path, words):
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data)
    assert err.value.path == path and words in str(err.value)


def test_bad_scenario_file_through_the_cli(tmp_path, capsys):
    from analysis.cli import main

    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump({"name": "x", "duration_s": 10, "cyber": {"h_s": "fast"}}))
    assert main(["simulate", str(f), "--out", str(tmp_path / "out")]) == 2
    assert "cyber[0].h_s" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    f.write_text(yaml.safe_dump({"name": "x", "duration_s": 5, "cyber": {"h_s": 0.2},
                                 "events": [{"at_s": 1, "event": "no_such_event"}]}))
    assert main(["simulate", str(f), "--out", str(tmp_path / "out2")]) == 2
    assert "unknown event 'no_such_event'" in capsys.readouterr().err
