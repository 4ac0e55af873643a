"""``mgncs check-participant mgc --out DIR``: a short scripted lockstep exchange against an external
MGC, the bench playing every other role (the plant's steps, the cyber link's deliveries and loss notice,
the LCs' reading of /mgc/round), and a report of each rule of the participant contract
(docs/participant_contract.md) the node keeps or breaks: DIR/conformance.json and DIR/conformance.md.

The script: ``steps`` samples at h = 0.25 s (a binary fraction, so that t_k + h is t_{k+1} exactly and
the deadline's place in the order of events is not a rounding accident); every report delivered
``UP_DELAY_S`` after its sample, except the G2 report of sample ``LOSS_STEP``, announced lost, so that
set is incomplete and is computed at its deadline t_k + h with G2's latest values (contract §5.3). What
the bench checks is what the contract prescribes for any tuning: the PI gains are the device's own, so
delta_f / delta_v are only checked to be finite and common to the generators of a set, while the
dispatch p_des = W_i sum P is checked exactly.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from .auth import MAC_BYTES, Signer, Verifier, create_key_file, key_id
from .contract import CONTRACT_FILE, CONTRACT_VERSION, build_contract, role_topics, write_contract
from .names import (
    LINK,
    MGC,
    PLANT,
    TOPIC_DONE,
    TOPIC_LOSS,
    TOPIC_MGC_COMMAND,
    TOPIC_MGC_MEASUREMENT,
    TOPIC_MGC_ROUND,
    TOPIC_STEP,
)

H_S = 0.25
UP_DELAY_S = 0.0625   # emulated uplink delay of every report (binary fraction: exact sums)
LOSS_STEP = 5
LATE_WINDOW_S = 5.0   # after the deadline: how long a late DONE is still waited for
LOST_SOURCE = "G2"
READY, STEP, DONE, END = 0, 1, 2, 3
# ROS's own topics every rclpy node has (not strays)
ROS_TOPICS = {"/rosout", "/parameter_events"}

RULES = {
    "ready": "announces READY on /sync/done before the first step (contract §5.1)",
    "answers_every_step": "answers DONE for every step, with its own name, the step's index and time (§5.2)",
    "within_deadline": "each DONE comes within the deadline (wall s) after the STEP (§5.5)",
    "signed": "every message it publishes carries its sender id, the run's key id and a valid MAC (§6)",
    "sequence_increasing": "its sequence numbers increase on every topic (§6.3)",
    "correct_sample_indices": "every command names a sample already announced and whose set the MGC could "
                              "compute, with that sample's time; no (sample, target) twice (§5.3)",
    "done_lists_commands": "the command lists of DONE and /mgc/round equal the commands it published in the "
                           "step (§5.2)",
    "one_command_per_generator": "every computed set has one command for each generator, with the same "
                                 "delta_f and delta_v (§4)",
    "compute_instants": "a complete set is computed at its last report's delivery, the set with a lost report "
                        "at its deadline t_k + h; sent_time_s says so and scheduled_time_s equals it (§5.3)",
    "dispatch_by_rating": "p_des_pu = W_i * sum P and q_des_pu = W_i * sum Q of the set's values (§4)",
    "end_ack": "acknowledges END (kind END, status exit) on /sync/done (§5.4)",
    "no_stray_topics": "publishes only on the topics of its role (§3)",
}


class CheckError(RuntimeError):
    """Bad input or set-up (exit 2)."""


@dataclass
class Rule:
    name: str
    kept: bool = True
    details: list[str] = field(default_factory=list)

    def fail(self, text: str) -> None:
        self.kept = False
        if len(self.details) < 10:
            self.details.append(text)


def _values(k: int, src: str, controller: dict) -> tuple[float, float]:
    """Synthetic measurements of sample k: small deviations from the operating point (every value a
    different float, so that a wrong sample's values would show in the dispatch)."""
    if src == "PCC":
        return 1.0 - 0.001 * math.sin(0.7 * k + 0.1), 1.0 + 0.002 * math.cos(0.3 * k)
    i = controller["generators"].index(src)
    return (controller["p_des0_pu"][i] * (1.0 + 0.01 * math.sin(k + i)),
            controller["q_des0_pu"][i] * (1.0 + 0.02 * math.cos(k - i)))


class Bench:
    """The bench node: plant, cyber link and LC reader in one rclpy node, with the run's key."""

    def __init__(self, name: str, contract: dict, key: bytes | None, context):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from microgrid_interfaces.msg import Command, LossNotice, Measurement, SyncStep

        from .qos import protocol_qos

        self.M = {"Command": Command, "LossNotice": LossNotice, "Measurement": Measurement, "SyncStep": SyncStep}
        self.name, self.contract = name, contract
        self.node = rclpy.create_node("mgncs_conformance_bench", context=context)
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        q = protocol_qos()
        enabled = key is not None
        self.signers = {PLANT: Signer(PLANT, key, enabled=enabled), LINK: Signer(LINK, key, enabled=enabled)}
        self.verifier = Verifier(key, enabled=enabled, clock=None) if enabled else None
        self.key_id = key_id(key) if enabled else ""
        self.pubs = {t: self.node.create_publisher(ty, t, q) for t, ty in
                     ((TOPIC_STEP, SyncStep), (TOPIC_MGC_MEASUREMENT, Measurement), (TOPIC_LOSS, LossNotice))}
        self.received: list[tuple[float, str, object, str | None]] = []  # (wall, topic, msg, auth problem)
        self._last_seq: dict[str, int] = {}
        self.seq_problems: list[str] = []
        for topic, ty in ((TOPIC_DONE, SyncStep), (TOPIC_MGC_COMMAND, Command), (TOPIC_MGC_ROUND, SyncStep)):
            self.node.create_subscription(ty, topic, self._on_raw(topic, ty), q, raw=True)

    def _on_raw(self, topic: str, ty):
        from rclpy.serialization import deserialize_message

        def cb(data) -> None:
            data = bytes(data)
            try:
                msg = deserialize_message(data, ty)
            except Exception as exc:  # noqa: BLE001 - untrusted bytes
                self.received.append((time.monotonic(), topic, None, f"malformed ({type(exc).__name__})"))
                return
            problem = None
            a = msg.auth
            if a.sender_id != self.name:
                problem = f"sender_id {a.sender_id!r}"
            elif self.verifier is not None:
                if len(data) < 4 + MAC_BYTES:
                    problem = "too short"
                else:
                    problem = self.verifier.check_mac(topic, data, a.key_id)
                    if problem == "unknown_key":
                        problem = f"unknown_key (key_id {a.key_id!r}, the run's is {self.key_id!r})"
            last = self._last_seq.get(topic)
            if last is not None and a.seq <= last:
                self.seq_problems.append(f"{topic}: seq {a.seq} after {last}")
            self._last_seq[topic] = max(a.seq, last or 0)
            self.received.append((time.monotonic(), topic, msg, problem))
        return cb

    def publish(self, sender: str, topic: str, msg) -> None:
        from rclpy.serialization import serialize_message

        s = self.signers[sender]
        s.fill(msg.auth)
        self.pubs[topic].publish(s.sign(topic, serialize_message(msg)))

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            self.executor.spin_once(timeout_sec=min(left, 0.02))

    def spin_until(self, pred, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > end:
                return False
            self.executor.spin_once(timeout_sec=0.02)
        return True

    def matched(self) -> bool:
        return all(p.get_subscription_count() >= 1 for p in self.pubs.values())

    def publishers_of(self, name: str) -> list[str]:
        try:
            return sorted(t for t, _ in self.node.get_publisher_names_and_types_by_node(name, "/"))
        except Exception:  # noqa: BLE001 - the node has gone
            return []


@dataclass
class CheckResult:
    name: str
    rules: dict[str, Rule]
    steps: int
    answer_wall_s: list[float]
    out_dir: Path
    passed: bool = False

    def to_dict(self) -> dict:
        return {"participant": self.name, "contract": CONTRACT_VERSION, "steps": self.steps, "h_s": H_S,
                "passed": self.passed,
                "broken": [r.name for r in self.rules.values() if not r.kept],
                "answer_wall_s": {"max": max(self.answer_wall_s, default=None),
                                  "mean": (sum(self.answer_wall_s) / len(self.answer_wall_s))
                                  if self.answer_wall_s else None},
                "rules": {n: {"kept": r.kept, "rule": RULES[n], "details": r.details} for n, r in self.rules.items()}}

    def markdown(self) -> str:
        d = self.to_dict()
        lines = [f"# Conformance of `{self.name}` (participant contract {CONTRACT_VERSION})", "",
                 f"**{'PASSED' if self.passed else 'FAILED'}**: {self.steps} lockstep steps at h = {H_S} s, "
                 f"a lost report at step {LOSS_STEP}; answer time max "
                 f"{(d['answer_wall_s']['max'] or math.nan) * 1e3:.1f} ms.", "",
                 "| rule | kept | what | details |", "| --- | --- | --- | --- |"]
        for n, r in self.rules.items():
            det = "; ".join(r.details).replace("|", "\\|")
            lines.append(f"| `{n}` | {'yes' if r.kept else '**NO**'} | {RULES[n]} | {det} |")
        return "\n".join(lines) + "\n"


def check_participant(name: str, cfg, out_dir: Path, steps: int = 12, deadline_s: float = 2.0,
                      join_timeout_s: float = 120.0, domain_id: int | None = None, isolation: bool = True,
                      log=print) -> CheckResult:
    """Run the scripted exchange against the external ``name`` (only ``mgc`` is scripted in contract 1.0).
    ``cfg``: a RunConfig giving the case and generators (its cyber settings are replaced by the script's)."""
    from . import domain as domains

    if name != MGC:
        raise CheckError(f"check-participant {name}: only the mgc role is scripted (contract {CONTRACT_VERSION}); "
                         f"participants: {', '.join(cfg.participants)}")
    if steps < LOSS_STEP + 3:
        raise CheckError(f"--steps must be >= {LOSS_STEP + 3} (the script loses a report at step {LOSS_STEP})")
    if not (math.isfinite(deadline_s) and deadline_s > 0):
        raise CheckError(f"--deadline-s must be > 0 (got {deadline_s})")
    out_dir = Path(out_dir).resolve()
    if out_dir.exists() and any(out_dir.iterdir()):
        raise CheckError(f"--out {out_dir}: not empty; choose an empty or new directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    own_lock = False
    if domain_id is None:
        domain_id, own_lock = domains.acquire_domain_id(f"mgncs check-participant -> {out_dir}"), True
    try:
        return _check(name, cfg, out_dir, steps, deadline_s, join_timeout_s, domain_id, isolation, log)
    finally:
        if own_lock:
            domains.release_domain_id(domain_id)


def _script_config(cfg, steps: int):
    from .run_config import AuthSpec

    sc = cfg.scenario
    ph = sc.phases[0]
    phase = ph.model_copy(update={"start_s": 0.0, "h_s": H_S})
    scenario = sc.model_copy(update={"name": "conformance", "duration_s": steps * H_S, "phases": [phase],
                                     "events": [], "perturbations": [], "mgc_deadline_s": None})
    # match_s: the bench has one reader per topic where a run has more (/mgc/round: one per LC), so a node
    # that waits for the run's reader counts would wait the whole match timeout
    timeouts = cfg.timeouts.model_copy(update={"match_s": 2.0})
    return cfg.model_copy(update={"scenario": scenario, "recorder": False, "timeouts": timeouts,
                                  "auth": AuthSpec(enabled=True, key_file="run.key")})


def _check(name, cfg, out, steps, deadline_s, join_timeout_s, domain_id, isolation, log) -> CheckResult:
    import rclpy
    from rclpy.context import Context

    cfg = _script_config(cfg, steps)
    key = create_key_file(out / "run.key")
    contract = build_contract(cfg, domain_id, [name], isolation)
    # The bench has one reader per topic (no recorder, one LC-side reader of /mgc/round).
    for t in contract["topics"].values():
        t["readers"] = min(t["readers"], 1)
    write_contract(out / CONTRACT_FILE, contract)
    cfg.dump(out / "run_config.json")  # the bench's own MGC can be checked too (-p config:=DIR/run_config.json)
    ctrl = contract["controller"]
    gens, sources = contract["generators"], contract["sources"]
    os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    if isolation:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    log(f"mgncs check-participant {name}: contract {CONTRACT_VERSION}, ROS_DOMAIN_ID={domain_id}, out {out}")
    log(f"  start the node under test within {join_timeout_s:g} s:")
    log(f"    export ROS_DOMAIN_ID={domain_id} RMW_IMPLEMENTATION=rmw_fastrtps_cpp"
        + (" ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST" if isolation else ""))
    log(f"    YOUR_MGC_NODE --ros-args -r __node:={name} -p contract:={out / CONTRACT_FILE}   # key {out / 'run.key'}")
    rules = {n: Rule(n) for n in RULES}
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        bench = Bench(name, contract, key, ctx)
        S, Meas, Loss = bench.M["SyncStep"], bench.M["Measurement"], bench.M["LossNotice"]

        def got(topic, pred=lambda m: True, valid=True):
            return [(w, m) for w, t, m, p in bench.received
                    if t == topic and m is not None and (p is None or not valid) and pred(m)]

        # A READY that fails authentication still says the node is there: the exchange goes on, and the
        # rules say what was wrong.
        if not bench.spin_until(lambda: got(TOPIC_DONE, lambda m: m.kind == READY, valid=False) and bench.matched(),
                                join_timeout_s):
            rules["ready"].fail(f"no READY from {name} within {join_timeout_s:g} s")
            for r in rules.values():
                if r.name != "ready":
                    r.fail("not checked: the node did not join")
            return _finish(name, rules, 0, [], out, log)
        if not got(TOPIC_DONE, lambda m: m.kind == READY):
            rules["ready"].fail("its READY was rejected (see signed)")
        log(f"  {name} is READY: {steps} steps")
        bench.spin(0.3)  # its READY repeats; let its subscriptions match ours (transient-local covers the rest)
        answer_wall: list[float] = []
        latest: dict[str, tuple] = {}
        expected: dict[int, dict] = {}  # sample -> {"t_k", "values", "sent"}
        for k in range(steps):
            t_k = k * H_S
            final = k == steps - 1
            nxt = steps * H_S if final else (k + 1) * H_S
            vals = {src: _values(k, src, ctrl) for src in sources}
            t0 = time.monotonic()
            bench.publish(PLANT, TOPIC_STEP, S(step_index=k, time_s=t_k, next_time_s=nxt, participant=PLANT, done=False,
                                               kind=STEP, final=final, h_s=H_S, clock_mode="lockstep", rate=1.0,
                                               wall_epoch_s=math.nan))
            for src in sources:
                if k == LOSS_STEP and src == LOST_SOURCE:
                    bench.publish(LINK, TOPIC_LOSS, Loss(leg="up", endpoint=src, sample_index=k, sampled_time_s=t_k,
                                                         sent_time_s=t_k, reason="random"))
                    continue
                f_or_p, v_or_q = vals[src]
                pcc = src == "PCC"
                bench.publish(LINK, TOPIC_MGC_MEASUREMENT, Meas(
                    sample_index=k, source=src, sampled_time_s=t_k, sent_time_s=t_k,
                    delivered_time_s=t_k + UP_DELAY_S, applied_time_s=math.nan,
                    p_pu=math.nan if pcc else f_or_p, q_pu=math.nan if pcc else v_or_q,
                    v_pu=v_or_q if pcc else math.nan, f_pu=f_or_p if pcc else math.nan))
            have = dict(vals)
            if k == LOSS_STEP:
                have[LOST_SOURCE] = latest[LOST_SOURCE]
                expected[k] = {"t_k": t_k, "values": have, "sent": t_k + H_S}
            else:
                expected[k] = {"t_k": t_k, "values": have, "sent": t_k + UP_DELAY_S}
            latest.update({s: v for s, v in vals.items() if not (k == LOSS_STEP and s == LOST_SOURCE)})
            def answered(k=k):
                return got(TOPIC_DONE, lambda m: m.kind == DONE and m.step_index == k, valid=False)

            if bench.spin_until(answered, deadline_s):
                answer_wall.append(time.monotonic() - t0)
            else:
                rules["within_deadline"].fail(f"step {k}: no DONE within {deadline_s:g} s")
                # a late answer still counts for answers_every_step (LATE_WINDOW_S more)
                if not bench.spin_until(answered, LATE_WINDOW_S):
                    rules["answers_every_step"].fail(f"step {k}: no DONE within {deadline_s + LATE_WINDOW_S:g} s")
                    break  # a plant would stall here
            bench.spin(0.02)  # the round's last messages
        bench.publish(PLANT, TOPIC_STEP, S(step_index=steps, time_s=steps * H_S, next_time_s=math.nan,
                                           participant=PLANT, done=False, kind=END, clock_mode="lockstep", rate=1.0,
                                           wall_epoch_s=math.nan, status="completed"))
        acked = bench.spin_until(lambda: got(TOPIC_DONE, lambda m: m.kind == END, valid=False),
                                 float(contract["timeouts"]["end_ack_s"]))
        if acked and not got(TOPIC_DONE, lambda m: m.kind == END):
            rules["end_ack"].fail("its END acknowledgement was rejected (see signed)")
        elif not acked:
            rules["end_ack"].fail(f"no END acknowledgement within {contract['timeouts']['end_ack_s']:g} s")
        elif not all(m.status == "exit" for _, m in got(TOPIC_DONE, lambda m: m.kind == END)):
            rules["end_ack"].fail("END acknowledged with a status other than 'exit'")
        _judge(bench, rules, name, gens, ctrl, expected, steps, got)
        return _finish(name, rules, steps, answer_wall, out, log)
    finally:
        try:
            rclpy.shutdown(context=ctx)
        except Exception:  # noqa: BLE001
            pass


def _judge(bench, rules, name, gens, ctrl, expected, steps, got) -> None:
    # signed / sequence numbers / strays
    bad = [(t, p) for _, t, _, p in bench.received if p]
    for t, p in bad[:5]:
        rules["signed"].fail(f"{t}: {p}")
    if bad:
        rules["signed"].details.insert(0, f"{len(bad)} of {len(bench.received)} messages rejected")
    for s in bench.seq_problems[:5]:
        rules["sequence_increasing"].fail(s)
    allowed = set(role_topics(name, gens)["publishes"]) | ROS_TOPICS
    stray = [t for t in bench.publishers_of(name) if t not in allowed]
    if stray:
        rules["no_stray_topics"].fail(f"publishes on {', '.join(stray)}")
    # answers
    dones = {}
    for _, m in got(TOPIC_DONE, lambda m: m.kind == DONE):
        if m.participant != name:
            rules["answers_every_step"].fail(f"DONE names participant {m.participant!r}")
        if m.step_index in dones:
            continue
        dones[int(m.step_index)] = m
        if m.step_index < steps and (m.time_s != expected[int(m.step_index)]["t_k"] or not m.done):
            rules["answers_every_step"].fail(f"step {m.step_index}: DONE with time_s {m.time_s!r}, done {m.done}")
    missing = [k for k in range(steps) if k not in dones]
    if missing:
        rules["answers_every_step"].fail(f"no DONE for steps {missing[:10]}")
    if not got(TOPIC_DONE, lambda m: m.kind == READY):
        rules["ready"].fail("no READY")
    rounds = {int(m.step_index): m for _, m in got(TOPIC_MGC_ROUND, lambda m: m.kind == DONE)}
    # Commands and DONEs travel on different topics, whose relative arrival order DDS does not define: a
    # command belongs to the step whose DONE lists it (contract §5.2), and every command is listed once.
    cmd_by_key: dict[tuple[int, str], list] = {}
    for _, c in got(TOPIC_MGC_COMMAND):
        cmd_by_key.setdefault((int(c.sample_index), c.target), []).append(c)
    listed_all: list[tuple[int, str]] = []
    by_step = {}
    for k, d in sorted(dones.items()):
        listed = list(zip((int(x) for x in d.command_samples), d.command_targets, strict=False))
        listed_all += listed
        r = rounds.get(k)
        if r is None:
            rules["done_lists_commands"].fail(f"step {k}: no /mgc/round")
        elif list(zip((int(x) for x in r.command_samples), r.command_targets, strict=False)) != listed:
            rules["done_lists_commands"].fail(f"step {k}: /mgc/round lists differ from DONE's")
        for j, g in listed:
            if j > k:
                rules["correct_sample_indices"].fail(f"step {k}: lists a command of sample {j} (not announced yet)")
            elif j in expected and k != j + (1 if j == LOSS_STEP else 0):
                rules["compute_instants"].fail(f"sample {j}, {g}: issued in step {k}, due in step "
                                               f"{j + (1 if j == LOSS_STEP else 0)}")
        by_step[k] = [c for key in listed for c in cmd_by_key.get(key, [])[:1]]
    unlisted = sorted(set(cmd_by_key) - set(listed_all))
    not_sent = sorted(set(listed_all) - set(cmd_by_key))
    twice = sorted({x for x in listed_all if listed_all.count(x) > 1})
    if unlisted:
        rules["done_lists_commands"].fail(f"published but in no DONE: {unlisted[:6]}")
    if not_sent:
        rules["done_lists_commands"].fail(f"listed but never published: {not_sent[:6]}")
    if twice:
        rules["done_lists_commands"].fail(f"listed twice: {twice[:6]}")
    seen = set()
    for key, cs in cmd_by_key.items():
        if len(cs) > 1:
            rules["correct_sample_indices"].fail(f"{len(cs)} commands for sample {key[0]}, {key[1]}")
    for k, cmds in sorted(by_step.items()):
        by_sample: dict[int, list] = {}
        for c in cmds:
            j = int(c.sample_index)
            if j > k or j not in expected:
                rules["correct_sample_indices"].fail(f"step {k}: command for sample {j} (not announced yet)")
                continue
            seen.add((j, c.target))
            if c.sampled_time_s != expected[j]["t_k"]:
                rules["correct_sample_indices"].fail(f"sample {j}: sampled_time_s {c.sampled_time_s!r}, the sample "
                                                     f"was at {expected[j]['t_k']!r}")
            by_sample.setdefault(j, []).append(c)
        for j, cs in by_sample.items():
            if sorted(c.target for c in cs) != sorted(gens):
                rules["one_command_per_generator"].fail(f"sample {j}: targets {sorted(c.target for c in cs)}")
            if len({(c.delta_f_pu, c.delta_v_pu) for c in cs}) != 1 or not all(
                    math.isfinite(c.delta_f_pu) and math.isfinite(c.delta_v_pu) for c in cs):
                rules["one_command_per_generator"].fail(f"sample {j}: delta_f/delta_v differ or are not finite")
            exp = expected[j]
            for c in cs:
                if c.sent_time_s != exp["sent"] or c.scheduled_time_s != c.sent_time_s:
                    rules["compute_instants"].fail(f"sample {j} {c.target}: sent_time_s {c.sent_time_s!r}, "
                                                   f"scheduled {c.scheduled_time_s!r}, expected {exp['sent']!r}")
                if c.target in gens:
                    i = gens.index(c.target)
                    import numpy as np  # the contract's sum: numpy's, over the generators in case order

                    p_tot = float(np.sum([exp["values"][g][0] for g in gens]))
                    q_tot = float(np.sum([exp["values"][g][1] for g in gens]))
                    w = ctrl["weights"][i]
                    if not (math.isclose(c.p_des_pu, w * p_tot, rel_tol=1e-12, abs_tol=1e-15)
                            and math.isclose(c.q_des_pu, w * q_tot, rel_tol=1e-12, abs_tol=1e-15)):
                        rules["dispatch_by_rating"].fail(f"sample {j} {c.target}: p_des {c.p_des_pu!r}, q_des "
                                                         f"{c.q_des_pu!r}; W_i sum P = {w * p_tot!r}, "
                                                         f"W_i sum Q = {w * q_tot!r}")
    computed = {j for j, _ in seen}
    never = [j for j in range(steps) if j not in computed]
    if never:
        rules["compute_instants"].fail(f"sets never computed: samples {never[:10]}")


def _finish(name, rules, steps, answer_wall, out, log) -> CheckResult:
    res = CheckResult(name, rules, steps, answer_wall, out)
    res.passed = all(r.kept for r in rules.values())
    (out / "conformance.json").write_text(json.dumps(res.to_dict(), indent=1))
    (out / "conformance.md").write_text(res.markdown())
    for r in rules.values():
        log(f"  {'ok  ' if r.kept else 'FAIL'} {r.name}{'' if r.kept else ': ' + '; '.join(r.details[:3])}")
    log(f"mgncs check-participant {name}: {'PASSED' if res.passed else 'FAILED'} "
        f"({sum(not r.kept for r in rules.values())} of {len(rules)} rules broken); wrote {out / 'conformance.json'}, "
        "conformance.md")
    return res
