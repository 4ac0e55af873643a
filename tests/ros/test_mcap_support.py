"""Helpers for the MCAP tests: known payloads, and publisher/subscriber processes (no tests here).

    python test_mcap_support.py pub RATE_HZ DURATION_S WAIT_S [ACK_S]
        one publisher per TOPICS entry (reliable, depth 100); waits until each has a matched
        subscriber (at most WAIT_S), publishes payload(kind, k) for k = 0.. at RATE_HZ on every topic for
        DURATION_S, waits for the acknowledgements (at most ACK_S, default 5, per publisher), prints
        ``PUBLISHED {json counts}`` and exits 0 (3 if no subscriber matched).
    python test_mcap_support.py sub TIMEOUT_S EXPECTED [clock]
        subscribes to TOPICS (reliable, depth 5000) and, with ``clock``, to /clock; prints
        ``SUB_READY``; exits 0 after EXPECTED messages per topic with ``RECEIVED {json}`` (counts,
        payload mismatches, /clock count and last value), 2 on timeout.
"""

from __future__ import annotations

import json
import math
import sys
import time

TOPICS = {
    "/mgncs_test/measurement": "Measurement",
    "/mgncs_test/command": "Command",
    "/mgncs_test/link_status": "LinkStatus",
}


def payload(kind: str, k: int) -> dict:
    """Field values of message k of a kind: exact binary fractions, NaN, negative zero, long strings."""
    t = k * 0.01
    if kind == "Measurement":
        return {"sample_index": 2**40 + k, "source": ["G1", "G2", "G3", "PCC"][k % 4], "sampled_time_s": t,
                "sent_time_s": t + 0.001, "delivered_time_s": math.nan if k % 7 == 0 else t + 0.0125,
                "applied_time_s": t + 0.02, "p_pu": 0.1 * k, "q_pu": -0.0 if k % 5 == 0 else -0.25 * k,
                "v_pu": 1.0 + k * 1e-9, "f_pu": 1.0 - k * 2**-30, "values": [float(k), -1.5, 1e-300],
                "names": ["k", "neg", "tiny"]}
    if kind == "Command":
        return {"sample_index": k, "target": f"G{1 + k % 3}", "sampled_time_s": t, "sent_time_s": t + 0.002,
                "delivered_time_s": t + 0.03, "applied_time_s": t + 0.031, "p_des_pu": 0.3 + k * 1e-6,
                "q_des_pu": -0.1, "delta_f_pu": 1e-4 * k, "delta_v_pu": math.nan}
    if kind == "LinkStatus":
        return {"leg": "up" if k % 2 else "down", "time_s": t, "delivered": k, "lost": k // 10, "in_flight": k % 3,
                "delay_mean_s": 0.05, "delay_p99_s": 0.07 + k * 1e-7, "extra_delay_s": 0.0,
                "loss_probability": 0.01, "blackout": k % 11 == 0}
    raise ValueError(kind)


def same(a, b) -> bool:
    """Bit-exact equality for floats (NaN == NaN, -0.0 != 0.0), elementwise for lists."""
    if isinstance(a, float) or isinstance(b, float):
        return float(a).hex() == float(b).hex()
    if isinstance(a, list | tuple) or isinstance(b, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def mismatches(kind: str, msg, k: int | None = None) -> list[str]:
    """Fields of a decoded message (any object with the attributes) that differ from payload(kind, k);
    k defaults to the one implied by the message."""
    if k is None:
        k = infer_k(kind, msg)
    want = payload(kind, k)
    out = []
    for name, value in want.items():
        got = getattr(msg, name)
        got = list(got) if not isinstance(got, str | bytes | int | float | bool) else got
        if not same(got, value):
            out.append(f"{kind}[{k}].{name}: {got!r} != {value!r}")
    return out


def infer_k(kind: str, msg) -> int:
    if kind == "Measurement":
        return int(msg.sample_index) - 2**40
    if kind == "Command":
        return int(msg.sample_index)
    return int(msg.delivered)


def _fill(cls, values: dict):
    msg = cls()
    for name, value in values.items():
        setattr(msg, name, value)
    return msg


def main(argv: list[str]) -> int:
    import rclpy
    from rclpy.duration import Duration
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    import microgrid_interfaces.msg as mi

    role = argv[1]
    rclpy.init()
    node = rclpy.create_node(f"mgncs_test_{role}")
    try:
        if role == "pub":
            rate, duration, wait = float(argv[2]), float(argv[3]), float(argv[4])
            ack = float(argv[5]) if len(argv) > 5 else 5.0
            qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
            pubs = {t: node.create_publisher(getattr(mi, kind), t, qos) for t, kind in TOPICS.items()}
            deadline = time.monotonic() + wait
            while any(p.get_subscription_count() == 0 for p in pubs.values()):
                if time.monotonic() > deadline:
                    print("NO_SUBSCRIBER", flush=True)
                    return 3
                rclpy.spin_once(node, timeout_sec=0.02)
            n = int(round(rate * duration))
            t0 = time.perf_counter()
            counts = dict.fromkeys(TOPICS, 0)
            for k in range(n):
                due = t0 + k / rate
                while (now := time.perf_counter()) < due:
                    time.sleep(due - now)
                for t, kind in TOPICS.items():
                    pubs[t].publish(_fill(getattr(mi, kind), payload(kind, k)))
                    counts[t] += 1
            elapsed = time.perf_counter() - t0
            for p in pubs.values():
                p.wait_for_all_acked(Duration(nanoseconds=int(ack * 1e9)))
            print("PUBLISHED " + json.dumps({"counts": counts, "elapsed_s": elapsed}), flush=True)
            return 0
        if role == "sub":
            timeout, expected = float(argv[2]), int(argv[3])
            qos = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
            counts = dict.fromkeys(TOPICS, 0)
            bad: list[str] = []

            def make_cb(topic, kind):
                def cb(msg):
                    counts[topic] += 1
                    bad.extend(mismatches(kind, msg))
                return cb

            subs = [node.create_subscription(getattr(mi, kind), t, make_cb(t, kind), qos)  # noqa: F841
                    for t, kind in TOPICS.items()]
            clock = {"count": 0, "last_ns": None}
            if len(argv) > 4 and argv[4] == "clock":
                from rosgraph_msgs.msg import Clock

                def on_clock(msg):
                    clock["count"] += 1
                    clock["last_ns"] = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec

                subs.append(node.create_subscription(Clock, "/clock", on_clock, qos))
            print("SUB_READY", flush=True)
            deadline = time.monotonic() + timeout
            while any(c < expected for c in counts.values()) and time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.05)
            ok = all(c >= expected for c in counts.values())
            # anything extra that is still arriving
            end = time.monotonic() + 0.3
            while time.monotonic() < end:
                rclpy.spin_once(node, timeout_sec=0.05)
            print("RECEIVED " + json.dumps({"counts": counts, "mismatches": bad[:20], "n_mismatches": len(bad),
                                            "clock": clock}), flush=True)
            return 0 if ok else 2
        raise SystemExit(f"unknown role {role!r}")
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main(sys.argv))
