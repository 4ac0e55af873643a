#!/usr/bin/env python3
"""An external microgrid controller (MGC) for the mgncs bench: a device under test written against the
participant contract (docs/participant_contract.md, contract 1.0) alone.

It imports rclpy, numpy, the standard library and the message package ``microgrid_interfaces``, and
nothing of mgncs. Its PI tuning is its own (parameters ``kp_f``, ``ki_f``, ``kp_v``, ``ki_v``); the
dispatch weights, operating point, cyber phases, deadline and perturbations come from the run's
contract.json.

    python external_mgc.py --ros-args -p contract:=RUN/contract.json -p kp_f:=1.0 -p ki_f:=2.0 ...

Parameters for testing the bench itself (a misbehaving device):
    stop_after_steps:=N   answer the first N steps, then go silent (the process stays up until END)
    fault:=wrong_sample_index | unsigned | stray_topic
"""

from __future__ import annotations

import hashlib
import heapq
import hmac
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
import rclpy.executors
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message

from microgrid_interfaces.msg import Command, LossNotice, Measurement, SyncStep

READY, STEP, DONE, END = 0, 1, 2, 3
# Contract §5.3: at equal times reports are handled before deadlines, then by sample index, then by source.
REPORT, DEADLINE = 0, 1
MAC_BYTES = 32
DEFAULT_GAINS = {"kp_f": 1.5, "ki_f": 0.4, "kp_v": 1.5, "ki_v": 0.3}  # this device's tuning, not the case's
FAULTS = ("", "wrong_sample_index", "unsigned", "stray_topic")


def protocol_qos() -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


class Auth:
    """Contract §6: keyed BLAKE2s-256 over b"mgncs-auth/2\\0" + topic + b"\\0" + payload[:-32], in the
    payload's last 32 bytes; per-sender sequence numbers from the wall clock in ns."""

    def __init__(self, sender_id: str, key: bytes | None):
        self.sender_id, self.key = sender_id, key
        self.key_id = "" if key is None else hashlib.sha256(b"mgncs-key-id\0" + key).hexdigest()[:16]
        self.seq = time.time_ns()
        self.last_seq: dict[tuple[str, str], int] = {}
        self.rejected = 0

    def _tag(self, topic: str, data: bytes) -> bytes:
        h = hashlib.blake2s(b"mgncs-auth/2\0", key=self.key, digest_size=MAC_BYTES)
        h.update(topic.encode() + b"\0")
        h.update(data[:-MAC_BYTES])
        return h.digest()

    def sign(self, topic: str, msg, unsigned: bool = False) -> bytes:
        msg.auth.sender_id, msg.auth.key_id, msg.auth.seq = self.sender_id, self.key_id, self.seq
        msg.auth.mac = [0] * MAC_BYTES
        self.seq += 1
        data = serialize_message(msg)
        if self.key is None or unsigned:
            return data
        return data[:-MAC_BYTES] + self._tag(topic, data)

    def verify(self, topic: str, data: bytes, msg_type, senders: list[str]):
        """The message, or None (dropped): bad MAC, unknown key or sender, or a sequence number not above
        the sender's last on this topic (DDS reliable delivery keeps each writer's order)."""
        try:
            msg = deserialize_message(data, msg_type)
        except Exception:  # noqa: BLE001 - untrusted bytes
            self.rejected += 1
            return None
        a = msg.auth
        ok = a.sender_id in senders
        if ok and self.key is not None:
            ok = a.key_id == self.key_id and hmac.compare_digest(self._tag(topic, data), data[-MAC_BYTES:])
        last = self.last_seq.get((a.sender_id, topic))
        if ok and last is not None and a.seq <= last:
            ok = False
        if not ok:
            self.rejected += 1
            return None
        self.last_seq[a.sender_id, topic] = a.seq
        return msg


