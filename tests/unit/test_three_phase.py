"""The three-phase IEEE 13-node model (sim_plant.three_phase) against OpenDSS itself (opendssdirect.py).

OpenDSS runs the shipped DSS text with the redirect/BusCoords lines stripped, the regulator taps of the
file's "Alternate Solution Script" and ``Set Controlmode=OFF`` (issue 12). It must import: no skip.
"""

from __future__ import annotations

import re

import numpy as np
import opendssdirect as dss
import pytest

from sim_plant import three_phase as tp
from sim_plant.feeder_dss import dss_text

V_TOL_PU = 1e-4
ANGLE_TOL_DEG = 0.05
LOSS_TOL_REL = 1e-3

TAPS = "\n".join(m for m in re.findall(r"(?im)^\s*transformer\.\w+\.taps\s*=\s*\[[^\]]*\]", dss_text()))


def _opendss_text(text: str, extra: str = "") -> str:
    """The DSS script as OpenDSS should run it here: no external files, fixed taps, controls off."""
    text = re.sub(r"/\*.*?\*/", "", text, flags=re.S)
    keep = [ln for ln in text.splitlines() if not re.match(r"(?i)\s*(redirect|buscoords)\b", ln)]
    fixed = f"\n{TAPS}\nSet Controlmode=OFF\n{extra}\nSolve\n"
    out = "\n".join(keep)
    head, sep, _ = out.partition("\nSolve")  # solve once, after the taps are fixed
    assert sep, "the DSS text has no Solve"
    return head + fixed


def _run_opendss(text: str) -> tuple[dict[str, complex], complex]:
    dss.Basic.ClearAll()
    for ln in text.splitlines():
        s = ln.strip()
        if s and not s.startswith("!"):
            dss.Text.Command(s)
    assert dss.Solution.Converged()
    names = dss.Circuit.AllNodeNames()
    v = np.array(dss.Circuit.AllBusVolts())
    return dict(zip(names, v[::2] + 1j * v[1::2], strict=True)), complex(*dss.Circuit.Losses())


def _compare(text: str, extra: str = "") -> tuple[float, float, float, str, str]:
    ref_v, ref_loss = _run_opendss(_opendss_text(text, extra))
    res = tp.solve(tp.build_network(text))
    assert res.mismatch_a < 1e-10
    mine = {f"{b}.{n}": v for (b, n), v in zip(res.nodes, res.v_v, strict=True)}
    assert set(mine) == set(ref_v)
    dm = {k: abs(abs(mine[k]) - abs(ref_v[k])) / res.v_base_v[k.split(".")[0]] for k in mine}
    da = {k: abs(np.angle(mine[k] / ref_v[k], deg=True)) for k in mine}
    worst_m, worst_a = max(dm, key=dm.get), max(da, key=da.get)
    loss_rel = abs(res.losses_va.real - ref_loss.real) / ref_loss.real
    print(f"worst |V| diff {dm[worst_m]:.3e} pu at {worst_m}, worst angle diff {da[worst_a]:.3e} deg at {worst_a}, "
          f"losses {res.losses_va.real / 1e3:.4f} kW vs OpenDSS {ref_loss.real / 1e3:.4f} kW (rel {loss_rel:.2e})")
    return dm[worst_m], da[worst_a], loss_rel, worst_m, worst_a


def test_matches_opendss_as_shipped():
    """OpenDSS at its own default tolerance (1e-4 in voltage change per iteration)."""
    dm, da, loss_rel, _, _ = _compare(dss_text())
    assert dm < V_TOL_PU
    assert da < ANGLE_TOL_DEG
    assert loss_rel < LOSS_TOL_REL


def test_matches_opendss_converged_tightly():
    """With OpenDSS converged to 1e-12 the two agree to rounding, far inside issue 12's tolerance."""
    dm, da, loss_rel, _, _ = _compare(dss_text(), "Set Tolerance=1e-12\nSet Maxiterations=200")
    assert dm < 1e-6
    assert da < 1e-4
    assert loss_rel < 1e-5


