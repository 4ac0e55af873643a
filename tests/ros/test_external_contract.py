"""The participant contract without a running graph: the scenario's mgc.pi, contract.json of an
--external run (checked against the case file), the launcher's refusals, and the authentication
scheme of docs/participant_contract.md §6 computed from its text, against the bench's signer and the
example's."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import math
from pathlib import Path

import pytest
import yaml

from analysis.graph_results import resolve_run_config
from analysis.scenario import ScenarioError, load_scenario
from microgrid_graph.auth import Signer, compute_mac, create_key_file
from microgrid_graph.launcher import GraphRun, LaunchError, parse_external

REPO = Path(__file__).resolve().parents[2]
GAINS = {"kp_f": 1.25, "ki_f": 0.35, "kp_v": 1.5, "ki_v": 0.3}


def _scenario(tmp_path: Path, mgc: dict) -> Path:
    p = tmp_path / "s.yaml"
    p.write_text(yaml.safe_dump({"name": "s", "duration_s": 10, "seed": 1, "mgc": mgc,
                                 "cyber": {"h_s": 0.2, "up": {"delay_s": 0.0}, "down": {"delay_s": 0.1}}}))
    return p


@pytest.mark.parametrize("pi, field", [({"kp_f": 1.0, "ki_f": 0.2, "kp_v": 1.0}, "mgc.pi.ki_v"),
                                       ({**GAINS, "kp_f": -1.0}, "mgc.pi.kp_f"),
                                       ({**GAINS, "kd_f": 1.0}, "mgc.pi.kd_f")])
def test_mgc_pi_bad_input_names_the_field(tmp_path, pi, field):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(_scenario(tmp_path, {"pi": pi}))
    assert field in str(exc.value)


def test_contract_of_an_external_run(tmp_path):
    sc = load_scenario(_scenario(tmp_path, {"pi": GAINS}))
    assert sc.mgc_pi == GAINS
    assert parse_external(["mgc", "lc_G1, lc_G2", "mgc"]) == ["mgc", "lc_G1", "lc_G2"]
    out = tmp_path / "run"
    run = GraphRun(resolve_run_config(sc), sc.raw, out, domain_id=42, external=["mgc"], join_timeout_s=30,
                   log=lambda *_: None)
    plan = run.prepare()
    assert "mgc" not in [n.name for n in plan] and "plant" in [n.name for n in plan]
    c = json.loads((out / "contract.json").read_text())
    assert c["contract"] == "1.0" and c["external"] == ["mgc"] and c["ros"]["domain_id"] == 42
    assert c["timeouts"]["startup_s"] == 30.0 and c["auth"] == {"enabled": True, "scheme": "mgncs-auth/2",
                                                                 "key_file": "run.key"}
    assert (out / "run.key").stat().st_mode & 0o077 == 0
    # the controller data from the case file itself: ratings, W_i = S_i / sum S, the scenario's gains
    case = yaml.safe_load((REPO / "ros_ws/src/sim_plant/sim_plant/cases/ieee13_microgrid.yaml").read_text())
    ctrl = c["controller"]
    assert {k: ctrl[k] for k in GAINS} == GAINS
    gens = c["generators"]
    assert gens == ctrl["generators"] == ["G1", "G2", "G3"] and c["sources"] == ["PCC", *gens]
    s_kva = [g["s_kva"] for g in case["generators"]] if isinstance(case["generators"], list) else \
        [case["generators"][g]["s_kva"] for g in gens]
    assert ctrl["weights"] == pytest.approx([s / sum(s_kva) for s in s_kva], rel=1e-15)
    assert math.isclose(sum(ctrl["weights"]), 1.0, rel_tol=1e-15)
    assert c["roles"]["mgc"]["publishes"] == ["/sync/done", "/mgc/command", "/mgc/round", "/run/events"]
    assert c["topics"]["/mgc/round"]["readers"] == 3 + 1  # three LCs and the recorder
    run.domain_id = 42
    text = "\n".join(run.external_instructions())
    assert "ROS_DOMAIN_ID=42" in text and f"contract:={out / 'contract.json'}" in text and "within 30 s" in text


def test_the_launcher_refuses_bad_external_names(tmp_path):
    sc = load_scenario(_scenario(tmp_path, {}))
    base = resolve_run_config(sc)
    with pytest.raises(LaunchError, match="--external plant: not a participant"):
        GraphRun(base, sc.raw, tmp_path / "a", external=["plant"])
    with pytest.raises(LaunchError, match="--external lc_G9: not a participant"):
        GraphRun(base, sc.raw, tmp_path / "b", external=["lc_G9"])
    with pytest.raises(LaunchError, match="--join-timeout-s"):
        GraphRun(base, sc.raw, tmp_path / "c", external=["mgc"], join_timeout_s=0)


def test_mac_scheme_as_documented(tmp_path):
    from rclpy.serialization import deserialize_message, serialize_message

    from microgrid_interfaces.msg import Command

    key = create_key_file(tmp_path / "k")
    # the documented key id and tag, from the text of §6 (not from auth.py)
    kid = hashlib.sha256(b"mgncs-key-id\x00" + key).hexdigest()[:16]
    msg = Command(sample_index=7, target="G2", sampled_time_s=3.01, sent_time_s=3.01, delivered_time_s=math.nan,
                  applied_time_s=math.nan, scheduled_time_s=3.01, p_des_pu=0.5, q_des_pu=0.1, delta_f_pu=1e-3,
                  delta_v_pu=-2e-3)
    signer = Signer("mgc", key, seq0=123)
    signer.fill(msg.auth)
    data = serialize_message(msg)
    assert data[:4] == b"\x00\x01\x00\x00"
    tag = hashlib.blake2s(b"mgncs-auth/2\x00" + b"/mgc/command" + b"\x00" + data[:-32], key=key,
                          digest_size=32).digest()
    assert msg.auth.key_id == kid and compute_mac(key, "/mgc/command", data) == tag
    assert signer.sign("/mgc/command", data) == data[:-32] + tag
    # the example's own implementation (no mgncs import) signs the same bytes
    spec = importlib.util.spec_from_file_location("external_mgc", REPO / "examples/external_mgc/external_mgc.py")
    ex = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ex)
    a = ex.Auth("mgc", key)
    a.seq = 123
    # (its own serialisation: CDR alignment padding is not zeroed by the serializer, so two serialisations of
    # one message may differ in a padding byte; the MAC covers the bytes sent, whichever they are)
    out = a.sign("/mgc/command", msg)
    assert a.key_id == kid and out[-32:] == hashlib.blake2s(b"mgncs-auth/2\x00" + b"/mgc/command" + b"\x00" + out[:-32],
                                                            key=key, digest_size=32).digest()
    got, ref = deserialize_message(out, Command), deserialize_message(data, Command)
    for f in ("sample_index", "target", "sampled_time_s", "p_des_pu", "q_des_pu", "delta_f_pu", "delta_v_pu"):
        assert getattr(got, f) == getattr(ref, f), f
    assert (got.auth.sender_id, got.auth.key_id, got.auth.seq) == (ref.auth.sender_id, ref.auth.key_id, ref.auth.seq)
    b = ex.Auth("cyber_link", key)
    assert b.verify("/mgc/command", data[:-32] + tag, Command, ["mgc"]) is not None
    assert b.verify("/mgc/command", data[:-32] + tag, Command, ["mgc"]) is None  # the same seq again: a replay
    bad = data[:-32] + tag[:-1] + bytes([tag[-1] ^ 1])
    assert ex.Auth("x", key).verify("/mgc/command", bad, Command, ["mgc"]) is None
    assert ex.Auth("x", key).verify("/mgc/command", data[:-32] + tag, Command, ["lc_G1"]) is None  # not allowed
    assert ex.Auth("x", key).verify("/mgc/round", data[:-32] + tag, Command, ["mgc"]) is None  # other topic
