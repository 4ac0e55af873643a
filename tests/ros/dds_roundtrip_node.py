"""Helper process for test_dds_roundtrip.py (run with the venv python, one role per process).

    python dds_roundtrip_node.py sub TIMEOUT_S
        waits for one microgrid_interfaces/msg/Measurement on TOPIC, prints
        ``RECEIVED <json>`` (floats as float.hex(), so the comparison is bit-exact) and exits 0;
        exits 2 if nothing arrived within TIMEOUT_S.
    python dds_roundtrip_node.py pub TIMEOUT_S JSON
        waits until a subscriber is matched, publishes the message described by JSON once
        (same encoding), prints ``PUBLISHED``, then stays alive (so reliable delivery can
        complete) until it is signalled or TIMEOUT_S passes; exits 3 if no subscriber matched.
"""

from __future__ import annotations

import json
import sys
import time

TOPIC = "/mgncs_test/measurement"
FLOAT_FIELDS = ("sampled_time_s", "sent_time_s", "delivered_time_s", "applied_time_s",
                "p_pu", "q_pu", "v_pu", "f_pu")


def encode(msg) -> dict:
    out = {"sample_index": int(msg.sample_index), "source": msg.source,
           "values": [float(v).hex() for v in msg.values], "names": list(msg.names)}
    out.update({f: float(getattr(msg, f)).hex() for f in FLOAT_FIELDS})
    return out


def decode(spec: dict, cls):
    msg = cls()
    msg.sample_index = int(spec["sample_index"])
    msg.source = spec["source"]
    for f in FLOAT_FIELDS:
        setattr(msg, f, float.fromhex(spec[f]))
    msg.values = [float.fromhex(v) for v in spec["values"]]
    msg.names = list(spec["names"])
    return msg


def main(argv: list[str]) -> int:
    role, timeout_s = argv[1], float(argv[2])
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    from microgrid_interfaces.msg import Measurement

    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
    deadline = time.monotonic() + timeout_s
    rclpy.init()
    try:
        node = rclpy.create_node(f"mgncs_dds_roundtrip_{role}")
        if role == "sub":
            received = []
            node.create_subscription(Measurement, TOPIC, received.append, qos)
            while not received and time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.05)
            if not received:
                print("TIMEOUT no message", flush=True)
                return 2
            print("RECEIVED " + json.dumps(encode(received[0])), flush=True)
            return 0
        if role == "pub":
            msg = decode(json.loads(argv[3]), Measurement)
            pub = node.create_publisher(Measurement, TOPIC, qos)
            t0 = time.monotonic()
            while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.05)
            if pub.get_subscription_count() == 0:
                print("TIMEOUT no subscriber", flush=True)
                return 3
            print(f"MATCHED after {time.monotonic() - t0:.3f} s", flush=True)
            pub.publish(msg)
            print("PUBLISHED", flush=True)
            while time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.1)
            return 0
        print(f"unknown role {role!r}", file=sys.stderr)
        return 64
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    finally:
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main(sys.argv))
