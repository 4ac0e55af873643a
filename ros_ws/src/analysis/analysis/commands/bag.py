"""Recording subcommands: `mgncs bag info|recover|metadata`, `mgncs replay`, `mgncs report`.

* ``mgncs bag info FILE [--json] [--allow-truncated]``: what a recording holds (see microgrid_graph.mcap_reader).
* ``mgncs bag recover IN OUT``: rewrite the readable part of a truncated recording as a finished file.
* ``mgncs bag metadata FILE``: (re)write rosbag2's metadata.yaml beside the file.
* ``mgncs replay FILE [--rate R] [--topics ...] [--clock]``: republish every message on DDS with its
  recorded type and QoS, paced by log time / R, then exit; prints the counts.
* ``mgncs report FILE --out DIR``: achieved reporting period h and delays tau from the payload times of
  Measurement / Command / Setpoint messages (never from receive stamps), losses, plots, and the achieved
  operating point on the stability region.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from microgrid_graph import mcap_reader, mcap_writer, rosbag2

from ..limits import check_region_grid
from .region import limit_args, limits_from, parse_range

TIME_FIELDS = ("sampled_time_s", "sent_time_s", "delivered_time_s", "applied_time_s")


class BagError(ValueError):
    """A problem with the user's input (printed by the cli as one line, exit code 2). A ValueError, so
    that it is caught also when the cli runs as ``python -m analysis.cli`` (a second copy of the module)."""


def register(sub) -> None:
    p = sub.add_parser("bag", help="inspect, recover and index MCAP recordings")
    bsub = p.add_subparsers(dest="bag_command", metavar="ACTION")
    bsub.required = True
    q = bsub.add_parser("info", help="duration, times, message counts per topic, types, QoS, size, chunks")
    q.add_argument("file", help="recording (.mcap) or a bag directory holding one")
    q.add_argument("--json", action="store_true", help="print JSON instead of text")
    q.add_argument("--allow-truncated", action="store_true",
                   help="accept a file without summary/footer (a killed recorder): counts its complete chunks")
    q.set_defaults(func=cmd_info)
    q = bsub.add_parser("recover", help="rewrite the readable part of a truncated recording as a finished file")
    q.add_argument("file")
    q.add_argument("out", help="output .mcap (metadata.yaml is written beside it)")
    q.add_argument("--compression", choices=mcap_writer.COMPRESSIONS, default="zstd")
    q.set_defaults(func=cmd_recover)
    q = bsub.add_parser("metadata", help="write rosbag2's metadata.yaml beside the file (for `ros2 bag info DIR`)")
    q.add_argument("file")
    q.set_defaults(func=cmd_metadata)

    p = sub.add_parser("replay", help="republish a recording on DDS (original types and QoS), paced by log time")
    p.add_argument("file")
    p.add_argument("--rate", type=float, default=1.0, help="speed factor (2 = twice as fast; inf = no pacing)")
    p.add_argument("--topics", nargs="+", default=None, help="only these topics (default: all)")
    p.add_argument("--clock", action="store_true", help="publish /clock (rosgraph_msgs/Clock) with the log time")
    p.add_argument("--clock-rate", type=float, default=100.0, help="/clock messages per wall second (default 100)")
    p.add_argument("--wait-subscribers", type=int, default=0, metavar="N",
                   help="before starting, wait until every publisher has N matched subscribers")
    p.add_argument("--wait-timeout", type=float, default=10.0, help="for --wait-subscribers, seconds (default 10)")
    p.add_argument("--queue-depth", type=int, default=1000,
                   help="minimum KEEP_LAST depth of the publishers (the recorded depth if larger)")
    p.add_argument("--allow-truncated", action="store_true", help="replay the complete chunks of a truncated file")
    p.add_argument("--json", action="store_true", help="print the counts as JSON")
    from .ros import _foxglove_args

    _foxglove_args(p)  # --foxglove: serve the recording to the Foxglove app instead of DDS
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("report", help="achieved h, tau, losses and operating point of a run recording")
    p.add_argument("file")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--case", default="ieee13_microgrid", help="case of the stability analysis (default %(default)s)")
    p.add_argument("--controller", choices=["exact", "paper"], default="exact")
    p.add_argument("--loads", default=None, help="switchable loads served in the analysed operating point, "
                   "e.g. '671,675' (default: the case's base topology)")
    p.add_argument("--h", default=None, help="region grid START:STOP:N in s (default 0.02:max(1, 1.5 h):25)")
    p.add_argument("--tau", default=None, help="region grid START:STOP:N in s (default 0:max(0.6, 1.5 tau99):31)")
    p.add_argument("--no-region", action="store_true", help="skip the region grid (rho at the point is still given)")
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--allow-truncated", action="store_true")
    limit_args(p)
    p.set_defaults(func=cmd_report)


# ----------------------------------------------------------------------------------------------
# bag info / recover / metadata
# ----------------------------------------------------------------------------------------------


def cmd_info(args) -> int:
    info = mcap_reader.bag_info(args.file, allow_truncated=args.allow_truncated)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(mcap_reader.format_bag_info(info))
    return 0


def cmd_recover(args) -> int:
    info = mcap_reader.recover(args.file, args.out, compression=args.compression)
    src = info["recovered_from"]
    print(f"recovered {info['message_count']} messages on {len(info['topics'])} topics from {src['path']} "
          f"({'complete' if src['complete'] else 'truncated: ' + src['error']}) into {info['path']}")
    return 0


def cmd_metadata(args) -> int:
    out = rosbag2.write_rosbag2_metadata(args.file, mcap_reader.bag_info(args.file))
    print(f"wrote {out}")
    return 0


# ----------------------------------------------------------------------------------------------
# replay
# ----------------------------------------------------------------------------------------------


def qos_from_recorded(profiles: list[dict], min_depth: int):
    """rclpy QoSProfile from the recorded offers (rosbag2's rule: the first offer when all agree on
    reliability and durability, else reliable/volatile), KEEP_LAST with at least min_depth."""
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

    rel = {"reliable": ReliabilityPolicy.RELIABLE, "best_effort": ReliabilityPolicy.BEST_EFFORT}
    dur = {"transient_local": DurabilityPolicy.TRANSIENT_LOCAL, "volatile": DurabilityPolicy.VOLATILE}
    live = {"automatic": LivelinessPolicy.AUTOMATIC, "manual_by_topic": LivelinessPolicy.MANUAL_BY_TOPIC}
    base = profiles[0] if profiles else {}
    same = all((p["reliability"], p["durability"]) == (base["reliability"], base["durability"]) for p in profiles)
    if not same:
        base = {}

    def duration(d):
        if not d:
            return None
        ns = int(d["sec"]) * 1_000_000_000 + int(d["nsec"])
        return None if ns == 0 else Duration(nanoseconds=min(ns, rosbag2.INFINITE_NS))

    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=max(int(base.get("depth") or 0), int(min_depth)),
                     reliability=rel.get(base.get("reliability"), ReliabilityPolicy.RELIABLE),
                     durability=dur.get(base.get("durability"), DurabilityPolicy.VOLATILE))
    for name in ("deadline", "lifespan", "liveliness_lease_duration"):
        d = duration(base.get(name))
        if d is not None:
            setattr(qos, name, d)
    if base.get("liveliness") in live:
        qos.liveliness = live[base["liveliness"]]
    return qos


def cmd_replay(args) -> int:
    if not args.rate > 0:
        raise BagError(f"--rate must be > 0 (got {args.rate})")
    if args.foxglove is not None:
        return replay_foxglove(args)
    meta = mcap_reader.channel_metadata(args.file, allow_truncated=args.allow_truncated)
    topics = sorted(meta) if args.topics is None else args.topics
    unknown = [t for t in topics if t not in meta]
    if unknown:
        raise BagError(f"topics not in the recording: {', '.join(unknown)} (it has {', '.join(sorted(meta))})")
    if args.clock and "/clock" in topics:
        topics = [t for t in topics if t != "/clock"]
        print("replay: --clock given: the recorded /clock is not replayed", file=sys.stderr)

    import rclpy
    from rclpy.duration import Duration
    from rclpy.executors import ExternalShutdownException

    from microgrid_graph.client import message_class

    classes = {}
    for t in topics:
        try:
            classes[t] = message_class(meta[t]["type"])
        except Exception as exc:
            raise BagError(f"cannot replay {t}: message type {meta[t]['type']} is not installed ({exc})") from None
    rclpy.init()
    counts = {t: 0 for t in topics}
    clock_count = 0
    t_start = time.perf_counter()
    try:
        node = rclpy.create_node("mgncs_replay")
        pubs = {t: node.create_publisher(classes[t], t, qos_from_recorded(meta[t]["offered_qos_profiles"],
                                                                           args.queue_depth))
                for t in topics}
        clock_pub = None
        if args.clock:
            from rclpy.qos import QoSProfile
            from rosgraph_msgs.msg import Clock

            clock_pub = node.create_publisher(Clock, "/clock", QoSProfile(depth=100))
        if args.wait_subscribers > 0:
            deadline = time.monotonic() + args.wait_timeout
            waiting = list(pubs.values()) + ([clock_pub] if clock_pub else [])
            while any(p.get_subscription_count() < args.wait_subscribers for p in waiting):
                if time.monotonic() > deadline:
                    missing = [p.topic_name for p in waiting if p.get_subscription_count() < args.wait_subscribers]
                    raise BagError(f"no {args.wait_subscribers} subscriber(s) within {args.wait_timeout} s on "
                                    + ", ".join(missing))
                rclpy.spin_once(node, timeout_sec=0.02)

        def publish_clock(ns: int) -> None:
            nonlocal clock_count
            msg = Clock()
            msg.clock.sec, msg.clock.nanosec = divmod(int(ns), 1_000_000_000)
            clock_pub.publish(msg)
            clock_count += 1

        period = 1.0 / args.clock_rate if args.clock_rate > 0 else math.inf
        wall0 = log0 = None
        next_clock = 0.0
        last_ns = 0
        for m in mcap_reader.iter_raw(args.file, topics, allow_truncated=args.allow_truncated, log_time_order=True):
            if wall0 is None:
                wall0, log0 = time.perf_counter(), m.log_time_ns
                next_clock = wall0
            due = wall0 + (m.log_time_ns - log0) / 1e9 / args.rate
            while True:
                now = time.perf_counter()
                if clock_pub is not None and now >= next_clock:
                    publish_clock(log0 + min((now - wall0) * args.rate * 1e9, m.log_time_ns - log0))
                    next_clock += period
                if now >= due:
                    break
                time.sleep(max(0.0, min(due, next_clock if clock_pub else due) - now))
            pubs[m.topic].publish(m.data)
            counts[m.topic] += 1
            last_ns = m.log_time_ns
        paced_s = 0.0 if wall0 is None else time.perf_counter() - wall0
        if clock_pub is not None and wall0 is not None:
            publish_clock(last_ns)
        for p in list(pubs.values()) + ([clock_pub] if clock_pub else []):
            p.wait_for_all_acked(Duration(seconds=5))
        node.destroy_node()
    except (KeyboardInterrupt, ExternalShutdownException):
        print("replay: interrupted", file=sys.stderr)
        return 130
    finally:
        rclpy.try_shutdown()
    elapsed = time.perf_counter() - t_start
    total = sum(counts.values())
    result = {"file": str(args.file), "rate": args.rate, "published": total, "topics": counts,
              "clock_messages": clock_count, "elapsed_s": elapsed, "paced_s": paced_s,
              "log_span_s": 0.0 if log0 is None else (last_ns - log0) / 1e9}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"replayed {total} messages on {len(counts)} topics in {elapsed:.2f} s (rate {args.rate:g})"
              + (f", {clock_count} /clock messages" if args.clock else ""))
        for t, n in counts.items():
            print(f"  {t}: {n}")
    return 0


def replay_foxglove(args) -> int:
    """``mgncs replay FILE --foxglove [PORT]``: the live view's channels (microgrid_graph.live_channels)
    served from the recording, paced by log time / --rate, without DDS. ``--wait-subscribers N`` waits
    (up to --wait-timeout) until N channel subscriptions of WebSocket clients exist before the first
    message, so that a viewer sees the run from its start."""
    import threading

    from microgrid_graph.live_channels import LiveServer, LiveViewError, check_free
    from microgrid_graph.names import TOPIC_APPLIED, TOPIC_SAMPLE

    from .ros import foxglove_target

    host, port = foxglove_target(args)
    meta = mcap_reader.channel_metadata(args.file, allow_truncated=args.allow_truncated)
    if TOPIC_SAMPLE not in meta:
        raise BagError(f"{args.file}: no {TOPIC_SAMPLE} in the recording (not a run of the graph?): nothing to show")
    first = next(mcap_reader.iter_decoded(args.file, [TOPIC_SAMPLE], allow_truncated=args.allow_truncated), None)
    if first is None:
        raise BagError(f"{args.file}: {TOPIC_SAMPLE} holds no message: nothing to show")
    generators = list(first.msg.generators)
    # realtime runs record /plant/applied (the achieved application times); lockstep runs do not
    realtime = next(mcap_reader.iter_raw(args.file, [TOPIC_APPLIED], allow_truncated=args.allow_truncated),
                    None) is not None
    subscribed = threading.Semaphore(0)

    class Listener:  # foxglove.websocket.ServerListener (duck-typed; the SDK calls what exists)
        def on_subscribe(self, client, channel):
            subscribed.release()

    try:
        check_free(host, port)
        server = LiveServer(generators, realtime=realtime, host=host, port=port, name="mgncs replay",
                            listener=Listener())
    except LiveViewError as exc:
        raise BagError(str(exc)) from None
    print(f"replay: serving {args.file} on {server.url} (Foxglove app: Open connection -> Foxglove WebSocket)",
          flush=True)
    counts: dict[str, int] = {t: 0 for t in server.topics()}
    t_start = time.perf_counter()
    try:
        if args.wait_subscribers > 0:
            deadline = time.monotonic() + args.wait_timeout
            for _ in range(args.wait_subscribers):
                if not subscribed.acquire(timeout=max(0.0, deadline - time.monotonic())):
                    raise BagError(f"no {args.wait_subscribers} channel subscription(s) on {server.url} within "
                                   f"{args.wait_timeout} s (--wait-subscribers)")
        wall0 = log0 = None
        for m in mcap_reader.iter_decoded(args.file, list(counts), allow_truncated=args.allow_truncated):
            if wall0 is None:
                wall0, log0 = time.perf_counter(), m.log_time_ns
            due = wall0 + (m.log_time_ns - log0) / 1e9 / args.rate
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            server.publish(m.topic, m.msg)
            counts[m.topic] += 1
        # the server sends from its own threads: give them the time to empty the clients' queues
        time.sleep(1.0)
    except KeyboardInterrupt:
        print("replay: interrupted", file=sys.stderr)
        return 130
    finally:
        summary = server.summary()
        server.stop()
    result = {"file": str(args.file), "rate": args.rate, "url": summary["url"], "read": counts,
              "logged": summary["logged"], "elapsed_s": time.perf_counter() - t_start}
    if args.json:
        print(json.dumps(result))
    else:
        print(f"replayed {sum(counts.values())} messages of {len(counts)} topics as "
              f"{sum(summary['logged'].values())} messages on {len(summary['logged'])} Foxglove channels in "
              f"{result['elapsed_s']:.2f} s (rate {args.rate:g})")
        for c, n in summary["logged"].items():
            print(f"  {c}: {n}")
    return 0


# ----------------------------------------------------------------------------------------------
# report
# ----------------------------------------------------------------------------------------------


def _f(x) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def dist(values) -> dict:
    """n, mean, std (population), min, p50, p99, max of the finite values (None when there are none)."""
    a = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if a.size == 0:
        return {"n": 0, "mean": None, "std": None, "min": None, "p50": None, "p99": None, "max": None}
    return {"n": int(a.size), "mean": float(a.mean()), "std": float(a.std()), "min": float(a.min()),
            "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": float(a.max())}


class _Merged:
    """Copies of one logical message (e.g. a measurement before and after the cyber link) merged field
    by field: the first finite value of each time wins; differing finite values are counted."""

    def __init__(self):
        self.times = dict.fromkeys(TIME_FIELDS, math.nan)
        self.copies = 0
        self.conflicts = 0
        self.fallback = False
        self.values: dict[str, float] = {}

    def add(self, msg, fields=TIME_FIELDS) -> None:
        self.copies += 1
        for f in fields:
            v = _f(getattr(msg, f, math.nan))
            if not math.isfinite(v):
                continue
            old = self.times.get(f, math.nan)
            if not math.isfinite(old):
                self.times[f] = v
            elif old != v:
                self.conflicts += 1


def _kind(type_name: str) -> str:
    return type_name.rsplit("/", 1)[-1]


def collect(path, allow_truncated: bool = False) -> dict:
    """Payload times from a run recording, merged per logical message."""
    texts = mcap_reader.schema_texts(path, allow_truncated=allow_truncated)
    wanted = [t for t in texts if _kind(t) in ("Measurement", "Command", "Setpoint", "LinkStatus", "LossNotice",
                                               "PlantState", "PlantSample", "RunEvent")]
    meas: dict[tuple[str, int], _Merged] = defaultdict(_Merged)
    cmds: dict[tuple[str, int], _Merged] = defaultdict(_Merged)
    setp: dict[tuple[str, int], list[tuple[float, bool, str]]] = defaultdict(list)
    configured: list[float] = []
    scheduled_lag: list[float] = []
    notices: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    link: dict[str, dict] = {}
    plant: list[tuple[str, object]] = []
    impair_events: list[tuple[float, str, str, str]] = []  # `mgncs impair` start/stop (analysis.impairments)
    topics: dict[str, dict] = defaultdict(lambda: {"type": "", "count": 0})
    for m in mcap_reader.iter_decoded(path, types=wanted, allow_truncated=allow_truncated, log_time_order=False):
        k = _kind(m.type)
        topics[m.topic]["type"] = m.type
        topics[m.topic]["count"] += 1
        msg = m.msg
        if k == "Measurement":
            rec = meas[(str(msg.source), int(msg.sample_index))]
            rec.add(msg)
            for name in ("p_pu", "q_pu", "v_pu", "f_pu"):
                v = _f(getattr(msg, name, math.nan))
                if math.isfinite(v):
                    rec.values.setdefault(name, v)
        elif k == "Command":
            rec = cmds[(str(msg.target), int(msg.sample_index))]
            first = rec.copies == 0
            rec.add(msg)
            if first:
                scheduled_lag.append(_f(msg.sent_time_s) - _f(getattr(msg, "scheduled_time_s", math.nan)))
        elif k == "Setpoint":
            setp[(str(msg.generator), int(msg.sample_index))].append(
                (_f(msg.applied_time_s), bool(msg.fallback), m.topic))
            configured.append(_f(getattr(msg, "configured_delay_s", math.nan)))
        elif k == "LossNotice":
            notices[f"{msg.leg}"][str(msg.reason)] += 1
        elif k == "RunEvent":
            if str(msg.kind) == "impairment":
                impair_events.append((_f(msg.time_s), str(msg.source), str(msg.name), str(msg.detail)))
        elif k == "LinkStatus":
            leg = str(msg.leg)
            if leg not in link or _f(msg.time_s) >= link[leg]["time_s"]:
                link[leg] = {"time_s": _f(msg.time_s), "delivered": int(msg.delivered), "lost": int(msg.lost),
                             "in_flight": int(msg.in_flight)}
        else:
            plant.append((m.type, msg))
    return {"meas": meas, "cmds": cmds, "setp": setp, "link": link, "plant": plant, "topics": dict(topics),
            "configured": configured, "scheduled_lag": scheduled_lag, "impair_events": impair_events,
            "loss_notices": {leg: dict(v) for leg, v in notices.items()}}


def _is_plant_applied(topic: str) -> bool:
    return topic.rstrip("/").endswith("applied")


def application_time(entries: list[tuple[float, bool, str]], plant_recorded: bool) -> float:
    """When a command took effect: with the plant's achieved application times recorded (Setpoints on a
    topic named .../applied) only those count (a command the plant never applied has none); else the
    LC's (the earliest non-fallback Setpoint for that sample)."""
    good = [a for a, fb, topic in entries if math.isfinite(a) and not fb
            and (_is_plant_applied(topic) or not plant_recorded)]
    return min(good, default=math.nan)


