"""The MGC's sample-set rules (controllers.sample_sets), shared by the offline simulator and the MGC node."""

import numpy as np
import pytest

from controllers.control_law import ControlParams
from controllers.sample_sets import SampleSets

H_S = 0.1
GENS = ("G1", "G2")
SOURCES = ["PCC", *GENS]


def _params() -> ControlParams:
    # P and Q dispatched in halves; the integrators move by ki h e per set
    return ControlParams(generators=GENS, s_ratio=np.ones(2), weights=np.full(2, 0.5), droop_f_pu=np.ones(2),
                         droop_v_pu=np.ones(2), kp_f=0.0, ki_f=1.0, kp_v=0.0, ki_v=1.0)


def _sets(**kw) -> SampleSets:
    return SampleSets(_params(), SOURCES, [(0.0, H_S)], **kw)


def _report_all(s: SampleSets, k: int, t_k: float, delay_s: dict[str, float], f_pu: float = 1.0) -> None:
    s.add_sample(k, t_k, H_S)
    vals = {"PCC": (f_pu, 1.0), "G1": (0.2 + k, 0.1), "G2": (0.4 + k, 0.3)}
    for src, d in delay_s.items():
        s.add_report(k, src, vals[src], t_k + d)


def test_a_complete_set_is_computed_at_its_last_report():
    s = _sets()
    _report_all(s, 0, 0.0, {"PCC": 0.01, "G1": 0.03, "G2": 0.02}, f_pu=0.99)
    (c,) = s.process(until_t=1.0)
    assert (c.k, c.t_s, c.scheduled_s, c.sampled_s, c.complete) == (0, 0.03, 0.03, 0.0, True)
    assert [cmd.p_des_pu for cmd in c.commands] == pytest.approx([0.3, 0.3])
    assert c.commands[0].delta_f_pu == pytest.approx(0.01 * H_S)
    assert s.counters["incomplete_samples"] == 0 and s.computed == [(0, 0.03, True)]


def test_an_incomplete_set_is_computed_at_the_deadline_with_the_latest_values():
    s = _sets(deadline_s=0.05)
    _report_all(s, 0, 0.0, {"PCC": 0.01, "G1": 0.01, "G2": 0.01})
    _report_all(s, 1, H_S, {"PCC": 0.01, "G1": 0.01})  # G2's report of sample 1 is lost
    c0, c1 = s.process(until_t=1.0)
    assert (c1.k, c1.t_s, c1.complete) == (1, pytest.approx(H_S + 0.05), False)
    # G2's P from sample 0 (0.4), G1's from sample 1 (1.2)
    assert [cmd.p_des_pu for cmd in c1.commands] == pytest.approx([0.8, 0.8])
    assert s.counters["incomplete_samples"] == 1


def test_no_set_is_computed_before_every_reporter_was_heard_from():
    s = _sets()
    _report_all(s, 0, 0.0, {"PCC": 0.01, "G1": 0.01})
    assert s.process(until_t=1.0) == [] and s.last_computed == -1
    assert s.counters["incomplete_samples"] == 1


def test_a_stale_report_is_counted_and_ignored():
    s = _sets()
    _report_all(s, 0, 0.0, {"PCC": 0.01, "G1": 0.01, "G2": 0.25})  # G2's report of sample 0 arrives late
    _report_all(s, 1, H_S, {"PCC": 0.01, "G1": 0.01, "G2": 0.01})
    out = s.process(until_t=1.0)
    # sample 0 at its deadline (with no G2 value: not computed), sample 1 complete, then G2's old report
    assert [(c.k, c.complete) for c in out] == [(1, True)]
    assert s.counters["stale_reports"] == 1 and s.last_computed == 1


def test_computing_a_set_drops_the_older_pending_ones():
    s = _sets(deadline_s=0.5)
    _report_all(s, 0, 0.0, {"PCC": 0.01, "G1": 0.01, "G2": 0.01})
    _report_all(s, 1, H_S, {"PCC": 0.01, "G1": 0.01})             # incomplete, deadline at 0.6
    _report_all(s, 2, 2 * H_S, {"PCC": 0.01, "G1": 0.01, "G2": 0.01})
    out = s.process(until_t=2.0)
    assert [c.k for c in out] == [0, 2] and s.counters["incomplete_samples"] == 0


def test_simultaneous_events_reports_before_deadlines_and_perturbations_first():
    # sample 0's last report and its deadline at the same instant: computed complete; the kick at
    # that instant acts before the compute
    s = _sets(deadline_s=0.05, perturbations=[(0.05, 0.5, -0.5)])
    _report_all(s, 0, 0.0, {"PCC": 0.05, "G1": 0.05, "G2": 0.05})
    (c,) = s.process(until_t=1.0)
    assert (c.t_s, c.complete) == (0.05, True)
    assert (c.commands[0].delta_f_pu, c.commands[0].delta_v_pu) == (0.5, -0.5)
