"""``mgncs run``: the whole ROS graph of a scenario, every node its own OS process.

There is no ros2 launch on PyPI; this is the project's launcher. It resolves the scenario into
run_config.json (read by every node), gives the graph its own ROS_DOMAIN_ID (locked host-wide, see
``analysis.ros.domain``) with discovery on localhost and ROS logs inside the run directory, starts the
recorder (if ``analysis.nodes.recorder_node`` exists), the participants and the plant, watches them,
and stops all cleanly when the run ends, on Ctrl-C, or when a node fails (naming it and its exit
status). Then it writes summary.json and the plots.

Run directory::

    run_config.json   resolved scenario, clock and parameters (what every node reads)
    scenario.json     the scenario as given (raw)
    run.json          domain id, command lines, pids, exit statuses, outcome
    run.mcap          the recording (recorder node), if the recorder is available
    plant_trajectory.npz, nodes/<node>.json   what the nodes saved
    summary.json, pcc.png, powers.png, timeseries.csv, samples.csv
    logs/<node>.log, ros_log/
"""

from __future__ import annotations

import ctypes
import dataclasses
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from sim_plant.nodes.protocol import LINK, MGC, PCC_REPORTER, PLANT, RT_PRIORITY_ENV, lc_name

from ..scenario import Scenario
from . import domain as domains

NODE_MODULES = {
    PLANT: "sim_plant.nodes.plant_node",
    MGC: "controllers.nodes.mgc_node",
    LINK: "controllers.nodes.cyber_link_node",
    PCC_REPORTER: "controllers.nodes.reporter_node",
    "lc": "controllers.nodes.lc_node",
}
RECORDER_MODULE = "analysis.nodes.recorder_node"
RECORDER = "recorder"
CLOCK_MODES = ("lockstep", "realtime")
# Realtime: SCHED_FIFO priority asked for the reporters, the cyber link and the MGC (0: normal scheduling).
DEFAULT_RT_PRIORITY = 10

DEFAULT_TIMEOUTS = {"startup_s": 60.0, "match_s": 20.0, "round_s": 60.0, "end_ack_s": 5.0,
                    "participant_idle_s": 600.0}


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)

class LaunchError(RuntimeError):
    pass


def _leg_dict(leg) -> dict:
    d = dataclasses.asdict(leg)
    d["dos"] = [dict(w) for w in d["dos"]]
    d["trace_s"] = list(d["trace_s"])
    return d


def resolve_run_config(sc: Scenario, clock: str, rate: float, out_dir: Path,
                       timeouts: dict | None = None) -> dict:
    """Everything the nodes need, as plain JSON (nodes in sim_plant and controllers cannot import the
    analysis package's Scenario)."""
    from sim_plant.case import load_case

    case = load_case(sc.case)
    gens = [g.name for g in case.generators]
    phases = [{"start_s": ph.start_s, "h_s": ph.h_s, "reorder": ph.link.reorder, "up": _leg_dict(ph.link.up),
               "down": _leg_dict(ph.link.down)} for ph in sc.phases]
    return {
        "format": "mgncs-run-config/1",
        "scenario": {
            "name": sc.name, "description": sc.description, "source": sc.source, "case": sc.case,
            "loads": None if sc.loads is None else list(sc.loads), "duration_s": sc.duration_s, "dt_s": sc.dt_s,
            "record_interval_s": sc.record_interval_s, "seed": sc.seed, "phases": phases,
            "events": [{"at_s": e.at_s, "event": e.event} for e in sc.events],
            "perturbations": [{"at_s": p.at_s, "kind": p.kind, "delta_f_pu": p.delta_f_pu,
                               "delta_v_pu": p.delta_v_pu} for p in sc.perturbations],
            "mgc_deadline_s": sc.mgc_deadline_s,
            "lc_timeout_s": None if math.isinf(sc.lc_timeout_s) else sc.lc_timeout_s,
        },
        "generators": gens,
        "participants": [LINK, MGC, PCC_REPORTER, *[lc_name(g) for g in gens]],
        "clock": {"mode": clock, "rate": rate},
        "output_dir": str(out_dir),
        "timeouts": {**DEFAULT_TIMEOUTS, **(timeouts or {})},
    }


