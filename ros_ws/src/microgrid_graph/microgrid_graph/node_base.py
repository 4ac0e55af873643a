"""The base of every graph node: an rclpy node with its own executor, the run configuration, the
simulation clock, a summary file, and a clean start and stop of rclpy (``main_wrapper``)."""

from __future__ import annotations

import faulthandler
import json
import math
import os
import signal
import sys
import time
from pathlib import Path
from typing import NoReturn

from .channels import Channels
from .clock import SimClock
from .executor import lean_spin_once
from .names import expected_readers
from .run_config import RunConfig
from .scheduling import SCHEDULING, apply_scheduling


class GraphNode:
    """An rclpy node with its own single-threaded executor, the run configuration and a summary file."""

    def __init__(self, default_name: str):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.node = rclpy.create_node(default_name)
        self.name = self.node.get_name()
        # on the shared /run/events: "mg2/mgc" for a networked run's node in /mg2, else the plain name
        ns = self.node.get_namespace().strip("/")
        self.event_source = f"{ns}/{self.name}" if ns else self.name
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
        self.channels = Channels(self)
        self.pub_events = self.channels.pub_events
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
        ns = self.node.get_namespace().strip("/")
        if ns:  # a networked run's /mg2/mgc: nodes/mg2/mgc.json
            d = d / ns
        tmp = d / f"{self.name}.json.tmp"
        cpu = time.process_time()
        data = {**data, "cpu_s": cpu, "cpu_run_s": cpu - self.cpu_at_start if self.cpu_at_start is not None else None,
                "major_faults_run": _major_faults() - self._faults_at_start if self.cpu_at_start is not None else None,
                "gc_run": self.gc_pauses.summary(), "scheduling": SCHEDULING, "messages": self.channels.summary()}
        self.write_atomically(tmp, d / f"{self.name}.json",
                              lambda path: path.write_text(json.dumps(clean_json(data), indent=1)))

    def write_atomically(self, tmp: Path, final: Path, write) -> bool:
        """write(tmp), then rename it over ``final``: a full disk or a kill leaves the previous ``final``
        intact. A failure is logged and makes the node exit non-zero."""
        try:
            final.parent.mkdir(parents=True, exist_ok=True)
            write(tmp)
            tmp.replace(final)
            return True
        except OSError as exc:
            self.log.error(f"could not write {final}: {exc.strerror or exc}")
            tmp.unlink(missing_ok=True)
            self.exit_code = self.exit_code or 5
            return False

    def freeze_heap(self) -> None:
        """Collect once and move everything alive (modules, the case, the model, rclpy) to the garbage
        collector's permanent generation, before the run: later full collections then scan only what the
        run allocates. Without it one full collection of a node's start-up heap (20-26 ms measured in the
        cyber link and the MGC) delayed a realtime round by as much."""
        import gc

        gc.collect()
        gc.freeze()

    def mark_run_start(self) -> None:
        """The run starts: CPU time, page faults and garbage-collector pauses are counted from here."""
        self.cpu_at_start = time.process_time()
        self._faults_at_start = _major_faults()
        self.gc_pauses.start()

    def event(self, pub, t_s: float, kind: str, name: str, detail: str = "") -> None:
        from microgrid_interfaces.msg import RunEvent

        pub.publish(RunEvent(time_s=float(t_s), source=self.event_source, kind=kind, name=name, detail=detail))

    def on_interrupt(self) -> None:
        """SIGINT/SIGTERM: write what there is (subclasses)."""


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


def linger(node: GraphNode, seconds: float) -> None:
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



def _save_on_stop(obj) -> None:
    """A node stopped early writes what it has (``on_interrupt``); an error there is reported, not raised."""
    if obj is None:
        return
    try:
        obj.on_interrupt()
    except Exception as exc:  # noqa: BLE001
        print(f"{getattr(obj, 'name', '?')}: error while stopping: {exc}", file=sys.stderr)


def end_process(code: int, node=None) -> NoReturn:
    """End a node's process once its work is saved and its last lines are printed: its DDS endpoints are
    destroyed, the node handle and the DDS participant are not torn down.

    Why: Fast DDS's teardown of a finished node sometimes hangs or crashes (SIGSEGV in the recorder after its
    file was closed: 1 in 15 kill tests on a loaded 2-core VM); rmw_fastrtps issue 761 reports the same
    crashes and the same workaround. The hang seen in CI was in rcl's node finalisation
    (``Node.destroy_node`` -> ``destroy_when_not_in_use``) after the endpoints were gone, inside native code
    that holds the GIL, so no Python timer could end the process. Destroying the endpoints lets the other
    participants unmatch them at once (a reliable writer elsewhere stops waiting for this reader's
    acknowledgements); the node handle is left to the exit. faulthandler's watchdog runs without the GIL: if
    even that hangs, the stacks go to the node's log and the process exits with status 1 after 5 s. The
    kernel closes the sockets, and the launcher removes the shared-memory segments left behind with Fast DDS's
    own `fastdds shm clean` (launcher.clean_dds_shared_memory)."""
    sys.stdout.flush()
    sys.stderr.flush()
    if node is not None:
        faulthandler.dump_traceback_later(5.0, exit=True)
        for items, destroy in ((node.publishers, node.destroy_publisher),
                               (node.subscriptions, node.destroy_subscription),
                               (node.clients, node.destroy_client), (node.services, node.destroy_service)):
            for item in list(items):
                try:
                    destroy(item)
                except Exception:  # noqa: BLE001 - the process ends either way
                    pass
    os._exit(code)


def main_wrapper(factory, argv: list[str] | None = None) -> NoReturn:
    """rclpy.init, build the node, run it; SIGINT/SIGTERM end it cleanly (exit 0), errors exit 1. The process
    ends here (`end_process`)."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    argv = sys.argv if argv is None else argv
    sched = apply_scheduling()
    if "refused" in sched:
        print(f"normal scheduling ({sched['refused']})", file=sys.stderr)
    rclpy.init(args=argv)
    faulthandler.enable()  # a crash in native code (DDS) leaves the Python stacks in the node's log
    # The launcher sends SIGUSR1 to a node that ignored SIGINT for its grace period, before SIGTERM: the
    # stacks of all its threads go to its log, so a hang says where it is.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    obj = None
    code = 0
    try:
        obj = factory()
        if obj.name in os.environ.get("MGNCS_PROFILE_NODE", "").split(",") and obj.output_dir is not None:
            import cProfile  # developer aid: a profile of this node (or comma-separated nodes) in the run directory

            # MGNCS_PROFILE_TIMER=cpu: the main thread's CPU time instead of wall time (on a loaded host a
            # publish's wall time is mostly the readers it wakes running in its place)
            cpu = os.environ.get("MGNCS_PROFILE_TIMER") == "cpu"
            prof = cProfile.Profile(time.thread_time) if cpu else cProfile.Profile()
            code = prof.runcall(obj.run)
            prof.dump_stats(str(obj.output_dir / f"{obj.name}.prof"))
        else:
            code = obj.run()
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 0
        _save_on_stop(obj)
    except SystemExit as exc:
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
            code = 2
        else:
            code = int(exc.code or 0)
    except Exception as exc:  # noqa: BLE001 - an unexpected error: say it, keep what there is, exit 1
        import traceback

        traceback.print_exc()
        print(f"{getattr(obj, 'name', '?')}: stopped by {type(exc).__name__}: {exc}", file=sys.stderr)
        code = 1
        _save_on_stop(obj)
    end_process(code, None if obj is None else obj.node)