class SampleSets:
    """Contract §5.3, the MGC's rules: a sample set is computed when its last report is delivered, or at
    its deadline with the latest values of the missing reporters; reports of computed samples are stale."""

    def __init__(self, contract: dict, gains: dict[str, float]):
        c = contract["controller"]
        self.sources, self.gens = list(contract["sources"]), list(c["generators"])
        self.weights = [float(w) for w in c["weights"]]
        self.f_op, self.v_op = float(c["f_op_pu"]), float(c["v_pcc_op_pu"])
        self.kp_f, self.ki_f, self.kp_v, self.ki_v = (float(gains[g]) for g in ("kp_f", "ki_f", "kp_v", "ki_v"))
        self.phases = [(float(p["start_s"]), float(p["h_s"])) for p in contract["phases"]]
        self.deadline_s = contract["mgc_deadline_s"]
        self.perts = sorted(((p["at_s"], p["delta_f_pu"], p["delta_v_pu"]) for p in contract["perturbations"]),
                            key=lambda p: p[0])
        self.n_pert = 0
        self.int_f = self.int_v = 0.0
        self.h_s = self.phases[0][1]
        self.heap: list = []
        self.sample_time: dict[int, float] = {}
        self.pending: dict[int, dict[str, tuple]] = {}
        self.sched: dict[int, float] = {}
        self.latest: dict[str, tuple[int, tuple]] = {}
        self.last_computed = -1
        self.computed = 0

    def add_sample(self, k: int, t_k: float, h_s: float) -> None:
        self.sample_time[k] = t_k
        d = self.deadline_s if self.deadline_s is not None else h_s
        heapq.heappush(self.heap, (t_k + d, DEADLINE, k, 0, None))

    def add_report(self, m) -> None:
        vals = (m.f_pu, m.v_pu) if m.source == "PCC" else (m.p_pu, m.q_pu)
        k = int(m.sample_index)
        self.sample_time.setdefault(k, float(m.sampled_time_s))
        heapq.heappush(self.heap, (m.delivered_time_s, REPORT, k, self.sources.index(m.source),
                                   (m.source, vals, m.sent_time_s - m.sampled_time_s)))

    def process(self, until_key=None, until_t=None, now=None) -> list:
        out = []
        while self.heap:
            e = self.heap[0]
            if (until_key is not None and e[:3] >= until_key) or (until_t is not None and e[0] > until_t):
                break
            t, prio, k, _, payload = heapq.heappop(self.heap)
            t_c = t if now is None else max(t, now)
            while self.n_pert < len(self.perts) and self.perts[self.n_pert][0] <= t:
                self.int_f += self.perts[self.n_pert][1]
                self.int_v += self.perts[self.n_pert][2]
                self.n_pert += 1
            res = self._report(t_c, k, payload, t) if prio == REPORT else self._deadline(t_c, k, t)
            if res is not None:
                out.append(res)
        return out

    def _report(self, t, k, payload, t_delivered):
        src, vals, lateness = payload
        last = self.latest.get(src)
        if last is None or k > last[0]:
            self.latest[src] = (k, vals)
        if k <= self.last_computed:
            return None
        self.pending.setdefault(k, {})[src] = vals
        self.sched[k] = max(self.sched.get(k, -math.inf), t_delivered - lateness)
        if len(self.pending[k]) == len(self.sources):
            return self._compute(t, k, self.sched[k])
        return None

    def _deadline(self, t, k, t_deadline):
        if k > self.last_computed and k in self.pending:
            return self._compute(t, k, t_deadline)
        return None

    def _compute(self, t, k, scheduled):
        have = self.pending.pop(k, {})
        self.sched.pop(k, None)
        vals = {s: have.get(s, self.latest.get(s, (None, None))[1]) for s in self.sources}
        if any(v is None for v in vals.values()):
            return None
        for old in [j for j in self.pending if j < k]:
            del self.pending[old]
            self.sched.pop(old, None)
        self.last_computed = k
        self.computed += 1
        for start, h in self.phases:
            if start <= t:
                self.h_s = h
        f, v = vals["PCC"]
        e_f, e_v = self.f_op - f, self.v_op - v
        self.int_f += self.ki_f * self.h_s * e_f
        self.int_v += self.ki_v * self.h_s * e_v
        d_f, d_v = self.int_f + self.kp_f * e_f, self.int_v + self.kp_v * e_v
        p_tot = float(np.sum([vals[g][0] for g in self.gens]))
        q_tot = float(np.sum([vals[g][1] for g in self.gens]))
        cmds = [(g, self.weights[i] * p_tot, self.weights[i] * q_tot, d_f, d_v) for i, g in enumerate(self.gens)]
        return t, scheduled, k, self.sample_time.get(k, math.nan), cmds


