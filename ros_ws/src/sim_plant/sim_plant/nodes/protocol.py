"""What every node of the mgncs ROS graph shares: topic names, QoS, the run configuration, the
simulation clock, the lockstep participant loop, and a clean start/stop of rclpy.

It sits in the lowest package (sim_plant) so that the controllers' nodes and the launcher (analysis)
can import it without reversing the package dependencies. The protocol is described in
docs/ros_graph.md.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

# --- names ---------------------------------------------------------------------------------------
PLANT = "plant"
MGC = "mgc"
LINK = "cyber_link"
PCC_REPORTER = "pcc_reporter"


def lc_name(generator: str) -> str:
    return f"lc_{generator}"


TOPIC_CLOCK = "/clock"                      # rosgraph_msgs/Clock            plant -> anyone
TOPIC_SAMPLE = "/plant/sample"              # PlantSample                    plant -> reporters (local)
TOPIC_STATE = "/plant/state"                # PlantState                     plant -> recorder
TOPIC_APPLIED = "/plant/applied"            # Setpoint (achieved time)       plant -> recorder (realtime)
TOPIC_SETPOINT = "/plant/setpoint"          # Setpoint                       LCs -> plant (local)
TOPIC_STEP = "/sync/step"                   # SyncStep STEP/END              plant -> participants
TOPIC_DONE = "/sync/done"                   # SyncStep READY/DONE/END-ack    participants -> plant
TOPIC_FIELD_MEASUREMENT = "/field/measurement"  # Measurement                reporters -> cyber link
TOPIC_MGC_MEASUREMENT = "/mgc/measurement"  # Measurement (delivered)        cyber link -> MGC
TOPIC_MGC_COMMAND = "/mgc/command"          # Command                        MGC -> cyber link
TOPIC_MGC_ROUND = "/mgc/round"              # SyncStep (the MGC's DONE)      MGC -> LCs
TOPIC_LOSS = "/link/loss"                   # LossNotice                     cyber link -> MGC, plant
TOPIC_LINK_STATUS = "/link/status"          # LinkStatus                     cyber link -> anyone
TOPIC_EVENTS = "/run/events"                # RunEvent                       any -> recorder


def topic_field_command(generator: str) -> str:
    """Command (delivered) from the cyber link to one LC."""
    return f"/field/{generator}/command"


def expected_readers(topic: str, cfg: RunConfig) -> int:
    """Subscriptions a topic has once the whole graph is up (the recorder, if in the run, reads every
    topic). Nodes announce READY only when their publishers see that many, so that no reader, the
    recorder included, misses the first messages of the run."""
    ng = len(cfg.generators)
    graph = {TOPIC_SAMPLE: 1 + ng, TOPIC_STEP: len(cfg.participants), TOPIC_DONE: 1,
             TOPIC_FIELD_MEASUREMENT: 1, TOPIC_MGC_MEASUREMENT: 1, TOPIC_MGC_COMMAND: 1, TOPIC_MGC_ROUND: ng,
             TOPIC_SETPOINT: 1, TOPIC_LOSS: 1 + ng, TOPIC_CLOCK: 0, TOPIC_STATE: 0, TOPIC_APPLIED: 0,
             TOPIC_LINK_STATUS: 0, TOPIC_EVENTS: 0}
    graph.update({topic_field_command(g): 1 for g in cfg.generators})
    if topic not in graph:
        return 0
    return graph[topic] + (1 if cfg.data.get("recorder") else 0)


# Depth of the protocol topics' KEEP_LAST history. Reliable + transient-local: a reader that
# matches late (start-up races, the recorder) still receives what was published before, and bursts
# never overflow (a lockstep round publishes < 20 messages per topic).
PROTOCOL_DEPTH = 1000


def protocol_qos():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=PROTOCOL_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def clock_qos():
    """/clock: reliable and transient-local with depth 1: a late reader gets the current time at once."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def status_qos():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


NAN = math.nan

# --- realtime timing -----------------------------------------------------------------------------
# Realtime: a participant stops sleeping in the wait set HOT_GUARD_WALL_S before each sample instant it
# must react to and polls until its work of that sample is done (at most HOT_MAX_WALL_S after the
# instant). A process asleep when its deadline or a message comes is woken late on this VM (an idle
# vCPU halts; 0.3-1 ms per wake, measured), and a report passes three processes (reporter, cyber link,
# MGC) before the MGC computes; polling keeps them awake for the few milliseconds that matter.
HOT_GUARD_WALL_S = 0.002
HOT_MAX_WALL_S = 0.02
# The plant integrates up to this far ahead of the shared clock, so that each sample is out before its
# instant. A setpoint that reaches the plant after the plant has passed its application time takes
# effect late, so the LCs hand setpoints over earlier than that, by a margin (their lead_s).
PLANT_LEAD_STEPS = 2.5
SETPOINT_MARGIN_S = 0.05


