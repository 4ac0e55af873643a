"""mgncs live view: subscribes to the graph and streams it over the Foxglove WebSocket protocol.

Command line (the launcher's ``mgncs run ... --foxglove [PORT]`` starts it this way)::

    python -m microgrid_graph.nodes.live_view --ros-args -p config:=RUN_DIR/run_config.json \
        -p output_dir:=RUN_DIR -p port:=8765 -p host:=127.0.0.1

The channels and what they hold: ``microgrid_graph.live_channels``. Out of the control path by
construction: every subscription is best-effort and volatile (a reliable writer never waits for this
reader's acknowledgements, and it is not one of the readers the nodes wait for at start-up), the
process runs at normal priority with a positive nice value (never SCHED_FIFO, whatever the launcher's
environment says), and a message is handed to the Foxglove server without blocking (the SDK drops a slow
client's oldest queued message). On SIGINT/SIGTERM it writes ``nodes/live_view.json`` (messages received
per graph topic and logged per channel) and exits 0; a port it cannot listen on exits 2.
"""

from __future__ import annotations

import faulthandler
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

from ..live_channels import DEFAULT_HOST, DEFAULT_PORT, LiveServer, LiveViewError, check_port
from ..node_base import end_process
from ..run_config import RunConfig
from ..scheduling import RT_PRIORITY_ENV

NAME = "live_view"
NICE = 10  # below the graph's nodes: on a busy host the viewer falls behind, the graph does not
DEPTH = 200  # per-topic reader history; best-effort, so an overflow drops the oldest, never blocks a writer


def _types():
    from microgrid_interfaces.msg import LinkStatus, LossNotice, PlantSample, RunEvent, Setpoint

    from ..names import TOPIC_APPLIED, TOPIC_EVENTS, TOPIC_LINK_STATUS, TOPIC_LOSS, TOPIC_SAMPLE, TOPIC_SETPOINT

    return {TOPIC_SAMPLE: PlantSample, TOPIC_APPLIED: Setpoint, TOPIC_SETPOINT: Setpoint, TOPIC_LOSS: LossNotice,
            TOPIC_LINK_STATUS: LinkStatus, TOPIC_EVENTS: RunEvent}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    os.environ.pop(RT_PRIORITY_ENV, None)
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        os.nice(NICE)
    except OSError:
        pass
    import rclpy
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    faulthandler.enable()
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    stop = threading.Event()
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    node = rclpy.create_node(NAME)
    try:
        cfg_path = node.declare_parameter("config", "").value
        if not cfg_path:
            raise LiveViewError("parameter config:=RUN_CONFIG.json is required")
        cfg = RunConfig.load(cfg_path)
        out = node.declare_parameter("output_dir", str(cfg.output_dir or "")).value
        host = str(node.declare_parameter("host", DEFAULT_HOST).value)
        port = check_port(node.declare_parameter("port", DEFAULT_PORT).value, "port")
        server = LiveServer(cfg.generators, realtime=cfg.clock_mode == "realtime", host=host, port=port)
    except (LiveViewError, ValueError, OSError) as exc:
        print(f"mgncs-live-view: error: {exc}", file=sys.stderr, flush=True)
        end_process(2, node)
    received: dict[str, int] = {}
    types = _types()
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=DEPTH, reliability=ReliabilityPolicy.BEST_EFFORT,
                     durability=DurabilityPolicy.VOLATILE)
    errors: list[str] = []
    for topic in server.topics():
        received[topic] = 0

        def on_message(msg, topic=topic):
            received[topic] += 1
            try:
                server.publish(topic, msg)
            except Exception as exc:  # noqa: BLE001 - a bad message must not end the view; counted and kept
                if len(errors) < 20:
                    errors.append(f"{topic}: {type(exc).__name__}: {exc}")

        node.create_subscription(types[topic], topic, on_message, qos)
    print(f"LIVE_VIEW_READY {server.url} channels {' '.join(server.counts)}", flush=True)
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor()
    executor.add_node(node)
    t0 = time.monotonic()
    try:
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
    except KeyboardInterrupt:
        pass
    summary = {"node": NAME, **server.summary(), "received": received, "errors": errors,
               "wall_s": time.monotonic() - t0, "cpu_s": time.process_time()}
    server.stop()
    if out:
        try:
            (Path(out) / "nodes").mkdir(parents=True, exist_ok=True)
            (Path(out) / "nodes" / f"{NAME}.json").write_text(json.dumps(summary, indent=2))
        except OSError as exc:
            print(f"mgncs-live-view: cannot write its summary: {exc}", file=sys.stderr, flush=True)
    print(f"mgncs-live-view: received {sum(received.values())} messages {received}; logged {summary['logged']}",
          file=sys.stderr, flush=True)
    end_process(0, node)


if __name__ == "__main__":
    sys.exit(main())