def describe_exit(rc: int | None) -> str:
    if rc is None:
        return "still running"
    if rc < 0:
        try:
            name = signal.Signals(-rc).name
        except ValueError:
            name = f"signal {-rc}"
        return f"killed by {name} (exit status {rc})"
    return f"exit status {rc}"


def _pdeathsig():
    """Child side of Popen: die with the launcher even if it is SIGKILLed (Linux prctl)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class NodeProc:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    rc: int | None = None
    stopped_by_us: bool = False
    started_wall: float = 0.0

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def poll(self) -> int | None:
        if self.proc is not None and self.rc is None:
            self.rc = self.proc.poll()
        return self.rc


@dataclass
class RunOutcome:
    status: str                       # "completed", "diverged", "failed", "interrupted"
    exit_code: int
    out_dir: Path
    domain_id: int
    message: str = ""
    nodes: dict[str, dict] = field(default_factory=dict)
    summary: dict | None = None
    wall_s: float = 0.0


class GraphRun:
    def __init__(self, scenario: Scenario, out_dir: Path, clock: str = "lockstep", rate: float = 1.0,
                 domain_id: int | None = None, isolation: bool = True, record: bool = True,
                 timeouts: dict | None = None, plots: bool = True, rt_priority: int = DEFAULT_RT_PRIORITY,
                 log=print):
        if clock not in CLOCK_MODES:
            raise LaunchError(f"--clock must be one of {', '.join(CLOCK_MODES)} (got {clock!r})")
        if not (math.isfinite(rate) and rate > 0):
            raise LaunchError(f"--rate must be a positive number (got {rate})")
        if not 0 <= rt_priority <= 99:
            raise LaunchError(f"--rt-priority must be in 0..99 (got {rt_priority})")
        self.sc, self.clock, self.rate = scenario, clock, rate
        self.rt_priority = int(rt_priority)
        self.out = Path(out_dir).resolve()
        self.isolation, self.record, self.plots = isolation, record, plots
        self.log = log
        self.timeouts = timeouts
        self.domain_id = domain_id
        self._own_lock = False
        self.nodes: dict[str, NodeProc] = {}
        self.t0 = time.monotonic()

    # --- set-up -----------------------------------------------------------------------------------
    def _pick_domain(self) -> int:
        note = f"mgncs run {self.sc.name} -> {self.out}"
        if self.domain_id is None:
            if not self.isolation:
                raw = os.environ.get("ROS_DOMAIN_ID", "0")
                return int(raw) if raw.strip().isdigit() else 0
            d = domains.acquire_domain_id(note)
            self._own_lock = True
            return d
        if not 0 <= self.domain_id <= 232:
            raise LaunchError(f"--domain-id must be in 0..232 (got {self.domain_id})")
        # Lock it if we can; a caller (a test fixture) may already hold it for us.
        self._own_lock = domains.try_lock_domain_id(self.domain_id, note)
        return self.domain_id

    def _env(self) -> dict[str, str]:
        env = dict(os.environ)
        env["ROS_DOMAIN_ID"] = str(self.domain_id)
        if self.isolation:
            env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
            for var in ("ROS_LOCALHOST_ONLY", "ROS_STATIC_PEERS", "ROS_DISCOVERY_SERVER"):
                env.pop(var, None)
        env["ROS_LOG_DIR"] = str(self.out / "ros_log")
        env["ROS_HOME"] = str(self.out / "ros_home")
        env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
        env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
        env["PYTHONUNBUFFERED"] = "1"
        if self.clock == "realtime":
            # No BLAS worker threads: the matrices are small, and idle OpenBLAS threads spin on the cores
            # the graph needs to be on time (measured: the plant's CPU time 7x with them).
            for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
                env.setdefault(var, "1")
        env.setdefault("MPLBACKEND", "Agg")
        return env

    def _argv(self, module: str, name: str, extra: list[str]) -> list[str]:
        cfg = self.out / "run_config.json"
        return [sys.executable, "-m", module, "--ros-args", "-r", f"__node:={name}", "-p", f"config:={cfg}",
                "-p", f"output_dir:={self.out}", *extra]

    def _plan(self, cfg: dict) -> list[NodeProc]:
        logs = self.out / "logs"
        plan = []
        if self.record:
            from .graph import recorded_topics

            topics = " ".join(f"{t}:{ty}" for t, ty in recorded_topics(cfg["generators"]))
            argv = [sys.executable, "-m", RECORDER_MODULE, "--ros-args", "-p", f"output:={self.out / 'run.mcap'}",
                    "-p", f"topics:={topics}"]
            plan.append(NodeProc(RECORDER, argv, logs / f"{RECORDER}.log"))
        plan.append(NodeProc(LINK, self._argv(NODE_MODULES[LINK], LINK, []), logs / f"{LINK}.log"))
        plan.append(NodeProc(MGC, self._argv(NODE_MODULES[MGC], MGC, []), logs / f"{MGC}.log"))
        plan.append(NodeProc(PCC_REPORTER, self._argv(NODE_MODULES[PCC_REPORTER], PCC_REPORTER, []),
                             logs / f"{PCC_REPORTER}.log"))
        for g in cfg["generators"]:
            n = lc_name(g)
            plan.append(NodeProc(n, self._argv(NODE_MODULES["lc"], n, ["-p", f"generator:={g}"]), logs / f"{n}.log"))
        plant_extra = ["-p", f"clock:={self.clock}", "-p", f"rate:={float(self.rate)!r}"]
        plan.append(NodeProc(PLANT, self._argv(NODE_MODULES[PLANT], PLANT, plant_extra), logs / f"{PLANT}.log"))
        return plan

    def _start(self, np_: NodeProc, env: dict) -> None:
        np_.log_path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(np_.log_path, "wb")
        try:
            if self.clock == "realtime" and self.rt_priority > 0 and np_.name not in (PLANT, RECORDER):
                env = {**env, RT_PRIORITY_ENV: str(self.rt_priority)}  # the report path: see protocol
            np_.proc = subprocess.Popen(np_.argv, env=env, stdin=subprocess.DEVNULL, stdout=fh,
                                        stderr=subprocess.STDOUT, preexec_fn=_pdeathsig, cwd=str(self.out))
        finally:
            fh.close()
        np_.started_wall = time.time()
        self.nodes[np_.name] = np_
        self.log(f"  started {np_.name:<13} pid {np_.pid}")

    def _write_run_json(self, outcome: RunOutcome | None = None) -> None:
        data = {
            "scenario": self.sc.name, "clock": self.clock, "rate": self.rate, "domain_id": self.domain_id,
            "isolation": self.isolation, "out_dir": str(self.out), "launcher_pid": os.getpid(),
            "started_unix_s": time.time() - (time.monotonic() - self.t0),
            "nodes": {n.name: {"pid": n.pid, "argv": n.argv, "log": str(n.log_path), "exit_status": n.rc,
                               "exit": describe_exit(n.rc) if n.proc else "not started"}
                      for n in self.nodes.values()},
        }
        if outcome is not None:
            data.update({"status": outcome.status, "exit_code": outcome.exit_code, "message": outcome.message,
                         "wall_s": outcome.wall_s})
        tmp = self.out / "run.json.tmp"
        tmp.write_text(json.dumps(data, indent=2))
        tmp.replace(self.out / "run.json")

    def _wait_recorder_ready(self, rec: NodeProc, timeout: float = 20.0) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if rec.poll() is not None:
                raise _NodeFailed(rec)
            try:
                if b"RECORDER_READY" in rec.log_path.read_bytes():
                    return
            except OSError:
                pass
            time.sleep(0.05)
        self.log(f"mgncs run: the recorder did not report RECORDER_READY within {timeout:.0f} s; continuing")

    # --- stop -------------------------------------------------------------------------------------
    def _stop(self, names: list[str], grace_s: float = 8.0) -> None:
        alive = [self.nodes[n] for n in names if n in self.nodes and self.nodes[n].poll() is None]
        for sig, wait in ((signal.SIGINT, grace_s), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            alive = [n for n in alive if n.poll() is None]
            if not alive:
                return
            for n in alive:
                n.stopped_by_us = True
                try:
                    n.proc.send_signal(sig)
                except ProcessLookupError:
                    pass
            t_end = time.monotonic() + wait
            while time.monotonic() < t_end and any(n.poll() is None for n in alive):
                time.sleep(0.05)

    # --- without starting anything (containers) ----------------------------------------------------
    def prepare(self) -> list[NodeProc]:
        """Write run_config.json and scenario.json, return the node command lines (for nodes started
        elsewhere, e.g. one container each: docker/docker-compose.yml)."""
        self.out.mkdir(parents=True, exist_ok=True)
        cfg = resolve_run_config(self.sc, self.clock, self.rate, self.out, self.timeouts)
        cfg["recorder"] = self.record
        (self.out / "run_config.json").write_text(json.dumps(cfg, indent=2))
        (self.out / "scenario.json").write_text(json.dumps(self.sc.raw, indent=2, default=str))
        return self._plan(cfg)

    def summarise_existing(self) -> dict:
        """summary.json and plots of a run whose nodes ran elsewhere (their files are in the run dir)."""
        self.domain_id = self.domain_id if self.domain_id is not None else -1
        outcome = RunOutcome("completed", 0, self.out, self.domain_id, "nodes started outside the launcher")
        status, message, code = self._plant_status()
        outcome.status, outcome.message, outcome.exit_code = status, message, code
        return self._summarise(outcome)

    # --- run --------------------------------------------------------------------------------------
    def run(self) -> RunOutcome:
        self.out.mkdir(parents=True, exist_ok=True)
        self.domain_id = self._pick_domain()
        # SIGTERM (a supervisor, `kill`) stops the graph as Ctrl-C does; SIGINT is re-armed because a
        # shell starts background jobs with it ignored.
        previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, _raise_interrupt)
        try:
            return self._run()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            if self._own_lock:
                domains.release_domain_id(self.domain_id)

    def _run(self) -> RunOutcome:
        cfg = resolve_run_config(self.sc, self.clock, self.rate, self.out, self.timeouts)
        if self.record and importlib.util.find_spec(RECORDER_MODULE) is None:
            self.log(f"mgncs run: {RECORDER_MODULE} is not installed: nothing will be recorded (no run.mcap)")
            self.record = False
        cfg["recorder"] = self.record  # the nodes wait for the recorder's subscriptions before starting
        (self.out / "run_config.json").write_text(json.dumps(cfg, indent=2))
        (self.out / "scenario.json").write_text(json.dumps(self.sc.raw, indent=2, default=str))
        for stale in ("plant_trajectory.npz", "summary.json"):
            (self.out / stale).unlink(missing_ok=True)
        for old in (self.out / "nodes").glob("*.json") if (self.out / "nodes").is_dir() else []:
            old.unlink()
        env = self._env()
        iso = "localhost discovery" if self.isolation else "no isolation"
        self.log(f"mgncs run {self.sc.name}: {self.sc.duration_s:g} s, {self.clock}"
                 f"{f' x{self.rate:g}' if self.clock == 'realtime' else ''}, ROS_DOMAIN_ID={self.domain_id} ({iso}), "
                 f"out {self.out}")
        status, message, code = "completed", "", 0
        try:
            plan = self._plan(cfg)
            for np_ in plan:
                if np_.name == PLANT:
                    continue
                self._start(np_, env)
                if np_.name == RECORDER:
                    self._wait_recorder_ready(np_)
            self._start(next(p for p in plan if p.name == PLANT), env)
            self._write_run_json()
            self._watch()
            status, message, code = self._plant_status()
        except _NodeFailed as exc:
            n = exc.node
            status, code = "failed", 1
            message = f"node {n.name} (pid {n.pid}) {describe_exit(n.rc)}"
            self.log(f"mgncs run: {message}; stopping the others")
            self._stop([x for x in self.nodes if x != n.name])
        except KeyboardInterrupt:
            status, code, message = "interrupted", 130, "interrupted (Ctrl-C or SIGTERM)"
            self.log("mgncs run: interrupted; stopping every node")
            self._stop(list(self.nodes))
        finally:
            self._stop(list(self.nodes))
        for n in self.nodes.values():
            how = describe_exit(n.rc)
            self.log(f"  {n.name:<13} {'stopped' if n.stopped_by_us else 'exited'} ({how})")
        outcome = RunOutcome(status, code, self.out, self.domain_id, message,
                             {n.name: {"pid": n.pid, "exit_status": n.rc} for n in self.nodes.values()},
                             wall_s=time.monotonic() - self.t0)
        if (self.out / "plant_trajectory.npz").exists():
            try:
                outcome.summary = self._summarise(outcome)
            except Exception as exc:  # noqa: BLE001 - report, do not hide the run's own status
                self.log(f"mgncs run: could not summarise the run: {type(exc).__name__}: {exc}")
                if code == 0:
                    outcome.status, outcome.exit_code, outcome.message = "failed", 1, f"summary failed: {exc}"
        self._write_run_json(outcome)
        if outcome.exit_code:
            self.log(f"mgncs run: FAILED: {outcome.message}")
        return outcome

    def _watch(self) -> None:
        """Until the plant has finished and the participants have exited; raises _NodeFailed."""
        plant_done_at = None
        clean_exit: dict[str, float] = {}  # participants that exited 0 (normally after the plant's END)
        while True:
            now = time.monotonic()
            for n in self.nodes.values():
                rc = n.poll()
                if rc is None:
                    continue
                if rc != 0:
                    if n.name == RECORDER and plant_done_at is not None:
                        continue
                    raise _NodeFailed(n)
                if n.name == PLANT:
                    plant_done_at = plant_done_at or now
                else:
                    clean_exit.setdefault(n.name, now)
            if plant_done_at is None:
                early = [x for x, t in clean_exit.items() if now - t > 10.0]
                if early:
                    raise _NodeFailed(self.nodes[early[0]])
            else:
                others = [n for n in self.nodes.values() if n.name not in (PLANT, RECORDER)]
                if all(n.poll() is not None for n in others):
                    break
                if now - plant_done_at > 15.0:
                    late = [n.name for n in others if n.poll() is None]
                    self.log(f"mgncs run: {', '.join(late)} still running 15 s after the plant finished: stopping")
                    self._stop(late)
                    break
            time.sleep(0.05)
        # The recorder drains and writes its footer on SIGINT.
        if RECORDER in self.nodes:
            self._stop([RECORDER], grace_s=30.0)
            rec = self.nodes[RECORDER]
            if rec.rc not in (0, None):
                self.log(f"mgncs run: the recorder {describe_exit(rec.rc)} (see {rec.log_path})")

    def _plant_status(self) -> tuple[str, str, int]:
        try:
            plant = json.loads((self.out / "nodes" / "plant.json").read_text())
        except (OSError, json.JSONDecodeError):
            return "failed", "the plant wrote no summary (nodes/plant.json)", 1
        st = plant.get("status", "")
        if st == "completed":
            return "completed", "", 0
        if st == "diverged":
            return "diverged", f"plant diverged: {plant.get('diverged', {}).get('message', '')}", 0
        return "failed", f"plant: {st}", 1

    def _summarise(self, outcome: RunOutcome) -> dict:
        from ..run_outputs import plot_run, write_json, write_samples, write_timeseries
        from ..verdict import run_metrics
        from .results import load_run_result, ros_metrics

        res = load_run_result(self.out)
        metrics = run_metrics(res)
        metrics["ros"] = ros_metrics(self.out)
        metrics["ros"].update({"status": outcome.status, "message": outcome.message, "domain_id": self.domain_id,
                               "launcher_wall_s": outcome.wall_s,
                               "nodes": {n: describe_exit(v["exit_status"]) for n, v in outcome.nodes.items()},
                               "recording": str(self.out / "run.mcap") if (self.out / "run.mcap").exists() else None})
        write_json(self.out / "summary.json", metrics)
        gens = [n[2:] for n in res.output_names if n.startswith("p_")]
        write_timeseries(self.out / "timeseries.csv", res.t_s, res.outputs, res.inputs, res.output_names,
                         res.input_names)
        write_samples(self.out / "samples.csv", res.samples, gens)
        if self.plots and len(res.t_s):
            plot_run(self.out, res.t_s, res.outputs, res.output_names, res.plant_events,
                     f"{self.sc.name} (ROS {self.clock}): {metrics['verdict']}", gens)
        r = metrics["ros"]
        d = metrics["verdict_detail"]
        partial = "" if outcome.status in ("completed", "diverged") else f" -- PARTIAL run ({outcome.status})"
        self.log(f"  verdict: {metrics['verdict']} ({d['reason']}){partial}")
        rtf = r.get("realtime_factor")
        launcher = f", launcher {outcome.wall_s:.1f} s" if outcome.wall_s > 0 else ""
        self.log(f"  {metrics['simulated_s']:.1f} s simulated, plant {res.wall_s:.1f} s wall"
                 f"{f' ({rtf:.1f}x real time)' if rtf else ''}{launcher}")
        tau = r.get("achieved_tau_s", {})
        if tau.get("count"):
            ex = r["excess_delay_s"]
            self.log(f"  achieved tau: mean {tau['mean'] * 1e3:.1f} ms, p99 {tau['p99'] * 1e3:.1f} ms over "
                     f"{tau['count']} setpoints; achieved - configured: p50 {ex['p50'] * 1e3:.3f} ms, "
                     f"p99 {ex['p99'] * 1e3:.3f} ms, max {ex['max'] * 1e3:.3f} ms")
        if r.get("clock") == "realtime":
            self.log(f"  scheduling: {describe_scheduling(r.get('scheduling', {}))}")
        lo = r["losses"]
        self.log(f"  losses: up {lo['up']}, down {lo['down']} {lo['by_reason']}")
        self.log(f"  wrote {self.out / 'summary.json'}" + (", run.mcap" if r["recording"] else " (no recording)"))
        return metrics


def describe_scheduling(by_node: dict) -> str:
    """'SCHED_FIFO 10: cyber_link, ...; SCHED_OTHER: plant, ...' (and why a node was refused)."""
    groups: dict[str, list[str]] = {}
    refused = []
    for name, sch in sorted(by_node.items()):
        pol = sch.get("policy", "?") + (f" {sch['priority']}" if "priority" in sch else "")
        groups.setdefault(pol, []).append(name)
        if sch.get("refused"):
            refused.append(sch["refused"])
    text = "; ".join(f"{pol}: {', '.join(names)}" for pol, names in groups.items()) or "unknown"
    return text + (f" (refused: {refused[0]})" if refused else "")


class _NodeFailed(Exception):
    def __init__(self, node: NodeProc):
        super().__init__(node.name)
        self.node = node


def run_graph(scenario: Scenario, out_dir: Path, **kw) -> RunOutcome:
    return GraphRun(scenario, out_dir, **kw).run()