def realtime_plant_lead_s(dt_s: float) -> float:
    """Simulation seconds the realtime plant integrates ahead of the shared clock."""
    return PLANT_LEAD_STEPS * float(dt_s)


def default_lc_lead_s(dt_s: float) -> float:
    """Realtime: how long before a command's delivery time the LC publishes its setpoint (simulation s):
    the plant's lead plus a margin, so that the setpoint is there before the plant integrates past it."""
    return realtime_plant_lead_s(dt_s) + SETPOINT_MARGIN_S


# --- scheduling ----------------------------------------------------------------------------------
# Realtime runs: the launcher asks the nodes on the report path (reporters, cyber link, MGC) for
# SCHED_FIFO at this priority through the environment; it is set before rclpy starts, so that the DDS
# threads inherit it. Other processes on the host (and the plant and the recorder) then cannot delay a
# report by taking its core.
RT_PRIORITY_ENV = "MGNCS_RT_PRIORITY"
SCHEDULING: dict = {"policy": "SCHED_OTHER"}


def apply_scheduling() -> dict:
    """SCHED_FIFO at $MGNCS_RT_PRIORITY if set and permitted; what the process got (also when refused)."""
    raw = os.environ.get(RT_PRIORITY_ENV, "").strip()
    if raw and raw != "0":
        try:
            prio = int(raw)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
            SCHEDULING.update(policy="SCHED_FIFO", priority=prio)
        except (ValueError, OSError) as exc:
            SCHEDULING.update(policy="SCHED_OTHER", refused=f"SCHED_FIFO {raw}: {exc}")
    return SCHEDULING


# --- run configuration ---------------------------------------------------------------------------
@dataclass
class RunConfig:
    """The resolved run (written by ``mgncs run`` as run_config.json; every node reads it)."""

    data: dict
    path: Path | None = None

    @classmethod
    def load(cls, path: str | Path) -> RunConfig:
        p = Path(path)
        try:
            return cls(json.loads(p.read_text()), p)
        except FileNotFoundError:
            raise SystemExit(f"run configuration {p} does not exist (parameter config:=...)") from None
        except json.JSONDecodeError as exc:
            raise SystemExit(f"run configuration {p} is not valid JSON: {exc}") from None

    @property
    def scenario(self) -> dict:
        return self.data["scenario"]

    @property
    def phases(self) -> list[dict]:
        return self.scenario["phases"]

    def phase_index_at(self, t_s: float) -> int:
        """Index of the cyber phase in force at t (the last one with start_s <= t)."""
        idx = 0
        for i, ph in enumerate(self.phases):
            if ph["start_s"] <= t_s:
                idx = i
        return idx

    @property
    def generators(self) -> list[str]:
        return list(self.data["generators"])

    @property
    def sources(self) -> list[str]:
        return ["PCC", *self.generators]

    @property
    def participants(self) -> list[str]:
        return list(self.data["participants"])

    @property
    def clock_mode(self) -> str:
        return self.data.get("clock", {}).get("mode", "lockstep")

    @property
    def rate(self) -> float:
        return float(self.data.get("clock", {}).get("rate", 1.0))

    @property
    def output_dir(self) -> Path | None:
        out = self.data.get("output_dir")
        return Path(out) if out else None

    def timeout(self, name: str, default: float) -> float:
        return float(self.data.get("timeouts", {}).get(name, default))

    @property
    def lc_timeout_s(self) -> float:
        v = self.scenario.get("lc_timeout_s")
        return math.inf if v is None else float(v)


def control_setup(cfg: RunConfig):
    """(case, model, operating point, ControlParams) of the run, computed as the offline simulator does."""
    from controllers.control_law import control_params_from_case

    from ..case import load_case
    from ..model import PlantModel
    from ..powerflow import topology_with

    sc = cfg.scenario
    case = load_case(sc["case"])
    loads = sc.get("loads")
    model = PlantModel(case, topology_with(case, None if loads is None else list(loads)))
    op = model.initialise()
    params = control_params_from_case(case, op.u, model.outputs(op.x, op.y))
    return case, model, op, params


