"""Independent cross-check of the plant linearisation against ANDES (optional extra).

Both models are built from the same case data (``sim_plant.case.load_case``); our eigenvalues are
computed here, never stored. The ANDES system, its mapping and the reasons for each tolerance are
in ``andes_case.py`` and ``docs/andes_crosscheck.md``. Run with ``pytest -m andes``.

Tolerances, from the model differences:
- like-for-like (our droop off, no compensator in ANDES, GENROU at its two-axis limit): the same
  equations, so every eigenvalue agrees to 1e-4 relative (measured < 1e-5: the quadratic fit of the
  exponential exciter saturation and ANDES's 1e-8 line-impedance offsets are what is left);
- the case as is vs ANDES with IEEEVC (its Jacobian completed): IEEEVC measures |V + j xc I|,
  i.e. V + xc Q / V plus a term in (xc P)^2, where we measure V + K_V Q; that is a 1-2 % change
  of the droop gain and moves any mode by < 1 % (measured 0.5 %, the slow AVR modes);
- the case as is vs stock ANDES (no compensator): the droop is the difference; it moves the
  electromechanical modes by < 0.1 % (see docs/andes_crosscheck.md for the measured values), so
  frequency within 2 % and damping ratio within 0.01; this still catches H on the wrong base
  (it moves the inter-machine frequency by 25-70 %) and a wrong omega_b; D on the wrong base is
  caught by the like-for-like test;
- sub-transient sensitivity (6th-order GENROU with typical T''d0, T''q0): the damper windings add
  damping and stiffen the machines (measured: +5 % in frequency, damping 0.28 -> 0.38); frequency
  within 10 % and more damping in ANDES.
"""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = [pytest.mark.andes, pytest.mark.slow]

andes = pytest.importorskip("andes")
if not hasattr(andes, "System"):  # a namespace package (e.g. this folder) is not ANDES
    pytest.skip("ANDES is not installed (pip install -r requirements-andes.txt)", allow_module_level=True)

import andes_case as ac  # noqa: E402  (needs ANDES; next to this file)

from sim_plant.case import load_case  # noqa: E402
from sim_plant.model import PlantModel  # noqa: E402

EM_LABELS = ("electromechanical (inter-machine)", "electromechanical (common)")


@pytest.fixture(scope="module")
def case():
    return load_case()


@pytest.fixture(scope="module")
def pycode(tmp_path_factory):
    return ac.prepare_pycode(tmp_path_factory.mktemp("andes") / "pycode")


@pytest.fixture(scope="module")
def andes_2axis(case, pycode):
    """ANDES with GENROU at its two-axis limit (T''d0 = T''q0 = 0), no droop compensation."""
    return ac.build_andes(case, pycode)


@pytest.fixture(scope="module")
def andes_droop(case, pycode):
    """The same with IEEEVC compensators (reactive droop), their Jacobian completed."""
    return ac.build_andes(case, pycode, droop=True)


def _stable(lam, margin=1e-6):
    return bool(np.all(lam.real < -margin))


def test_power_flow_agrees(case, andes_2axis):
    """ANDES solves its own network from our setpoints and lands on our operating point: lines and
    transformer in per unit, capacitors, loads and losses are the same. The residue (|dQ| ~ 4e-6 p.u.,
    |dV| ~ 6e-8) is ANDES's: its Line equations use 1 / ((r + 1e-8) + j (x + 1e-8)) (and x = 0 of the
    closed switch becomes 1e-8); with the exact admittances our solution satisfies its equations
    (but at the switch's two buses, where x = 1e-8 instead of 0 is left)."""
    ss, pf, flow = andes_2axis.system, andes_2axis.pf, andes_2axis.flow
    assert ss.PFlow.converged
    assert np.max(np.abs(flow["v"] - pf.vm)) < 1e-7
    assert np.max(np.abs(np.angle(np.exp(1j * (flow["a"] - np.angle(pf.v)))))) < 1e-6
    # the slack's P (network losses) and every generator's Q come from ANDES's solution
    assert np.max(np.abs(flow["p"] - pf.p_gen_pu)) < 1e-6
    assert np.max(np.abs(flow["q"] - pf.q_gen_pu)) < 2e-5
    # the dynamic models initialise from it exactly (field voltage of every machine)
    plant = PlantModel(case, pf.topology)
    efd = plant.initialise(pf).x[plant.i_efd]
    assert np.max(np.abs(ss.GENROU.vf.v - efd)) < 1e-5


def test_state_count_and_absolute_angle(case, andes_2axis):
    """35 ANDES states = our 34 + the absolute rotor angle, whose eigenvalue is the only zero."""
    lin = ac.ours(case)
    assert lin.A.shape == (34, 34)
    assert andes_2axis.A.shape == (35, 35)
    lam, V = np.linalg.eig(andes_2axis.A)
    assert np.allclose(np.sort_complex(lam), np.sort_complex(andes_2axis.mu), atol=1e-8)   # = ANDES's EIG
    k = int(np.argmin(np.abs(lam)))
    assert abs(lam[k]) < 1e-6
    assert np.sort(np.abs(lam))[1] > 0.1
    v = np.real(V[:, k] / V[andes_2axis.names.index("delta GENROU G1"), k])
    deltas = [v[andes_2axis.names.index(f"delta GENROU {g.name}")] for g in case.generators]
    assert np.allclose(deltas, 1.0, atol=1e-6)   # a uniform shift of all rotor angles
    for n in ("omega", "e1q", "e1d"):            # nothing else but the angle-like states moves
        for g in case.generators:
            assert abs(v[andes_2axis.names.index(f"{n} GENROU {g.name}")]) < 1e-6