def analyse(data: dict) -> tuple[dict, list[dict]]:
    """Distributions of h and tau, loss counts; and the per-message delay rows for delays.csv."""
    meas, cmds, setp = data["meas"], data["cmds"], data["setp"]
    rows: list[dict] = []
    by_source: dict[str, list[tuple[int, _Merged]]] = defaultdict(list)
    for (src, k), rec in meas.items():
        by_source[src].append((k, rec))
    h_samples: list[float] = []
    up_net, up_total = [], []
    loss_meas: dict[str, dict] = {}
    for src, items in sorted(by_source.items()):
        items.sort()
        ks = [k for k, _ in items]
        for (k0, r0), (k1, r1) in zip(items, items[1:], strict=False):
            if k1 - k0 == 1:
                h_samples.append(r1.times["sampled_time_s"] - r0.times["sampled_time_s"])
        delivered_t = [r.times["delivered_time_s"] for _, r in items if math.isfinite(r.times["delivered_time_s"])]
        last_delivered = max(delivered_t) if delivered_t else math.nan
        undelivered = in_flight = 0
        for k, r in items:
            t = r.times
            up_net.append(t["delivered_time_s"] - t["sent_time_s"])
            up_total.append(t["delivered_time_s"] - t["sampled_time_s"])
            if delivered_t and not math.isfinite(t["delivered_time_s"]):
                if math.isfinite(t["sent_time_s"]) and t["sent_time_s"] > last_delivered:
                    in_flight += 1
                else:
                    undelivered += 1
            rows.append({"kind": "measurement", "k": k, "endpoint": src, **{f.split("_")[0]: t[f] for f in TIME_FIELDS},
                         "network_delay_s": t["delivered_time_s"] - t["sent_time_s"],
                         "sample_to_delivery_s": t["delivered_time_s"] - t["sampled_time_s"],
                         "sample_to_applied_s": t["applied_time_s"] - t["sampled_time_s"]})
        loss_meas[src] = {"samples": len(ks), "first_k": ks[0], "last_k": ks[-1],
                          "missing_sample_indices": (ks[-1] - ks[0] + 1) - len(ks),
                          "sent_not_delivered": undelivered if delivered_t else None,
                          "in_flight_at_end": in_flight if delivered_t else None}
    sample_time = {}
    for (_, k), rec in meas.items():
        s = rec.times["sampled_time_s"]
        if math.isfinite(s):
            sample_time.setdefault(k, s)
    all_k = sorted(sample_time)
    down_net, total, mgc = [], [], []
    loss_cmd: dict[str, dict] = {}
    plant_recorded = any(_is_plant_applied(topic) for v in setp.values() for _, _, topic in v)
    by_target: dict[str, list[tuple[int, _Merged]]] = defaultdict(list)
    for (tgt, k), rec in cmds.items():
        by_target[tgt].append((k, rec))
    for tgt, items in sorted(by_target.items()):
        items.sort()
        ks = {k for k, _ in items}
        delivered_t = [r.times["delivered_time_s"] for _, r in items if math.isfinite(r.times["delivered_time_s"])]
        last_delivered = max(delivered_t) if delivered_t else math.nan
        undelivered = in_flight = not_applied = 0
        for k, r in items:
            t = dict(r.times)
            sampled = t["sampled_time_s"] if math.isfinite(t["sampled_time_s"]) else sample_time.get(k, math.nan)
            applied = t["applied_time_s"]
            if not math.isfinite(applied):
                applied = application_time(setp.get((tgt, k), []), plant_recorded)
            down_net.append(t["delivered_time_s"] - t["sent_time_s"])
            total.append(applied - sampled)
            latest_in = [meas[(s, k)].times["delivered_time_s"] for s in by_source if (s, k) in meas]
            latest_in = [x for x in latest_in if math.isfinite(x)]
            if latest_in:
                mgc.append(t["sent_time_s"] - max(latest_in))
            if delivered_t and not math.isfinite(t["delivered_time_s"]):
                if math.isfinite(t["sent_time_s"]) and t["sent_time_s"] > last_delivered:
                    in_flight += 1
                else:
                    undelivered += 1
            elif math.isfinite(t["delivered_time_s"]) and not math.isfinite(applied):
                not_applied += 1
            rows.append({"kind": "command", "k": k, "endpoint": tgt, "sampled": sampled, "sent": t["sent_time_s"],
                         "delivered": t["delivered_time_s"], "applied": applied,
                         "network_delay_s": t["delivered_time_s"] - t["sent_time_s"],
                         "sample_to_delivery_s": t["delivered_time_s"] - sampled,
                         "sample_to_applied_s": applied - sampled})
        window = [k for k in all_k if min(ks) <= k <= max(ks)]
        loss_cmd[tgt] = {"commands": len(ks), "first_k": min(ks), "last_k": max(ks),
                         "sample_sets_without_command": sum(1 for k in window if k not in ks),
                         "sent_not_delivered": undelivered if delivered_t else None,
                         "in_flight_at_end": in_flight if delivered_t else None,
                         "delivered_not_applied": not_applied}
    fallback = sum(1 for v in setp.values() for _, fb, _ in v if fb)
    conflicts = sum(r.conflicts for r in list(meas.values()) + list(cmds.values()))
    stats = {
        "h_s": dist(h_samples),
        "tau_uplink_network_s": dist(up_net),
        "tau_uplink_s": dist(up_total),
        "tau_downlink_network_s": dist(down_net),
        "tau_mgc_s": dist(mgc),
        "tau_total_s": dist(total),
        "tau_configured_s": dist(data.get("configured", [])),
        "command_transport_lag_s": dist(data.get("scheduled_lag", [])),
    }
    losses = {"link_status": data["link"], "loss_notices": data.get("loss_notices", {}),
              "measurements": loss_meas, "commands": loss_cmd,
              "setpoints_in_fallback": fallback, "inconsistent_copies": conflicts}
    return {"stats": stats, "losses": losses}, rows