def plant_setup(cfg: RunConfig):
    """(case, model, operating point) without the controller parameters (the plant node)."""
    from ..case import load_case
    from ..model import PlantModel
    from ..powerflow import topology_with

    sc = cfg.scenario
    case = load_case(sc["case"])
    loads = sc.get("loads")
    model = PlantModel(case, topology_with(case, None if loads is None else list(loads)))
    return case, model, model.initialise()


# --- clock ---------------------------------------------------------------------------------------
class SimClock:
    """Simulation time. Lockstep: the time of the last step (the plant is the master). Realtime:
    sim = (wall clock - wall_epoch_s) * rate, the same in every process of the host."""

    def __init__(self):
        self.mode = "lockstep"
        self.rate = 1.0
        self.wall_epoch_s: float | None = None
        self.step_time_s = 0.0

    @property
    def known(self) -> bool:
        return self.mode == "lockstep" or self.wall_epoch_s is not None

    def update(self, step_msg) -> None:
        self.mode = step_msg.clock_mode or "lockstep"
        if self.mode == "realtime":
            self.rate = float(step_msg.rate)
            self.wall_epoch_s = float(step_msg.wall_epoch_s)
        self.step_time_s = max(self.step_time_s, float(step_msg.time_s))

    def now(self) -> float:
        if self.mode == "realtime" and self.wall_epoch_s is not None:
            return (time.time() - self.wall_epoch_s) * self.rate
        return self.step_time_s

    def wall_until(self, t_sim: float) -> float:
        """Wall seconds until sim time t (realtime; <= 0 when it has passed)."""
        if self.mode != "realtime" or self.wall_epoch_s is None:
            return 0.0
        return self.wall_epoch_s + t_sim / self.rate - time.time()


def time_msg(t_s: float):
    from builtin_interfaces.msg import Time

    sec = math.floor(t_s)
    ns = int(round((t_s - sec) * 1e9))
    if ns >= 1_000_000_000:
        sec, ns = sec + 1, ns - 1_000_000_000
    return Time(sec=int(sec), nanosec=ns)


# --- node base classes ---------------------------------------------------------------------------
class GraphNode:
    """An rclpy node with its own single-threaded executor, the run configuration and a summary file."""

    def __init__(self, default_name: str):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.node = rclpy.create_node(default_name)
        self.name = self.node.get_name()
        self.log = self.node.get_logger()
        path = self.node.declare_parameter("config", "").value
        if not path:
            raise SystemExit(f"{self.name}: parameter config:=RUN_CONFIG.json is required")
        self.cfg = RunConfig.load(path)
        out = self.node.declare_parameter("output_dir", str(self.cfg.output_dir or "")).value
        self.output_dir = Path(out) if out else None
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.finished = False
        self.exit_code = 0
        self.clock = SimClock()
        self.clock.mode = self.cfg.clock_mode
        self.cpu_at_start: float | None = None  # process CPU time when the run started (first step)
        self._faults_at_start = 0
        self.gc_pauses = GcPauses()

    def spin_once(self, timeout_s: float) -> None:
        """Wait up to timeout_s for work and do all of it (see ``lean_spin_once``)."""
        lean_spin_once(self.node, self.executor, timeout_s)

    def unmatched_publishers(self) -> list[str]:
        """Topics whose readers are not all matched yet (see ``expected_readers``)."""
        return [f"{p.topic_name} ({p.get_subscription_count()}/{expected_readers(p.topic_name, self.cfg)})"
                for p in self.node.publishers
                if p.get_subscription_count() < expected_readers(p.topic_name, self.cfg)]

    def write_summary(self, data: dict) -> None:
        """nodes/<name>.json in the run directory (read by the launcher)."""
        if self.output_dir is None:
            return
        d = self.output_dir / "nodes"
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / f"{self.name}.json.tmp"
        cpu = time.process_time()
        data = {**data, "cpu_s": cpu, "cpu_run_s": cpu - self.cpu_at_start if self.cpu_at_start is not None else None,
                "major_faults_run": _major_faults() - self._faults_at_start if self.cpu_at_start is not None else None,
                "gc_run": self.gc_pauses.summary(), "scheduling": SCHEDULING}
        tmp.write_text(json.dumps(clean_json(data), indent=1))
        tmp.replace(d / f"{self.name}.json")

    def mark_run_start(self) -> None:
        """The run starts: CPU time, page faults and garbage-collector pauses are counted from here."""
        self.cpu_at_start = time.process_time()
        self._faults_at_start = _major_faults()
        self.gc_pauses.start()

    def event(self, pub, t_s: float, kind: str, name: str, detail: str = "") -> None:
        from microgrid_interfaces.msg import RunEvent

        pub.publish(RunEvent(time_s=float(t_s), source=self.name, kind=kind, name=name, detail=detail))

    def on_interrupt(self) -> None:
        """SIGINT/SIGTERM: write what there is (subclasses)."""

    def destroy(self) -> None:
        try:
            self.executor.remove_node(self.node)
            self.node.destroy_node()
        except Exception:  # noqa: BLE001 - best effort at exit
            pass


