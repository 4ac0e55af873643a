"""Case files: the built-in case is traceable to the DSS data; bad files give clear errors."""

import copy
from importlib import resources

import numpy as np
import pytest
import yaml

from sim_plant.case import builtin_cases, load_case, parse_case
from sim_plant.errors import CaseError
from sim_plant.feeder_dss import line_b1_us, line_z1_ohm, parse_linecodes


def raw_case() -> dict:
    text = resources.files("sim_plant").joinpath("cases/ieee13_microgrid.yaml").read_text()
    return yaml.safe_load(text)


def test_builtin_case_loads():
    assert "ieee13_microgrid" in builtin_cases()
    case = load_case("ieee13_microgrid")
    assert [g.s_kva for g in case.generators] == [2200, 3000, 1500]
    assert [g.bus for g in case.generators] == ["684", "680", "675"]
    assert case.pcc_bus == "650"
    assert sum(ld.p_kw for ld in case.loads if ld.name != "heavy_671") == pytest.approx(3466.0)
    assert sum(ld.q_kvar for ld in case.loads if ld.name != "heavy_671") == pytest.approx(2102.0)


def test_linecode_positive_sequence_matches_physics_notes():
    codes = parse_linecodes()
    # PHYSICS.md: 601 -> 0.1860 + j0.5968, 602 -> 0.5921 + j0.7602, 606 -> 0.4816 + j0.4122 ohm/mile
    for name, z in (("mtx601", 0.1860 + 0.5968j), ("mtx602", 0.5921 + 0.7602j), ("mtx606", 0.4816 + 0.4122j)):
        # the notes give 4 decimals: each component within half a unit of the last digit
        assert abs(codes[name].z1_ohm_per_mile.real - z.real) <= 5.01e-5
        assert abs(codes[name].z1_ohm_per_mile.imag - z.imag) <= 5.01e-5


def test_every_line_impedance_is_traceable_to_the_dss_file():
    case = load_case()
    for ln in case.lines:
        if ln.code == "switch":
            assert ln.r_ohm == pytest.approx(1e-4) and ln.x_ohm == 0.0  # DSS: r1=1e-4 x1=0
            continue
        z = line_z1_ohm(ln.code, ln.length_ft)
        assert ln.r_ohm == pytest.approx(z.real, abs=1e-6), ln.name
        assert ln.x_ohm == pytest.approx(z.imag, abs=1e-6), ln.name
        assert ln.b_us == pytest.approx(line_b1_us(ln.code, ln.length_ft), abs=1e-3), ln.name


def test_loads_are_traceable_to_the_dss_file():
    import re

    from sim_plant.feeder_dss import dss_text

    dss = {}
    for m in re.finditer(r"New Load\.(\w+).*?Model=(\d).*?kW=([\d.]+)\s+kvar=([\d.]+)", dss_text()):
        dss[m.group(1)] = (int(m.group(2)), float(m.group(3)), float(m.group(4)))
    case = load_case()
    for ld in case.loads:
        if ld.name == "heavy_671":
            assert np.hypot(ld.p_kw, ld.q_kvar) == pytest.approx(3000, rel=1e-4)
            assert ld.p_kw / 3000 == pytest.approx(0.9)
            continue
        parts = [v for k, v in dss.items() if k == ld.name or re.fullmatch(ld.name + "[abc]", k)]
        assert parts, ld.name
        assert ld.p_kw == pytest.approx(sum(p[1] for p in parts)), ld.name
        assert ld.q_kvar == pytest.approx(sum(p[2] for p in parts)), ld.name
        assert {p[0] for p in parts} == {ld.model}, ld.name


def test_quantity_strings_are_converted():
    d = raw_case()
    d["generators"][0]["s_kva"] = "2.2 MVA"
    d["generators"][0]["machine"] = dict(d["generators"][0]["machine"], td01_s="5000 ms")
    case = parse_case(d)
    assert case.generators[0].s_kva == pytest.approx(2200)
    assert case.generators[0].machine.td01_s == pytest.approx(5.0)


def _mutate(fn):
    d = copy.deepcopy(raw_case())
    fn(d)
    return d


BAD = {
    "unknown bus": (lambda d: d["lines"][0].update({"to": "999"}), "lines[0].to", "unknown bus '999'"),
    "missing parameter": (lambda d: d["generators"][1].update(
        {"machine": {k: v for k, v in d["generators"][1]["machine"].items() if k != "h_s"}}),
        "generators[1].machine.h_s", "missing required field"),
    "negative parameter": (lambda d: d["generators"][0].update(
        {"avr": dict(d["generators"][0]["avr"], ta_s=-0.05)}), "generators[0].avr.ta_s", "must be > 0"),
    "wrong unit": (lambda d: d["generators"][2].update({"s_kva": "1.5 kV"}), "generators[2].s_kva", "unit 'kV'"),
    "wrong type": (lambda d: d["loads"][0].update({"p_kw": "lots"}), "loads[0].p_kw", "expected a number"),
    "unknown field (unit typo)": (lambda d: d["lines"][1].update({"r_mohm": 3}), "lines[1].r_mohm", "unknown field"),
    "bad load model": (lambda d: d["loads"][2].update({"model": 7}), "loads[2].model", "unknown load model 7"),
    "NaN": (lambda d: d["buses"][0].update({"v_kv": float("nan")}), "buses[0].v_kv", "finite"),
    "event on unknown load": (lambda d: d["events"]["restore_671"].update({"load": "999"}),
                              "events.restore_671.load", "unknown load '999'"),
    "duplicate bus": (lambda d: d["buses"].append({"name": "650", "v_kv": 4.16}), "buses", "defined twice"),
}


@pytest.mark.parametrize("kind", list(BAD))
def test_bad_case_gives_clear_error(kind):
    mutate, path, words = BAD[kind]
    with pytest.raises(CaseError) as err:
        parse_case(_mutate(mutate))
    assert err.value.path == path
    assert path in str(err.value) and words in str(err.value)


def test_bad_case_file_through_the_cli(tmp_path, capsys):
    from analysis.cli import main

    d = _mutate(BAD["wrong unit"][0])
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(d))
    assert main(["powerflow", "--case", str(f)]) == 2
    err = capsys.readouterr().err
    assert "generators[2].s_kva" in err and "1.5 kV" in err
    assert main(["powerflow", "--case", str(tmp_path / "missing.yaml")]) == 2
    assert "no built-in case or file" in capsys.readouterr().err
    (tmp_path / "broken.yaml").write_text("buses: [unclosed")
    assert main(["powerflow", "--case", str(tmp_path / "broken.yaml")]) == 2
    assert "cannot parse" in capsys.readouterr().err
