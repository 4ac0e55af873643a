"""Test campaigns (analysis.campaign): the file is checked field by field, a cell runs the link it says, and a small
campaign's predicted verdicts (analyser) agree with the observed ones (nonlinear offline runs), the same table
whatever the number of Dask workers."""

from __future__ import annotations

import csv
import json

import pytest

from analysis.campaign import CampaignError, cell_scenario, load_campaign, parse_campaign, run_and_write
from analysis.scenario import parse_scenario

BASE = {"name": "t", "scenarios": ["restoration"], "duration_s": 30, "runner": "offline",
        "matrix": {"h_s": [0.3], "delay_s": [0.1]}}


def spec_with(**changes):
    data = json.loads(json.dumps(BASE))
    for key, value in changes.items():
        if key.startswith("matrix."):
            data["matrix"][key[7:]] = value
        else:
            data[key] = value
    return data


@pytest.mark.parametrize(("changes", "field", "words"), [
    ({"runner": "hil"}, "runner", "ros, offline"),
    ({"matrix.h_s": [0.3, -1]}, "matrix.h_s[1]", "> 0"),
    ({"matrix.loss": [1.5]}, "matrix.loss[0]", "<= 1"),
    ({"matrix.loss_leg": "sideways"}, "matrix.loss_leg", "up, down, both"),
    ({"matrix.dos": [{"on_samples": 0, "off_samples": 3}]}, "matrix.dos[0].on_samples", ">= 1"),
    ({"matrix.dos": [{"on_samples": 2, "off_samples": 3}], "matrix.loss": [0.1]}, "matrix.dos", "constant delay"),
    ({"matrix.tau": [0.1]}, "matrix.tau", "unknown field"),
    ({"scenarios": ["no_such_scenario"]}, "scenarios[0]", "no_such_scenario"),
    ({"duration_s": 0}, "duration_s", "> 0"),
    ({"kick_at_s": 40}, "kick_at_s", "before the end"),
])
def test_bad_fields_are_named(changes, field, words):
    with pytest.raises(CampaignError) as err:
        parse_campaign(spec_with(**changes))
    assert str(err.value).startswith(f"{field}:"), str(err.value)
    assert words in str(err.value)


def test_the_builtin_campaign_has_24_cells():
    spec = load_campaign("grid24")
    assert len(spec.cells) == 24
    assert {(c.h_s, c.delay_s, c.loss) for c in spec.cells} == {
        (h, t, p) for h in (0.2, 0.3, 0.45, 0.6) for t in (0.1, 0.3, 0.5) for p in (0.0, 0.1)}


def test_a_cell_runs_the_link_it_names():
    spec = parse_campaign(spec_with(**{"matrix.jitter_std_s": [0.02], "matrix.loss": [0.2], "matrix.loss_leg": "both"}))
    (cell,) = spec.cells
    sc = parse_scenario(cell_scenario(spec, cell))
    (ph,) = sc.phases
    assert ph.h_s == 0.3
    assert ph.link.down.delay_kind == "normal" and ph.link.down.delay_s == 0.1 and ph.link.down.delay_std_s == 0.02
    assert ph.link.up.delay_s == 0.0
    assert ph.link.up.loss_probability == ph.link.down.loss_probability == 0.2
    assert sc.events == () and len(sc.perturbations) == 1 and sc.perturbations[0].kind == "integrator_kick"
    dos = parse_campaign(spec_with(**{"matrix.dos": [{"on_samples": 3, "off_samples": 5}]}))
    windows = parse_scenario(cell_scenario(dos, dos.cells[0])).phases[0].link.up.dos
    # 3 samples denied every 8 periods over 30 s: the windows start 8 h apart
    assert len(windows) >= 10 and all(w.loss for w in windows)
    assert windows[1].start_s - windows[0].start_s == pytest.approx(8 * 0.3)
    assert windows[0].end_s - windows[0].start_s == pytest.approx(3 * 0.3)


@pytest.mark.slow
def test_small_campaign_agrees_and_does_not_depend_on_workers(tmp_path):
    # h 0.3 and 0.45 s, tau 0.1 s (rho ~ 0.97-0.98, inside) and 0.5 s (outside, above the upper boundary)
    spec = parse_campaign(spec_with(**{"matrix.h_s": [0.3, 0.45], "matrix.delay_s": [0.1, 0.5]}))
    assert len(spec.cells) == 4
    one, files1 = run_and_write(spec, tmp_path / "w1", workers=1, progress=False, plot=False, log=lambda s: None)
    two, files2 = run_and_write(spec, tmp_path / "w2", workers=2, progress=False, plot=True, log=lambda s: None)
    table1 = files1["table"].read_text()
    assert table1 == files2["table"].read_text()
    assert two["engine"]["workers"] == 2 and one["engine"]["workers"] == 1
    rows = {(r["h_s"], r["delay_s"]): r for r in two["cells"]}
    for h in (0.3, 0.45):
        assert rows[(h, 0.1)]["predicted"] == rows[(h, 0.1)]["observed"] == "stable"
        assert rows[(h, 0.5)]["predicted"] == rows[(h, 0.5)]["observed"] == "unstable"
    assert all(r["judged"] and r["agree"] for r in two["cells"]), two["cells"]
    with open(files2["table"]) as fh:
        table = list(csv.DictReader(fh))
    assert [t["cell"] for t in table] == [r["cell"] for r in two["cells"]]
    assert files2["plot"].stat().st_size > 10_000 and "<table>" in files2["html"].read_text()
    for r in two["cells"]:
        assert (tmp_path / "w2" / r["run_dir"] / "timeseries.csv").exists()
    # a second campaign into the same directory moves the first aside, intact
    other = parse_campaign(spec_with(**{"matrix.h_s": [0.45], "matrix.delay_s": [0.1]}))
    run_and_write(other, tmp_path / "w1", workers=1, progress=False, plot=False, log=lambda s: None)
    assert (tmp_path / "w1.previous" / "campaign.csv").read_text() == table1
    assert len((tmp_path / "w1" / "campaign.csv").read_text().splitlines()) == 2
