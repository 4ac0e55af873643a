"""Time-domain validation of the analytic boundary: the simulated crossing lies next to the analytic one."""

import numpy as np
import pytest

from analysis.microgrid_ncs import build_microgrid_ncs
from analysis.validate import (
    ValidationSettings,
    analytic_crossings,
    growth_rate,
    validate_boundary,
    write_validation_outputs,
)


@pytest.mark.slow
def test_growth_rate_sign_follows_rho():
    ev = build_microgrid_ncs().evaluator("exact")
    h = 0.45
    (upper,) = [c for c in analytic_crossings(ev, h, 0.6) if c["kind"] == "upper"][:1]
    st = ValidationSettings(min_duration_s=60.0)
    inside, outside = upper["tau_s"] - 0.02, upper["tau_s"] + 0.02
    assert ev.rho(h, inside) < 1 < ev.rho(h, outside)
    assert growth_rate(h, inside, st) < 0 < growth_rate(h, outside, st)


@pytest.mark.slow
def test_simulated_boundary_within_10_ms_of_the_analytic_one(tmp_path):
    res = validate_boundary([0.45], ValidationSettings(tol_s=2e-3), workers=2, progress=False)
    rows = [r for r in res["boundaries"] if r["tau_sim_s"] is not None]
    assert rows, res["boundaries"]
    for r in rows:
        assert abs(r["difference_ms"]) <= 10.0, r
    paths = write_validation_outputs(res, tmp_path, h_grid=np.linspace(0.3, 0.6, 7), tau_grid=np.linspace(0, 0.4, 9))
    assert paths["table"].read_text().count("\n") == len(res["boundaries"]) + 1
    assert paths["plot"].stat().st_size > 0