def _impaired_windows(data: dict, rows: list[dict]) -> list[dict]:
    """`mgncs impair` windows (from /run/events) with the achieved sample-to-application delay and the
    commands lost in each, from the recorded payload times (analysis.impairments)."""
    from ..impairments import analyse_windows, windows_from_events

    if not data.get("impair_events"):
        return []
    cmd = [r for r in rows if r["kind"] == "command"]
    sampled = np.array([r["sampled"] for r in cmd], float)
    applied = np.array([r["applied"] for r in cmd], float)
    ok = np.isfinite(applied)
    samples = np.array(sorted({r["sampled"] for r in rows if r["kind"] == "measurement"
                               and math.isfinite(r["sampled"])}), float)
    n_targets = len({r["endpoint"] for r in cmd}) or 1
    ts = _plant_series(data["plant"])
    end = float(samples[-1]) if samples.size else 0.0
    wins = windows_from_events(data["impair_events"], end)
    if ts is None:
        return [{**w, "note": "no plant state recorded"} for w in wins]
    t, y, names = ts
    return analyse_windows(wins, t, y[:, names.index("f_pcc")], y[:, names.index("v_pcc")], samples, n_targets,
                           sampled[ok], applied[ok] - sampled[ok])


def _plant_series(plant: list) -> tuple[np.ndarray, np.ndarray, list[str]] | None:
    """(t, outputs, names) of the plant from PlantState batches (rows t_s x output_names), else from
    PlantSample messages (f_pcc_pu, v_pcc_pu, generators[], p_pu[], q_pu[]); None without PCC f and V."""
    import re

    rows: dict[float, dict[str, float]] = {}
    for type_name, msg in plant:
        if _kind(type_name) == "PlantState":
            names = [str(n) for n in getattr(msg, "output_names", [])]
            t_s = list(getattr(msg, "t_s", []))
            flat = list(getattr(msg, "outputs", []))
            if not names or len(flat) != len(t_s) * len(names):
                continue
            for i, t in enumerate(t_s):
                rows[float(t)] = {n: float(flat[i * len(names) + j]) for j, n in enumerate(names)}
            continue
        fields = {n: getattr(msg, n) for n in getattr(type(msg), "__slots__", [])}
        t = next((_f(fields[n]) for n in ("time_s", "t_s") if n in fields), math.nan)
        vals: dict[str, float] = {}
        for n, v in fields.items():
            key = re.sub(r"_pu$", "", n.lower())
            if key in ("f_pcc", "v_pcc") and isinstance(v, int | float):
                vals[key] = _f(v)
        gens = [str(g) for g in fields.get("generators", []) or []]
        for pq in ("p", "q"):
            arr = fields.get(f"{pq}_pu")
            if isinstance(arr, list | tuple) and len(arr) == len(gens):
                vals.update({f"{pq}_{g}": _f(x) for g, x in zip(gens, arr, strict=True)})
        if math.isfinite(t):
            rows[t] = vals
    rows = {t: v for t, v in rows.items() if "f_pcc" in v and "v_pcc" in v}
    if not rows:
        return None
    ts = sorted(rows)
    names = sorted(set().union(*rows.values()))
    return np.array(ts), np.array([[rows[t].get(n, math.nan) for n in names] for t in ts]), names


