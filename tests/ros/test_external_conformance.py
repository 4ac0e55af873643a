"""``mgncs check-participant mgc``: the example external MGC keeps every rule of the participant
contract; broken variants of it (commands with a wrong sample index, unsigned messages) fail, and the
report names the rule they break."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.ros, pytest.mark.slow]

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "external_mgc" / "external_mgc.py"


def check(ros_env, ros_procs, out: Path, *example_params: str, ours: bool = False) -> tuple[int | None, str, dict]:
    """Run the check and the example (or the bench's own MGC) against it; (exit status, output, report)."""
    argv = [ros_env.python, "-m", "analysis.cli", "check-participant", "mgc", "--out", str(out),
            "--domain-id", str(ros_env.domain_id), "--join-timeout-s", "60"]
    t0 = time.monotonic()
    chk = ros_procs.start("check", argv)
    while not (out / "contract.json").exists():
        assert chk.poll() is None, f"check ended before writing contract.json\n{ros_procs.output('check')}"
        assert time.monotonic() - t0 < 60
        time.sleep(0.1)
    if ours:  # the reference: the bench's MGC node, reading the run_config.json the check writes beside
        while not (out / "run_config.json").exists():
            time.sleep(0.05)
        argv = [ros_env.python, "-m", "microgrid_graph.nodes.mgc", "--ros-args", "-r", "__node:=mgc",
                "-p", f"config:={out / 'run_config.json'}", "-p", f"output_dir:={out}"]
    else:
        params = [f"contract:={out / 'contract.json'}", *example_params]
        argv = [ros_env.python, str(EXAMPLE), "--ros-args", *[a for p in params for a in ("-p", p)]]
    ros_procs.start("example", argv)
    try:
        rc = chk.wait(timeout=90)
    except subprocess.TimeoutExpired:
        rc = None
    text = "\n".join(ros_procs.output("check"))
    ros_procs.stop("check")
    ros_procs.stop("example")
    report = json.loads((out / "conformance.json").read_text()) if (out / "conformance.json").exists() else {}
    who = "the bench's own MGC" if ours else " ".join(example_params) or "(example as is)"
    print(f"check-participant, {who}: exit {rc}, broken "
          f"{report.get('broken')}, {time.monotonic() - t0:.1f} s")
    return rc, text, report


@pytest.mark.parametrize("ours", [False, True], ids=["example", "bench_mgc"])
def test_the_example_and_the_bench_mgc_keep_every_rule(ros_env, ros_procs, tmp_path, ours):
    """The bench's own MGC is the reference implementation of the rules: it must pass as the example does."""
    rc, text, report = check(ros_env, ros_procs, tmp_path / "ok", ours=ours)
    assert rc == 0, text
    assert report["passed"] and report["broken"] == [] and report["contract"] == "1.0"
    assert all(r["kept"] for r in report["rules"].values()) and len(report["rules"]) >= 10
    assert {"answers_every_step", "within_deadline", "correct_sample_indices", "signed", "no_stray_topics"} \
        <= set(report["rules"])
    md = (tmp_path / "ok" / "conformance.md").read_text()
    assert "**PASSED**" in md and "| `signed` | yes |" in md
    assert "PASSED (0 of" in text


@pytest.mark.parametrize("fault, rule", [("wrong_sample_index", "correct_sample_indices"), ("unsigned", "signed")])
def test_a_broken_variant_fails_naming_the_rule(ros_env, ros_procs, tmp_path, fault, rule):
    rc, text, report = check(ros_env, ros_procs, tmp_path / fault, f"fault:={fault}")
    assert rc == 1, text
    assert not report["passed"] and rule in report["broken"], report["broken"]
    assert not report["rules"][rule]["kept"] and report["rules"][rule]["details"]
    assert f"FAIL {rule}" in text
    md = (tmp_path / fault / "conformance.md").read_text()
    assert "**FAILED**" in md and f"| `{rule}` | **NO** |" in md
    if fault == "wrong_sample_index":  # a wrong index breaks only what it should: the node is otherwise sound
        assert report["rules"]["signed"]["kept"] and report["rules"]["answers_every_step"]["kept"]
