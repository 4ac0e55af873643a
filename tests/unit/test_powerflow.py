"""Power flow of the islanded microgrid against the paper's Table 1 and §6.1."""

import numpy as np
import pytest

from sim_plant.case import load_case
from sim_plant.powerflow import solve_power_flow, topology_with

# Paper Table 1 (PSAT, balanced model, all loads served).
TABLE1 = {"684": 1.0215, "680": 1.0267, "675": 1.0220, "671": 1.0201, "632": 0.99969, "633": 0.99619,
          "634": 0.9762, "650": 0.99969}
# Paper §6.1: total generation at the three restoration stages (kW).
STAGES = {(): 1473.2, ("671",): 2660.6, ("671", "675"): 3460.4}


@pytest.fixture(scope="module")
def case():
    return load_case()


def test_all_loads_served_matches_table1_and_shares_by_rating(case):
    pf = solve_power_flow(case, topology_with(case, ["671", "675"]))
    d = pf.to_dict()
    p_over_s = [g["p_over_s"] for g in d["generators"]]
    q_over_s = [g["q_over_s"] for g in d["generators"]]
    assert max(p_over_s) / min(p_over_s) - 1 < 0.005
    assert max(q_over_s) / min(q_over_s) - 1 < 0.005
    v = {b["name"]: b["v_pu"] for b in d["buses"]}
    for bus, ref in TABLE1.items():
        assert abs(v[bus] / ref - 1) < 0.02, (bus, v[bus], ref)
    assert v["650"] == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("served", list(STAGES))
def test_restoration_stage_totals(case, served):
    d = solve_power_flow(case, topology_with(case, list(served))).to_dict()
    assert abs(d["total_generation_kw"] / STAGES[served] - 1) < 0.03
    # Energy balance: generation = load + losses, and losses are positive.
    assert d["total_generation_kw"] == pytest.approx(d["total_load_kw"] + d["losses_kw"], rel=1e-9)
    assert d["losses_kw"] > 0
    assert sum(b["p_loss_kw"] for b in d["branches"]) == pytest.approx(d["losses_kw"], rel=1e-6)


def test_kirchhoff_at_every_bus(case):
    """Independent check: recompute every bus injection from the admittance matrix."""
    from sim_plant.network import LoadSet, admittance_matrix

    pf = solve_power_flow(case, topology_with(case, ["671"]))
    Y = admittance_matrix(case, pf.topology)
    s_inj = pf.v * np.conj(Y @ pf.v)
    loads = LoadSet(case)
    p_l, q_l = pf.load_powers_pu()
    s_bus = -(loads.incidence @ (p_l + 1j * q_l))
    idx = case.bus_index()
    for k, g in enumerate(case.generators):
        s_bus[idx[g.bus]] += pf.p_gen_pu[k] + 1j * pf.q_gen_pu[k]
    assert np.max(np.abs(s_inj - s_bus)) < 1e-9


def test_unknown_switchable_load_is_refused(case):
    from sim_plant.errors import CaseError

    with pytest.raises(CaseError, match="'634' is not a switchable load"):
        topology_with(case, ["634"])