class ExternalMgc:
    def __init__(self):
        self.node = rclpy.create_node("mgc")
        nd = self.node
        self.name = nd.get_name()
        path = nd.declare_parameter("contract", "").value
        if not path:
            raise SystemExit("external_mgc: parameter contract:=RUN/contract.json is required")
        self.contract = json.loads(Path(path).read_text())
        if not str(self.contract.get("contract", "")).startswith("1."):
            raise SystemExit(f"external_mgc: speaks contract 1.x, the run has {self.contract.get('contract')!r}")
        gains = {g: float(nd.declare_parameter(g, DEFAULT_GAINS[g]).value) for g in DEFAULT_GAINS}
        self.stop_after = int(nd.declare_parameter("stop_after_steps", -1).value)
        self.fault = nd.declare_parameter("fault", "").value
        if self.fault not in FAULTS:
            raise SystemExit(f"external_mgc: fault must be one of {FAULTS} (got {self.fault!r})")
        auth = self.contract["auth"]
        key = None
        if auth["enabled"]:
            kf = Path(auth["key_file"])
            kf = kf if kf.is_absolute() else Path(path).resolve().parent / kf
            key = bytes.fromhex(kf.read_text().strip())
        self.auth = Auth(self.name, key)
        self.core = SampleSets(self.contract, gains)
        self.duration = float(self.contract["duration_s"])
        q = protocol_qos()
        self.pubs = {t: nd.create_publisher(ty, t, q) for t, ty in
                     (("/sync/done", SyncStep), ("/mgc/command", Command), ("/mgc/round", SyncStep))}
        if self.fault == "stray_topic":
            self.pubs["/mgc/debug"] = nd.create_publisher(SyncStep, "/mgc/debug", q)
        subs = self.contract["roles"][self.name]["subscribes"]
        for topic, typ, cb in (("/sync/step", SyncStep, self.on_step), ("/link/loss", LossNotice, self.on_loss),
                               ("/mgc/measurement", Measurement, self.on_report)):
            nd.create_subscription(typ, topic, self._guard(topic, typ, subs[topic], cb), q, raw=True)
        self.steps: dict[int, object] = {}
        self.outcomes: dict[int, dict[str, object]] = {}
        self.next_round = 0
        self.answered = 0
        self.issued: list[tuple[int, str]] = []
        self.mode, self.rate, self.epoch = "lockstep", 1.0, None
        self.started = self.finished = False
        self.executor = rclpy.executors.SingleThreadedExecutor()
        self.executor.add_node(nd)

    def _guard(self, topic, typ, senders, cb):
        def on_raw(data):
            msg = self.auth.verify(topic, bytes(data), typ, senders)
            if msg is not None:
                cb(msg)
        return on_raw

    def publish(self, topic: str, msg) -> None:
        self.pubs[topic].publish(self.auth.sign(topic, msg, unsigned=self.fault == "unsigned"))

    def now(self) -> float:
        return (time.time() - self.epoch) * self.rate if self.mode == "realtime" and self.epoch else 0.0

    # --- callbacks ---------------------------------------------------------------------------------
    def on_step(self, m) -> None:
        if m.kind == END:
            self.finished = True
            return
        if m.kind != STEP or int(m.step_index) in self.steps or int(m.step_index) < self.next_round:
            return
        self.started = True
        self.mode, self.rate, self.epoch = m.clock_mode, float(m.rate), float(m.wall_epoch_s)
        self.steps[int(m.step_index)] = m
        if self.mode == "realtime":
            self.core.add_sample(int(m.step_index), m.time_s, m.h_s)

    def on_report(self, m) -> None:
        self.outcomes.setdefault(int(m.sample_index), {})[m.source] = m
        if self.mode == "realtime":
            self.core.add_report(m)

    def on_loss(self, m) -> None:
        if m.leg == "up":
            self.outcomes.setdefault(int(m.sample_index), {})[m.endpoint] = None

    # --- work ----------------------------------------------------------------------------------------
    def send(self, computes) -> list[tuple[int, str]]:
        issued = []
        for t, sched, k, t_k, cmds in computes:
            kk = k + 1 if self.fault == "wrong_sample_index" else k
            for g, p_des, q_des, d_f, d_v in cmds:
                self.publish("/mgc/command", Command(
                    sample_index=kk, target=g, sampled_time_s=float(t_k), sent_time_s=float(t),
                    delivered_time_s=math.nan, applied_time_s=math.nan, scheduled_time_s=float(sched),
                    p_des_pu=float(p_des), q_des_pu=float(q_des), delta_f_pu=float(d_f), delta_v_pu=float(d_v)))
                issued.append((kk, g))
        return issued

    def answer(self, k: int, t_k: float, issued) -> None:
        self.answered += 1
        for topic in ("/sync/done", "/mgc/round"):
            self.publish(topic, SyncStep(step_index=k, time_s=float(t_k), next_time_s=math.nan, participant=self.name,
                                         done=True, kind=DONE, command_samples=[i for i, _ in issued],
                                         command_targets=[g for _, g in issued]))
        if self.fault == "stray_topic":
            self.publish("/mgc/debug", SyncStep(step_index=k, participant=self.name))

    def poll(self) -> None:
        if 0 <= self.stop_after <= self.answered:
            return  # gone silent (stop_after_steps): no commands, no answers
        if self.mode == "realtime":
            now = self.now()
            self.issued += self.send(self.core.process(until_t=now, now=now))
            for k in sorted(self.outcomes):
                if k in self.steps and len(self.outcomes[k]) >= len(self.core.sources):
                    step = self.steps.pop(k)
                    del self.outcomes[k]
                    self.answer(k, step.time_s, self.issued)
                    self.issued = []
            return
        while True:  # lockstep: step k once it is announced and every report of it has an outcome
            k = self.next_round
            step, got = self.steps.get(k), self.outcomes.get(k)
            if step is None or got is None or len(got) < len(self.core.sources):
                return
            self.core.add_sample(k, step.time_s, step.h_s)
            for src in self.core.sources:
                if got[src] is not None:
                    self.core.add_report(got[src])
            key = (self.duration, 9, -1) if step.final else (step.next_time_s, REPORT, k + 1)
            issued = self.send(self.core.process(until_key=key))
            del self.outcomes[k], self.steps[k]
            self.answer(k, step.time_s, issued)
            self.next_round = k + 1

    def wait_matched(self) -> None:
        topics = self.contract["topics"]
        t_end = time.monotonic() + float(self.contract["timeouts"]["match_s"])
        while time.monotonic() < t_end:
            if all(p.get_subscription_count() >= topics.get(t, {"readers": 0})["readers"]
                   for t, p in self.pubs.items()):
                return
            self.executor.spin_once(timeout_sec=0.05)

    def run(self) -> int:
        self.wait_matched()
        last_ready = 0.0
        while not self.finished:
            if not self.started and time.monotonic() - last_ready >= 0.2:
                self.publish("/sync/done", SyncStep(step_index=0, time_s=0.0, next_time_s=math.nan,
                                                    participant=self.name, done=False, kind=READY))
                last_ready = time.monotonic()
            busy = self.mode == "realtime" and self.core.heap
            self.executor.spin_once(timeout_sec=0.001 if busy else 0.05)
            self.poll()
        self.publish("/sync/done", SyncStep(step_index=0, time_s=0.0, next_time_s=math.nan, participant=self.name,
                                            done=True, kind=END, status="exit"))
        t_end = time.monotonic() + 0.3  # let the reliable END acknowledgement reach the plant
        while time.monotonic() < t_end:
            self.executor.spin_once(timeout_sec=0.05)
        print(f"external_mgc: {self.core.computed} sample sets computed, {self.answered} steps answered, "
              f"{self.auth.rejected} messages rejected", flush=True)
        return 0


def main() -> int:
    rclpy.init(args=sys.argv)
    try:
        return ExternalMgc().run()
    except KeyboardInterrupt:
        return 0
    finally:
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    sys.exit(main())