@pytest.mark.parametrize("source_pu", [0.85, 1.12])
def test_load_voltage_band_matches_opendss(source_pu):
    """Outside Vminpu..Vmaxpu (0.95..1.05) OpenDSS's loads turn to impedances; ours follow."""
    text = re.sub(r"(?i)pu=1\.0001", f"pu={source_pu}", dss_text(), count=1)
    res = tp.solve(tp.build_network(text))
    vmag = [abs(v) for k, v in res.v_pu().items() if not k.startswith("sourcebus")]
    assert (max(vmag) < 0.95) if source_pu < 1 else (min(vmag) > 1.05)
    dm, da, loss_rel, _, _ = _compare(text, "Set Tolerance=1e-12\nSet Maxiterations=200")
    assert dm < 1e-6
    assert da < 1e-4
    assert loss_rel < 1e-5


def test_element_powers_balance_and_match_opendss():
    res = tp.solve()
    s_in = res.element_power_va["Transformer.sub"][0]
    s_caps = sum(s for k, s in res.element_losses_va.items() if k.startswith("Capacitor."))
    s_out = res.losses_va + s_caps + sum(res.load_power_va.values())
    # Rounding: the switch's 1e7 S times ~2.4 kV leaves ~1e-2 VA in its terminal powers.
    assert abs(s_in - s_out) < 1e-8 * abs(s_in)
    _run_opendss(_opendss_text(dss_text(), "Set Tolerance=1e-12\nSet Maxiterations=200"))
    worst = 0.0
    for name, s_va in res.load_power_va.items():
        dss.Circuit.SetActiveElement(name)
        p_kw, q_kvar = np.array(dss.CktElement.Powers()).reshape(-1, 2).sum(axis=0)
        worst = max(worst, abs(s_va / 1e3 - complex(p_kw, q_kvar)) / abs(s_va / 1e3))
    print(f"worst load power difference {worst:.2e} (relative)")
    assert worst < 1e-6


def _edited(old: str, new: str) -> str:
    text = dss_text()
    assert old in text
    return text.replace(old, new, 1)


def test_unknown_linecode_names_the_line():
    text = _edited("Bus2=645.3.2    LineCode=mtx603", "Bus2=645.3.2    LineCode=mtx699")
    with pytest.raises(ValueError, match=r"Line\.632645: linecode mtx699 is not defined"):
        tp.build_network(text)


def test_missing_phase_names_the_line():
    text = _edited("Bus1=684.3        Bus2=611.3", "Bus1=684.2        Bus2=611.3")
    with pytest.raises(ValueError, match=r"Line\.684611: bus 684 has no phase 2"):
        tp.build_network(text)


def test_singular_impedance_names_the_line():
    text = _edited("~ rmatrix = (1.3238 | 0.2066 1.3294 ) \n~ xmatrix = (1.3569 | 0.4591 1.3471 ) \n~ units=mi \n"
                   "New linecode.mtx604",
                   "~ rmatrix = (1 | 1 1 ) \n~ xmatrix = (1 | 1 1 ) \n~ units=mi \nNew linecode.mtx604")
    with pytest.raises(ValueError, match=r"Line\.632645: the series impedance matrix is singular"):
        tp.build_network(text)


def test_load_on_a_missing_phase_names_the_load():
    text = _edited("New Load.652 Bus1=652.1 ", "New Load.652 Bus1=652.2 ")
    with pytest.raises(ValueError, match=r"Load\.652: bus 652 has no phase 2"):
        tp.build_network(text)


def test_capacitor_on_a_missing_phase_names_the_capacitor():
    text = _edited("Bus1=611.3 phases=1 kVAR=100", "Bus1=611.1 phases=1 kVAR=100")
    with pytest.raises(ValueError, match=r"Capacitor\.cap2: bus 611 has no phase 1"):
        tp.build_network(text)


def test_generator_bus_missing_a_phase_names_the_generator():
    text = _edited("New Line.671680    Phases=3 Bus1=671.1.2.3    Bus2=680.1.2.3  LineCode=mtx601",
                   "New Line.671680    Phases=2 Bus1=671.1.3    Bus2=680.1.3  LineCode=mtx604")
    with pytest.raises(ValueError, match=r"generator G2: bus 680 has no phase 2"):
        tp.build_island_network(text=text)


def test_dynamic_model_reports_bad_feeder_data():
    from sim_plant.case import load_case
    from sim_plant.three_phase_model import ThreePhasePlantModel

    text = _edited("Bus2=645.3.2    LineCode=mtx603", "Bus2=645.3.2    LineCode=mtx699")
    with pytest.raises(ValueError, match=r"Line\.632645: linecode mtx699 is not defined"):
        ThreePhasePlantModel(load_case(), text=text)