def _major_faults() -> int:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_majflt


class GcPauses:
    """Python garbage-collector runs and their pauses (wall clock), per generation, once started."""

    def __init__(self):
        self.by_gen: dict[int, list[float]] = {}
        self._t0 = 0.0

    def start(self) -> None:
        import gc

        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t0 = time.perf_counter()
        else:
            self.by_gen.setdefault(int(info["generation"]), []).append(time.perf_counter() - self._t0)

    def summary(self) -> dict:
        return {f"gen{g}": {"count": len(v), "max_s": max(v), "total_s": sum(v)}
                for g, v in sorted(self.by_gen.items())}


def lean_spin_once(node, executor, timeout_s: float) -> bool:
    """One wait on the node's subscriptions, services and timers; then every queued message of every
    ready subscription goes to its callback directly (in arrival order per subscription), and services
    and timers are left to the standard executor. This is what rclpy's executor does, without its
    per-message task machinery and per-call timeout timer: about 2x less CPU and latency per hop,
    which is most of a lockstep round. Returns True if anything was handled."""
    from rclpy.executors import ExternalShutdownException
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    ctx = node.context
    subs = list(node.subscriptions)
    srvs = list(node.services)
    tmrs = list(node.timers)
    ws = _rclpy.WaitSet(len(subs), 0, len(tmrs), 0, len(srvs), 0, ctx.handle)
    ws.clear_entities()
    for sub in subs:
        ws.add_subscription(sub.handle)
    for srv in srvs:
        ws.add_service(srv.handle)
    for tmr in tmrs:
        ws.add_timer(tmr.handle)
    ws.wait(max(0, int(timeout_s * 1e9)))
    if not ctx.ok():
        raise ExternalShutdownException()
    ready = ws.get_ready_entities("subscription")
    other = bool(ws.get_ready_entities("service")) or bool(ws.get_ready_entities("timer"))
    worked = other
    if ready:
        for sub in subs:
            if sub.handle.pointer in ready:
                while True:
                    got = sub.handle.take_message(sub.msg_type, sub.raw)
                    if got is None:
                        break
                    worked = True
                    sub.callback(got[0])
    if other:
        for _ in range(len(srvs) + len(tmrs)):
            executor.spin_once(timeout_sec=0)
    return worked


