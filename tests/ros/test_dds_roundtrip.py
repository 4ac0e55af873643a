"""A Measurement crosses real Fast DDS between two OS processes with every field intact."""

from __future__ import annotations

import json
import math
import subprocess
import time
from pathlib import Path

import pytest

NODE = str(Path(__file__).with_name("dds_roundtrip_node.py"))

# Values chosen to catch truncation, rounding, sign and width errors in the (de)serialisation.
SENT = {
    "sample_index": 2**63 + 12345,  # needs all 64 bits of the uint64
    "source": "G1",
    "sampled_time_s": 1.25,
    "sent_time_s": 1.2500000000000002,  # 1 ulp above sampled_time_s
    "delivered_time_s": 1.2871234567890123,
    "applied_time_s": 1.3,
    "p_pu": 0.123456789012345678,
    "q_pu": -0.5,
    "v_pu": 1.0000000000000002,
    "f_pu": math.nan,  # an unused field is NaN by convention
    "values": [1e-300, -0.0, 3.5, math.inf],
    "names": ["delta_rad", "omega_pu", "x", "inf"],
}
FLOATS = ("sampled_time_s", "sent_time_s", "delivered_time_s", "applied_time_s",
          "p_pu", "q_pu", "v_pu", "f_pu")


def _wire(spec: dict) -> dict:
    out = dict(spec)
    for f in FLOATS:
        out[f] = float(spec[f]).hex()
    out["values"] = [float(v).hex() for v in spec["values"]]
    return out


def _same_float(a: float, b: float) -> bool:
    """Bit-for-bit equality (NaN == NaN, -0.0 != 0.0)."""
    return a.hex() == b.hex()


@pytest.mark.ros
def test_measurement_roundtrip_between_processes(ros_env, ros_procs):
    t0 = time.monotonic()
    # Subscriber first; the publisher waits for the match, so the order does not matter for
    # correctness, only for speed.
    sub = ros_procs.start("sub", [ros_env.python, NODE, "sub", "20"])
    pub = ros_procs.start("pub", [ros_env.python, NODE, "pub", "24", json.dumps(_wire(SENT))])
    assert sub.pid != pub.pid

    try:
        rc = sub.wait(timeout=22)
    except subprocess.TimeoutExpired:
        rc = None
    sub_out, sub_err = ros_procs.output("sub")
    pub_out, pub_err = ros_procs.output("pub")
    diag = (f"domain {ros_env.domain_id}\n--- sub stdout\n{sub_out}\n--- sub stderr\n{sub_err}\n"
            f"--- pub stdout\n{pub_out}\n--- pub stderr\n{pub_err}")
    assert rc == 0, f"subscriber exit code {rc}\n{diag}"
    assert pub.poll() is None, f"publisher died early (rc={pub.poll()})\n{diag}"
    ros_procs.stop("pub")

    lines = [ln for ln in sub_out.splitlines() if ln.startswith("RECEIVED ")]
    assert len(lines) == 1, diag
    got = json.loads(lines[0][len("RECEIVED "):])

    assert got["sample_index"] == SENT["sample_index"]
    assert got["source"] == SENT["source"]
    for f in FLOATS:
        assert _same_float(float.fromhex(got[f]), SENT[f]), (f, got[f], float(SENT[f]).hex())
    assert len(got["values"]) == len(SENT["values"])
    for g, s in zip(got["values"], SENT["values"], strict=True):
        assert _same_float(float.fromhex(g), s), (g, s)
    assert got["names"] == SENT["names"]
    assert "PUBLISHED" in pub_out
    assert time.monotonic() - t0 < 30.0