def _measurement_series(meas: dict) -> tuple[np.ndarray, np.ndarray, list[str]] | None:
    """PCC f, V and generator P, Q as reported (at the sample times) from the Measurement payloads."""
    by_k: dict[float, dict] = defaultdict(dict)
    for (src, _), rec in meas.items():
        t = rec.times["sampled_time_s"]
        if not math.isfinite(t):
            continue
        if src == "PCC":
            if "f_pu" in rec.values:
                by_k[t]["f_pcc"] = rec.values["f_pu"]
            if "v_pu" in rec.values:
                by_k[t]["v_pcc"] = rec.values["v_pu"]
        else:
            for q in ("p", "q"):
                if f"{q}_pu" in rec.values:
                    by_k[t][f"{q}_{src}"] = rec.values[f"{q}_pu"]
    rows = sorted((t, v) for t, v in by_k.items() if "f_pcc" in v and "v_pcc" in v)
    if not rows:
        return None
    names = sorted(set().union(*(v for _, v in rows)))
    return (np.array([t for t, _ in rows]), np.array([[v.get(n, math.nan) for n in names] for _, v in rows]),
            names)


def _histograms(out: Path, stats_src: dict[str, list[float]]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for name, values in stats_src.items():
        a = np.asarray([v for v in values if math.isfinite(v)])
        if a.size == 0:
            continue
        fig, ax = plt.subplots(figsize=(6, 3.6), dpi=110)
        span = float(a.max() - a.min())
        bins = 1 if span < 1e-12 else min(60, max(10, int(math.sqrt(a.size))))
        if bins == 1:
            ax.bar([a[0] * 1e3], [a.size], width=max(abs(a[0]) * 1e3 * 0.02, 0.01))
        else:
            ax.hist(a * 1e3, bins=bins, color="tab:blue", alpha=0.8)
        for q, ls in ((50, "-"), (99, "--")):
            ax.axvline(np.percentile(a, q) * 1e3, color="k", ls=ls, lw=0.9, label=f"p{q}")
        ax.set_xlabel(f"{name} [ms]")
        ax.set_ylabel("count")
        ax.set_title(f"{name}: n = {a.size}, p50 = {np.percentile(a, 50) * 1e3:.3f} ms, "
                     f"p99 = {np.percentile(a, 99) * 1e3:.3f} ms", fontsize=9)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        paths.append(out / f"hist_{name}.png")
        fig.savefig(paths[-1])
        plt.close(fig)
    return paths


def _region_plot(path: Path, result, point: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..region import _plot_region

    fig, ax = plt.subplots(figsize=(7.5, 5.5), dpi=130)
    mesh = _plot_region(ax, result, show_legend=False)
    if mesh is not None:
        fig.colorbar(mesh, ax=ax, label="spectral radius ρ")
    h = point["h_s"]
    ax.plot([h], [point["tau_p50_s"]], "o", ms=9, mfc="none", mec="magenta", mew=2,
            label=f"achieved: h = {h:.4f} s, τ p50 = {1e3 * point['tau_p50_s']:.2f} ms, ρ = {point['rho_p50']:.4f}")
    ax.plot([h], [point["tau_p99_s"]], "s", ms=8, mfc="none", mec="magenta", mew=1.5,
            label=f"τ p99 = {1e3 * point['tau_p99_s']:.2f} ms, ρ = {point['rho_p99']:.4f}")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.85)
    ax.set_title(f"Achieved operating point on the stability region — "
                 f"{'inside' if point['inside_p50'] else 'OUTSIDE'} (p50)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def cmd_report(args) -> int:
    from ..run_outputs import write_json

    max_points, max_bytes = limits_from(args)
    # grids given on the command line are checked before the recording is read
    h_grid = None if args.h is None else parse_range(args.h, "h", max_points, positive=True)
    tau_grid = None if args.tau is None else parse_range(args.tau, "tau", max_points)
    if h_grid is not None and tau_grid is not None:
        check_region_grid(None, h_grid, tau_grid, h_field="--h", tau_field="--tau", max_points=max_points)
    out = Path(args.out)
    info = mcap_reader.bag_info(args.file, allow_truncated=args.allow_truncated)
    data = collect(args.file, allow_truncated=args.allow_truncated)
    if not data["meas"] and not data["cmds"]:
        raise BagError(f"{args.file} has no Measurement or Command messages (topics: "
                        + ", ".join(t["topic"] for t in info["topics"]) + ")")
    res, rows = analyse(data)
    out.mkdir(parents=True, exist_ok=True)
    stats = res["stats"]
    report = {"file": str(Path(args.file).resolve()), "recording": {k: info[k] for k in (
        "message_count", "duration_s", "start", "end", "size_bytes", "chunk_count", "compression", "truncated")},
        "payload_topics": data["topics"], **res}

    # operating point: median h, total sample-to-application delay (else uplink + downlink network)
    h = stats["h_s"]["p50"]
    tau_key = "tau_total_s" if stats["tau_total_s"]["n"] else "tau_uplink_s"
    t50, t99 = stats[tau_key]["p50"], stats[tau_key]["p99"]
    point = None
    skipped = None
    mg = None
    if h is not None and t50 is not None and h > 0:
        from sim_plant.errors import CaseError

        from ..microgrid_ncs import build_microgrid_ncs
        from .plant import parse_loads

        try:
            mg = build_microgrid_ncs(args.case, parse_loads(args.loads))
        except (CaseError, OSError, ValueError) as exc:
            skipped = (f"the operating point, its region and its distance to instability are skipped: the model of "
                       f"case {args.case!r} cannot be rebuilt ({exc})")
            report["operating_point_skipped"] = skipped
    if mg is not None:
        ev = mg.evaluator(args.controller)
        check_region_grid(ev, [h], [max(t50, t99, 0.0)], h_field="the recording's median h",
                          tau_field=f"the recording's {tau_key}", max_memory_bytes=max_bytes)
        r50, r99 = float(ev.rho(h, max(t50, 0.0))), float(ev.rho(h, max(t99, 0.0)))
        point = {"h_s": h, "tau_source": tau_key, "tau_p50_s": t50, "tau_p99_s": t99,
                 "rho_p50": r50, "rho_p99": r99, "inside_p50": r50 < 1.0, "inside_p99": r99 < 1.0,
                 "model": f"{mg.name} ({args.controller} controller)"}
        # the achieved point for the distance: median achieved h (as above) and the mean achieved delay
        t_mean = stats[tau_key]["mean"]
        if t_mean is not None:
            from ..distance import distance_to_instability
            from ..limits import LimitError

            try:
                d = distance_to_instability(ev, h, max(t_mean, 0.0), max_memory_bytes=max_bytes)
                d["point"]["what"] = f"median achieved h and mean achieved tau ({tau_key})"
                point["distance_to_instability"] = d
            except LimitError as exc:
                point["distance_to_instability_skipped"] = str(exc)
        if not args.no_region:
            from ..region import compute_region, write_region_outputs

            hs = h_grid if h_grid is not None else np.linspace(0.02, max(1.0, 1.5 * h), 25)
            ts = tau_grid if tau_grid is not None else np.linspace(0.0, max(0.6, 1.5 * t99), 31)
            check_region_grid(ev, hs, ts, h_field="--h", tau_field="--tau", max_points=max_points,
                              max_memory_bytes=max_bytes)
            result = compute_region(ev, hs, ts, progress=False, model_name=point["model"], max_points=max_points,
                                    max_memory_bytes=max_bytes)
            paths = write_region_outputs(result, out / "region", plot=not args.no_plot)
            point["region"] = {k: str(v) for k, v in paths.items()}
            point["region_stable_points"] = int(result.stable.sum())
            point["region_grid"] = [int(hs.size), int(ts.size)]
            if not args.no_plot:
                _region_plot(out / "region_operating_point.png", result, point)
                point["region"]["operating_point_png"] = str(out / "region_operating_point.png")
    report["operating_point"] = point
    impaired = _impaired_windows(data, rows)
    if impaired:
        report["impairments"] = impaired

    with open(out / "delays.csv", "w", newline="") as fh:
        cols = ["kind", "k", "endpoint", "sampled", "sent", "delivered", "applied", "network_delay_s",
                "sample_to_delivery_s", "sample_to_applied_s"]
        w = csv.writer(fh)
        w.writerow([c if c.endswith("_s") or c in ("kind", "k", "endpoint") else f"{c}_s" for c in cols])
        for r in sorted(rows, key=lambda r: (r["kind"], r["k"], r["endpoint"])):
            w.writerow([r[c] if c in ("kind", "k", "endpoint") else ("" if not math.isfinite(r[c]) else repr(r[c]))
                        for c in cols])
    plots = []
    if not args.no_plot:
        series = {"h": [], "uplink": [], "downlink": [], "total": []}
        for (s0, k0), r0 in data["meas"].items():
            nxt = data["meas"].get((s0, k0 + 1))
            if nxt is not None:
                series["h"].append(nxt.times["sampled_time_s"] - r0.times["sampled_time_s"])
        for r in rows:
            if r["kind"] == "measurement":
                series["uplink"].append(r["network_delay_s"])
            else:
                series["downlink"].append(r["network_delay_s"])
                series["total"].append(r["sample_to_applied_s"])
        plots += [str(p) for p in _histograms(out, series)]
        ts_data = _plant_series(data["plant"])
        source = "plant state"
        if ts_data is None:
            ts_data, source = _measurement_series(data["meas"]), "reported measurements"
        if ts_data is not None:
            from ..run_outputs import plot_run

            t, outputs, names = ts_data
            gens = sorted({n[2:] for n in names if n.startswith("p_") and f"q_{n[2:]}" in names})
            plots += [str(p) for p in plot_run(out, t, outputs, names, [], f"{Path(args.file).name} ({source})",
                                               gens)]
            report["time_series_source"] = source
    report["plots"] = plots
    write_json(out / "report.json", report)

    def ms(d, key="p50"):
        return "n/a" if d[key] is None else f"{1e3 * d[key]:.3f} ms"

    print(f"report of {args.file}: {info['message_count']} messages, {info['duration_s']:.2f} s")
    print(f"  h   : n = {stats['h_s']['n']}, p50 = {ms(stats['h_s'])}, p99 = {ms(stats['h_s'], 'p99')}")
    for key, label in (("tau_uplink_network_s", "uplink"), ("tau_downlink_network_s", "downlink"),
                       ("tau_total_s", "total sample-to-application")):
        d = stats[key]
        print(f"  tau {label}: n = {d['n']}, p50 = {ms(d)}, p99 = {ms(d, 'p99')}, mean = {ms(d, 'mean')}, "
              f"std = {ms(d, 'std')}")
    for leg, st in sorted(data["link"].items()):
        print(f"  link {leg}: delivered {st['delivered']}, lost {st['lost']}, in flight {st['in_flight']}")
    if impaired:
        from ..impairments import format_window

        for w in impaired:
            for line in format_window(w):
                print(f"  {line}")
    if point:
        print(f"  operating point h = {h:.6f} s, tau p50 = {t50:.6f} s: rho = {point['rho_p50']:.6f} -> "
              f"{'inside' if point['inside_p50'] else 'OUTSIDE'} the stability region (tau p99 = {t99:.6f} s: "
              f"rho = {point['rho_p99']:.6f}, {'inside' if point['inside_p99'] else 'outside'})")
        if point.get("distance_to_instability"):
            from ..distance import format_distance

            for line in format_distance(point["distance_to_instability"], indent="  ",
                                        label="the achieved point (median h, mean tau) "):
                print(line)
        elif point.get("distance_to_instability_skipped"):
            print(f"  distance to instability skipped: {point['distance_to_instability_skipped']}")
    elif skipped:
        print(f"  {skipped}")
    print(f"  wrote {out / 'report.json'}, {out / 'delays.csv'}" + (f" and {len(plots)} plots" if plots else ""))
    if skipped:  # a --case that does not load is bad input: the rest of the report is written, the exit says so
        print(f"mgncs report: error: --case {args.case!r}: cannot be loaded; the report lacks its operating point",
              file=sys.stderr)
        return 2
    return 0