class Participant(GraphNode):
    """A node that takes part in the lockstep protocol: announces READY until the first step, gets
    STEP/END announcements from the plant and answers DONE (see docs/ros_graph.md)."""

    READY_PERIOD_S = 0.2

    def __init__(self, default_name: str):
        super().__init__(default_name)
        from microgrid_interfaces.msg import SyncStep

        self._SyncStep = SyncStep
        self.done_pub = self.node.create_publisher(SyncStep, TOPIC_DONE, protocol_qos())
        self.node.create_subscription(SyncStep, TOPIC_STEP, self._on_sync, protocol_qos())
        self.steps: dict[int, object] = {}
        self.started = False
        self.end_status = ""
        self._last_ready = 0.0
        self._idle_since = time.monotonic()

    # subclasses override
    def on_step(self, msg) -> None:
        """A STEP announcement (called once per step, in the order received)."""

    def poll(self) -> None:
        """Called after every executor turn: do whatever has become possible."""

    def next_wakeup_s(self) -> float:
        """Wall seconds until the node needs to run without a message (realtime timers)."""
        return 0.1

    def critical_time_s(self) -> float | None:
        """Realtime: the simulation time of the next sample this node must react to at once (its
        report goes out, or the reports of it pass through), None if there is none pending. The run
        loop polls from HOT_GUARD_WALL_S before it until the node's work of that sample is done."""
        return None

    def on_end(self, msg) -> None:
        """The run is over: write summaries."""

    def on_interrupt(self) -> None:
        self.on_end(None)

    def _on_sync(self, msg) -> None:
        S = self._SyncStep
        self.touch()
        if msg.kind == S.STEP:
            if msg.step_index in self.steps:
                return
            if not self.started:
                self.mark_run_start()
            self.started = True
            self.clock.update(msg)
            self.steps[int(msg.step_index)] = msg
            self.on_step(msg)
        elif msg.kind == S.END:
            self.started = True
            self.end_status = msg.status
            self.finished = True

    def send_done(self, k: int, t_s: float, **fields) -> None:
        S = self._SyncStep
        msg = S(step_index=int(k), time_s=float(t_s), next_time_s=NAN, participant=self.name, done=True,
                kind=S.DONE, **fields)
        self.done_pub.publish(msg)
        return msg

    def run(self) -> int:
        S = self._SyncStep
        stall_s = self.cfg.timeout("participant_idle_s", 600.0)
        t_match = time.monotonic() + self.cfg.timeout("match_s", 20.0)
        matched = False
        while not self.finished:
            if not matched:
                missing = self.unmatched_publishers()
                matched = not missing or time.monotonic() > t_match
                if missing and matched:
                    self.log.warning(f"starting with unmatched readers: {', '.join(missing)}")
            if matched and not self.started and time.monotonic() - self._last_ready >= self.READY_PERIOD_S:
                self.done_pub.publish(S(step_index=0, time_s=0.0, next_time_s=NAN, participant=self.name,
                                        done=False, kind=S.READY))
                self._last_ready = time.monotonic()
            timeout = min(self.READY_PERIOD_S, self.next_wakeup_s())
            hot = False
            if self.clock.mode == "realtime" and self.clock.known:
                t_crit = self.critical_time_s()
                if t_crit is not None:
                    until = self.clock.wall_until(t_crit)
                    if -HOT_MAX_WALL_S < until <= HOT_GUARD_WALL_S:
                        timeout, hot = 0.0, True
                    elif until > HOT_GUARD_WALL_S:
                        timeout = min(timeout, until - HOT_GUARD_WALL_S)
            self.spin_once(timeout)
            self.poll()
            if hot:
                os.sched_yield()  # polling: let the other processes of the round have the core
            if time.monotonic() - self._idle_since > stall_s:
                self.log.error(f"nothing from the plant for {stall_s:.0f} s: giving up")
                self.exit_code = 3
                break
        self.on_end(None)
        # Acknowledge the end so the plant knows every summary is written.
        self.done_pub.publish(S(step_index=0, time_s=self.clock.now(), next_time_s=NAN, participant=self.name,
                                done=True, kind=S.END, status="exit"))
        _linger(self, 0.3)
        return self.exit_code

    def touch(self) -> None:
        """Something arrived from the graph: reset the idle timer."""
        self._idle_since = time.monotonic()


def _linger(node: GraphNode, seconds: float) -> None:
    """Keep spinning briefly so reliable messages just published reach their readers."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        node.spin_once(0.05)


def clean_json(o):
    """Plain JSON: numpy scalars and arrays to Python, non-finite floats to null."""
    import numpy as np

    if isinstance(o, dict):
        return {str(k): clean_json(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [clean_json(v) for v in o]
    if isinstance(o, np.ndarray):
        return clean_json(o.tolist())
    if isinstance(o, np.generic):
        return clean_json(o.item())
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def finite_or_none(x: float | None):
    return None if x is None or not math.isfinite(x) else float(x)


def main_wrapper(factory, argv: list[str] | None = None) -> int:
    """rclpy.init, build the node, run it; SIGINT/SIGTERM end it cleanly (exit 0), errors exit 1."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    argv = sys.argv if argv is None else argv
    sched = apply_scheduling()
    if "refused" in sched:
        print(f"normal scheduling ({sched['refused']})", file=sys.stderr)
    rclpy.init(args=argv)
    obj = None
    code = 0
    try:
        obj = factory()
        if os.environ.get("MGNCS_PROFILE_NODE") == obj.name and obj.output_dir is not None:
            import cProfile  # developer aid: a profile of this node in the run directory

            prof = cProfile.Profile()
            code = prof.runcall(obj.run)
            prof.dump_stats(str(obj.output_dir / f"{obj.name}.prof"))
        else:
            code = obj.run()
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
        if obj is not None:
            try:
                obj.on_interrupt()
            except Exception as exc:  # noqa: BLE001
                print(f"{getattr(obj, 'name', '?')}: error while stopping: {exc}", file=sys.stderr)
    except SystemExit as exc:
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
            code = 2
        else:
            code = int(exc.code or 0)
    finally:
        if obj is not None:
            obj.destroy()
        rclpy.try_shutdown()
    return code


def pid_line(name: str) -> None:
    print(f"NODE_UP {name} pid={os.getpid()}", flush=True)