def test_like_for_like_every_mode_agrees(case, andes_2axis):
    """Our model with the droop off vs ANDES: all 34 modes, matched by shape and eigenvalue."""
    rows = ac.compare(ac.ours(ac.without_droop(case)), andes_2axis)
    # the same number of oscillatory modes on both sides (the count itself depends on the parameters)
    assert sum(abs(r.ours.imag) > 1e-6 for r in rows) == sum(abs(r.andes.imag) > 1e-6 for r in rows)
    for r in rows:
        assert r.rel_diff < 1e-4, (r.label, r.ours, r.andes)
    for r in rows:
        repeated = sum(abs(q.ours - r.ours) < 1e-6 for q in rows) > 1   # shape undefined in a cluster
        if r.similarity > 0 and not repeated:
            assert r.similarity > 0.99, (r.label, r.ours, r.similarity)
    labels = [r.label for r in rows]
    # n - 1 inter-machine modes for n machines, whatever the parameters (the common mode of all
    # machines swinging together may be oscillatory or real depending on the governors)
    assert labels.count("electromechanical (inter-machine)") == len(case.generators) - 1


def test_case_every_mode_agrees_with_droop_compensation(case, andes_droop):
    """The case as is vs ANDES with IEEEVC: every mode within 1 %, the same shapes, both stable."""
    lin = ac.ours(case)
    assert _stable(np.linalg.eigvals(lin.A))
    lam_a = np.linalg.eigvals(andes_droop.A)
    assert _stable(np.delete(lam_a, np.argmin(np.abs(lam_a))))
    rows = ac.compare(lin, andes_droop)
    assert sum(abs(r.ours.imag) > 1e-6 for r in rows) == sum(abs(r.andes.imag) > 1e-6 for r in rows)
    for r in rows:
        assert r.rel_diff < 0.01, (r.label, r.ours, r.andes)
        repeated = sum(abs(q.ours - r.ours) < 1e-6 for q in rows) > 1
        if r.similarity > 0 and not repeated:
            assert r.similarity > 0.99, (r.label, r.ours, r.similarity)
    em = [r for r in rows if r.label in EM_LABELS]
    assert sum(r.label == "electromechanical (inter-machine)" for r in em) == len(case.generators) - 1
    for r in em:
        assert r.rel_diff < 1e-3, (r.label, r.ours, r.andes)
    # the droop turns the two slow AVR modes oscillatory, on both sides (in stock ANDES the
    # compensator is frozen in the Jacobian: they would stay real, as with no compensator)
    slow = [r for r in rows if r.label == "exciter / AVR (oscillatory)" and r.freq_hz[0] < 0.1]
    assert slow
    for r in slow:
        assert abs(r.andes.imag) > 0.1, r.andes


def test_case_electromechanical_modes_agree(case, andes_2axis):
    """The case as is (with droop) vs stock ANDES (no compensator): electromechanical modes within
    2 % in frequency and 0.01 in damping ratio, same mode shapes, both systems stable."""
    lin = ac.ours(case)
    assert _stable(np.linalg.eigvals(lin.A))
    lam_a = np.linalg.eigvals(andes_2axis.A)
    lam_a = np.delete(lam_a, np.argmin(np.abs(lam_a)))   # the absolute angle
    assert _stable(lam_a)
    rows = [r for r in ac.compare(lin, andes_2axis) if r.label in EM_LABELS]
    assert sum(r.label == "electromechanical (inter-machine)" for r in rows) == len(case.generators) - 1
    for r in rows:
        (fo, fa), (zo, za) = r.freq_hz, r.damping
        assert 0.3 < fo < 3.0
        assert abs(fa - fo) / fo < 0.02, (r.ours, r.andes)
        assert abs(za - zo) < 0.01, (r.ours, r.andes)
        # 0.9, not 0.99: the two inter-machine modes lie within 1 % of each other in frequency, so
        # the droop (present on our side only) mixes their shapes a little
        assert r.similarity > 0.9, (r.ours, r.andes, r.similarity)
        # the ANDES mode matched by shape is also the nearest ANDES eigenvalue
        assert abs(lam_a[np.argmin(np.abs(lam_a - r.ours))] - r.andes) < 1e-9
    # the oscillatory exciter modes: the droop is the difference (measured < 5 %)
    exc = [r for r in ac.compare(lin, andes_2axis) if r.label == "exciter / AVR (oscillatory)"
           and r.freq_hz[0] > 0.5]
    assert len(exc) == len(case.generators)   # one exciter mode per machine
    for r in exc:
        assert r.rel_diff < 0.10, (r.ours, r.andes)


def test_subtransient_genrou_sensitivity(case, pycode):
    """GENROU with typical sub-transient data (6th order, damper windings): electromechanical
    frequencies within 10 % of our two-axis model, better damped in ANDES, both stable."""
    res = ac.build_andes(case, pycode, subtransient=ac.SUBTRANSIENT_TYPICAL, droop=True)
    assert res.A.shape == (41, 41)
    lam_a = np.linalg.eigvals(res.A)
    assert _stable(np.delete(lam_a, np.argmin(np.abs(lam_a))))
    rows = [r for r in ac.compare(ac.ours(case), res) if r.label == "electromechanical (inter-machine)"]
    assert len(rows) == 2
    for r in rows:
        (fo, fa), (zo, za) = r.freq_hz, r.damping
        assert abs(fa - fo) / fo < 0.10, (r.ours, r.andes)
        assert za > zo
        assert r.similarity > 0.9
