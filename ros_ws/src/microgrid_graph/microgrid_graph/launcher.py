"""``mgncs run``: the whole ROS graph of a scenario, every node its own OS process.

There is no ros2 launch on PyPI; this is the project's launcher. It resolves the scenario into
run_config.json (read by every node), gives the graph its own ROS_DOMAIN_ID (locked host-wide, see
``microgrid_graph.domain``) with discovery on localhost and ROS logs inside the run directory, starts the
recorder (if ``microgrid_graph.nodes.recorder`` exists), the participants and the plant, watches them,
and stops all cleanly when the run ends, on Ctrl-C, or when a node fails (naming it and its exit
status). Then it writes summary.json and the plots.

Realtime runs can respawn the MGC (``--respawn mgc[:DELAY_S]``, as launch_ros's respawn/respawn_delay):
its death is then not a failure: the launcher logs it, restarts it with the same command line after
DELAY_S wall seconds (environment RESPAWN_ENV set to the restart count) and records the gap (wall and
simulation times of the death and the restart, exit status) in run.json and the summary.

Run directory::

    run_config.json   resolved scenario, clock and parameters (what every node reads)
    scenario.json     the scenario as given (raw)
    contract.json     the participant contract's values (what an external participant reads, --external)
    run.json          domain id, command lines, pids, exit statuses, outcome
    run.mcap          the recording (recorder node), if the recorder is available
    plant_trajectory.npz, nodes/<node>.json   what the nodes saved
    summary.json, pcc.png, powers.png, timeseries.csv, samples.csv
    logs/<node>.log, ros_log/
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import domain as domains
from .auth import KeyFileError, create_key_file, load_key_file
from .containers import DEFAULT_SUBNET as CONTAINER_SUBNET
from .containers import ContainerHosts, sources_root
from .containers import remove_stale as remove_stale_containers
from .contract import CONTRACT_FILE, CONTRACT_VERSION, build_contract, write_contract
from .hosts import HostsError, NetnsHosts, load_hosts_file, per_node, remove_stale
from .names import LINK, MGC, PCC_REPORTER, PLANT, lc_name, recorded_topics
from .run_config import AuthSpec, ClockSpec, RunConfig, Timeouts
from .scheduling import RT_PRIORITY_ENV

NODE_MODULES = {
    PLANT: "microgrid_graph.nodes.plant",
    MGC: "microgrid_graph.nodes.mgc",
    LINK: "microgrid_graph.nodes.cyber_link",
    PCC_REPORTER: "microgrid_graph.nodes.pcc_reporter",
    "lc": "microgrid_graph.nodes.lc",
}
RECORDER_MODULE = "microgrid_graph.nodes.recorder"
NETWORKED_PLANT_MODULE = "microgrid_graph.nodes.networked_plant"  # microgrids > 1 (microgrid_graph.areas)
RECORDER = "recorder"
# --foxglove: the live view (Foxglove WebSocket), not a participant; stopped with the recorder
LIVE_VIEW_MODULE = "microgrid_graph.nodes.live_view"
LIVE_VIEW = "live_view"
CLOCK_MODES = ("lockstep", "realtime")
# Realtime: SCHED_FIFO priority asked for the reporters, the cyber link and the MGC (0: normal scheduling).
DEFAULT_RT_PRIORITY = 10
KEY_FILE = "run.key"
# Files that mark a directory as a run directory (so that replacing it never moves a user's other data).
RUN_MARKERS = ("run.json", "run_config.json", "run.mcap", "summary.json", "plant_trajectory.npz")
# Exit statuses of `mgncs run` (also in run.json): 0 completed, 1 a node failed, 2 bad input,
# 4 the plant diverged (a valid result, but not a completed run), 130 interrupted.
EXIT_FAILED, EXIT_DIVERGED, EXIT_INTERRUPTED = 1, 4, 130
# Respawn: the nodes that may be restarted mid-run (realtime), the variable a restarted node finds set
# (its restart count), and the restarts allowed per node (a node that keeps dying is a failure).
RESPAWNABLE = (MGC,)
RESPAWN_ENV = "MGNCS_RESPAWN"
MAX_RESPAWNS = 10
# --external: wall seconds the plant waits for every participant (ours and the external ones) to be READY.
# A person starts the external nodes by hand after reading the launcher's instructions: two minutes.
DEFAULT_JOIN_TIMEOUT_S = 120.0


def parse_external(specs: list[str] | None) -> list[str]:
    """``["mgc", "lc_G1,lc_G2"]`` -> ["mgc", "lc_G1", "lc_G2"] (repeatable or comma-separated)."""
    out: list[str] = []
    for spec in specs or []:
        for name in spec.split(","):
            name = name.strip()
            if name and name not in out:
                out.append(name)
    return out


def parse_respawn(specs: list[str] | None) -> dict[str, float]:
    """``["mgc:20"]`` -> {"mgc": 20.0}: node -> wall seconds before it is restarted (default 0)."""
    out: dict[str, float] = {}
    for spec in specs or []:
        name, _, delay = spec.partition(":")
        try:
            d = float(delay) if delay else 0.0
        except ValueError:
            raise LaunchError(f"--respawn {spec}: the delay must be a number of seconds (NODE[:DELAY_S])") from None
        out[name.strip()] = d
    return out


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(signal.Signals(signum).name)


class LaunchError(RuntimeError):
    pass


def prepare_run_dir(out: Path, overwrite: bool = True, log=print) -> None:
    """Make ``out`` an empty run directory. An existing run directory is moved aside to
    ``<out>.previous`` (replacing an older one) unless ``overwrite`` is False, which refuses; a non-empty
    directory that is not a run directory is never touched."""
    import shutil

    if out.exists() and not out.is_dir():
        raise LaunchError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        marks = [m for m in RUN_MARKERS if (out / m).exists()]
        if not marks:
            raise LaunchError(f"--out {out}: the directory is not empty and holds no run ({', '.join(RUN_MARKERS)}); "
                              "choose an empty or new directory")
        if not overwrite:
            raise LaunchError(f"--out {out}: a run directory already exists ({marks[0]}); remove it, choose another "
                              "--out, or drop --no-overwrite to replace it")
        aside = out.with_name(out.name + ".previous")
        if aside.exists():
            shutil.rmtree(aside)
        out.rename(aside)
        log(f"mgncs run: {out} held a run: moved it to {aside}")
    out.mkdir(parents=True, exist_ok=True)


def clean_dds_shared_memory() -> None:
    """Remove Fast DDS shared-memory segments whose owner has gone (nodes end without DDS teardown, see
    node_base.end_process; killed ones never tear down). Fast DDS's own tool does it: a segment is removed
    only when its lock is not held, so live participants of other graphs are untouched."""
    tool = Path(sys.prefix) / "tools" / "fastdds" / "fastdds.py"  # installed by the Fast DDS wheel
    if not tool.exists():
        return
    try:
        subprocess.run([sys.executable, str(tool), "shm", "clean"], stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, timeout=30, check=False)
    except (OSError, subprocess.TimeoutExpired):
        pass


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
    """Child side of Popen: die with the launcher even if it is SIGKILLed (Linux prctl); and take SIGINT and
    SIGTERM at their defaults, unblocked: the launcher stops its nodes with them, and a launcher started in the
    background of a non-interactive shell (`mgncs run ... &`, nohup) has SIGINT ignored, which its children
    would inherit."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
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
    gaps: list[dict] = field(default_factory=list)  # respawned nodes: when each was down


class GraphRun:
    """One run of the graph. ``base`` is the resolved scenario as a RunConfig (built by the analysis
    package from a scenario file); the launcher sets the clock, the run directory, the timeouts, the
    recorder and the authentication key. ``summarise(run_dir, outcome, log)`` (optional) turns the run
    directory into summary.json and plots once the nodes are done."""

    def __init__(self, base: RunConfig, scenario_raw: dict, out_dir: Path, clock: str = "lockstep",
                 rate: float | None = None, domain_id: int | None = None, isolation: bool = True, record: bool = True,
                 timeouts: dict | None = None, rt_priority: int = DEFAULT_RT_PRIORITY, auth: bool = True,
                 key_file: Path | None = None, overwrite: bool = True, summarise=None, log=print,
                 respawn: dict[str, float] | None = None, hosts: str | None = None,
                 external: list[str] | None = None, join_timeout_s: float = DEFAULT_JOIN_TIMEOUT_S,
                 live_view: tuple[str, int] | None = None, containers: str | None = None):
        if clock not in CLOCK_MODES:
            raise LaunchError(f"--clock must be one of {', '.join(CLOCK_MODES)} (got {clock!r})")
        if rate is not None and not (math.isfinite(rate) and rate > 0):
            raise LaunchError(f"--rate must be a positive number (got {rate})")
        if not 0 <= rt_priority <= 99:
            raise LaunchError(f"--rt-priority must be in 0..99 (got {rt_priority})")
        unknown = sorted(set(timeouts or {}) - set(Timeouts.model_fields))
        if unknown:
            raise LaunchError(f"timeouts.{unknown[0]}: unknown timeout (known: {', '.join(Timeouts.model_fields)})")
        respawn = dict(respawn or {})
        if respawn and clock != "realtime":
            raise LaunchError("--respawn needs --clock realtime: in lockstep a round cannot complete without the "
                              "node, so the run would stall rather than go on without it")
        for n, d in respawn.items():
            if n not in RESPAWNABLE:
                raise LaunchError(f"--respawn {n}: not a node that can be restarted mid-run "
                                  f"(respawnable: {', '.join(RESPAWNABLE)})")
            if not (math.isfinite(d) and d >= 0):
                raise LaunchError(f"--respawn {n}:{d}: the delay must be >= 0 s")
        self.respawn = respawn
        self.external = list(external or [])
        for n in self.external:
            if n not in base.participants:
                raise LaunchError(f"--external {n}: not a participant of this run (participants: "
                                  f"{', '.join(base.participants)}; the plant and the recorder stay ours)")
            if n in respawn:
                raise LaunchError(f"--external {n} and --respawn {n}: the launcher cannot restart a node it did "
                                  "not start")
        if not (math.isfinite(join_timeout_s) and join_timeout_s > 0):
            raise LaunchError(f"--join-timeout-s must be a positive number of seconds (got {join_timeout_s})")
        self.join_timeout_s = float(join_timeout_s)
        if containers is not None and respawn:
            raise LaunchError("--respawn with --containers: not supported (a restarted node would need a new "
                              "container under the same name); respawn nodes run as processes or on --hosts")
        self.containers = containers  # None, or the image to run every host in (one container per host)
        self.live_view = None if live_view is None else self._check_live_view(live_view, hosts or containers)
        self.gaps: list[dict] = []
        self.base, self.scenario_raw = base, scenario_raw
        self.name = base.scenario.name
        # realtime: the pace (default 1); lockstep: a cap on the pace (default none)
        self.clock = clock
        self.rate = float(rate) if clock == "realtime" and rate is not None else 1.0
        self.max_rate = float(rate) if clock == "lockstep" and rate is not None else None
        self.rt_priority = int(rt_priority)
        self.out = Path(out_dir).resolve()
        self.isolation, self.record = isolation, record
        self.auth, self.key_file = auth, None if key_file is None else Path(key_file).resolve()
        if self.key_file is not None:
            try:
                load_key_file(self.key_file)
            except KeyFileError as exc:
                raise LaunchError(f"--key-file: {exc}") from None
        self.overwrite, self.summarise = overwrite, summarise
        self.hosts_arg = hosts  # None: one host; "per-node"; or a hosts file (microgrid_graph.hosts)
        self.placement: NetnsHosts | ContainerHosts | None = None  # where the hosts are (--hosts, --containers)
        self.log = log
        self.timeouts = timeouts or {}
        self.domain_id = domain_id
        self._own_lock = False
        self.nodes: dict[str, NodeProc] = {}
        self.write_errors: list[str] = []
        self.lingering: set[str] = set()  # nodes stopped because they had not exited after the run
        self.t0 = time.monotonic()

    @staticmethod
    def _check_live_view(live_view: tuple[str, int], hosts: str | None) -> tuple[str, int]:
        from .live_channels import LiveViewError, check_free, check_port

        if hosts is not None:
            raise LaunchError("--foxglove with --hosts or --containers: not supported (the live view would listen "
                              "inside a network namespace); run the live view on one host")
        host, port = live_view
        try:
            port = check_port(port)
            check_free(host, port)
        except LiveViewError as exc:
            raise LaunchError(str(exc)) from None
        return host, port

    def config(self) -> RunConfig:
        """The run's configuration (what run_config.json holds)."""
        if not self.auth:
            auth = AuthSpec(enabled=False)
        else:
            auth = AuthSpec(enabled=True, key_file=str(self.key_file) if self.key_file else KEY_FILE)
        timeouts = dict(self.timeouts)
        if self.external:
            timeouts.setdefault("startup_s", self.join_timeout_s)  # the plant waits this long for every READY
        return self.base.model_copy(update={
            "clock": ClockSpec(mode=self.clock, rate=self.rate, max_rate=self.max_rate), "output_dir": str(self.out),
            "timeouts": Timeouts(**timeouts), "recorder": self.record, "auth": auth, "external": self.external})

    def _write_inputs(self) -> RunConfig:
        cfg = self.config()
        if cfg.auth.enabled and self.key_file is None:
            create_key_file(self.out / KEY_FILE)
        cfg.dump(self.out / "run_config.json")
        # every run has its contract (the values an external participant reads), not only --external ones
        write_contract(self.out / CONTRACT_FILE, build_contract(
            cfg, -1 if self.domain_id is None else self.domain_id, self.external, self.isolation))
        (self.out / "scenario.json").write_text(json.dumps(self.scenario_raw, indent=2, default=str))
        return cfg

    # --- set-up -----------------------------------------------------------------------------------
    def _pick_domain(self) -> int:
        note = f"mgncs run {self.name} -> {self.out}"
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

    def _plan(self, cfg: RunConfig) -> list[NodeProc]:
        if cfg.scenario.microgrids > 1:
            return self._plan_networked(cfg)
        logs = self.out / "logs"
        plan = []
        if self.record:
            topics = " ".join(f"{t}:{ty}" for t, ty in recorded_topics(cfg.generators))
            argv = [sys.executable, "-m", RECORDER_MODULE, "--ros-args", "-p", f"output:={self.out / 'run.mcap'}",
                    "-p", f"topics:={topics}"]
            plan.append(NodeProc(RECORDER, argv, logs / f"{RECORDER}.log"))
        if self.live_view is not None:
            host, port = self.live_view
            argv = self._argv(LIVE_VIEW_MODULE, LIVE_VIEW, ["-p", f"host:={host}", "-p", f"port:={port}"])
            plan.append(NodeProc(LIVE_VIEW, argv, logs / f"{LIVE_VIEW}.log"))
        plan.append(NodeProc(LINK, self._argv(NODE_MODULES[LINK], LINK, []), logs / f"{LINK}.log"))
        plan.append(NodeProc(MGC, self._argv(NODE_MODULES[MGC], MGC, []), logs / f"{MGC}.log"))
        plan.append(NodeProc(PCC_REPORTER, self._argv(NODE_MODULES[PCC_REPORTER], PCC_REPORTER, []),
                             logs / f"{PCC_REPORTER}.log"))
        for g in cfg.generators:
            n = lc_name(g)
            plan.append(NodeProc(n, self._argv(NODE_MODULES["lc"], n, ["-p", f"generator:={g}"]), logs / f"{n}.log"))
        plant_extra = ["-p", f"clock:={self.clock}", "-p", f"rate:={float(self.rate)!r}"]
        plan.append(NodeProc(PLANT, self._argv(NODE_MODULES[PLANT], PLANT, plant_extra), logs / f"{PLANT}.log"))
        return [n for n in plan if n.name not in self.external]

    def _plan_networked(self, cfg: RunConfig) -> list[NodeProc]:
        """Networked microgrids (microgrid_graph.areas): the single microgrid's participants once per microgrid,
        each set in its namespace /mgI with its topics remapped there (node names mg1/mgc, mg2/lc_G1, ...: their
        logs and summaries under logs/mgI/, nodes/mgI/), and one plant for the whole networked plant."""
        from .areas import remap_args

        unsupported = [(self.clock != "lockstep", "--clock realtime"), (bool(self.external), "--external"),
                       (bool(self.respawn), "--respawn"), (self.hosts_arg is not None, "--hosts"),
                       (self.containers is not None, "--containers"),
                       (self.live_view is not None, "--foxglove")]
        for bad, what in unsupported:
            if bad:
                raise LaunchError(f"microgrids = {cfg.scenario.microgrids}: {what} is not supported for networked "
                                  "microgrids (lockstep on one host only)")
        logs = self.out / "logs"
        plan = []
        if self.record:
            topics = " ".join(f"{t}:{ty}" for t, ty in recorded_topics(cfg.generators, cfg.scenario.microgrids))
            argv = [sys.executable, "-m", RECORDER_MODULE, "--ros-args", "-p", f"output:={self.out / 'run.mcap'}",
                    "-p", f"topics:={topics}"]
            plan.append(NodeProc(RECORDER, argv, logs / f"{RECORDER}.log"))
        for i in range(cfg.scenario.microgrids):
            ns = f"mg{i + 1}"
            remap = remap_args(i, cfg.generators)
            nodes = [(LINK, NODE_MODULES[LINK], []), (MGC, NODE_MODULES[MGC], []),
                     (PCC_REPORTER, NODE_MODULES[PCC_REPORTER], [])]
            nodes += [(lc_name(g), NODE_MODULES["lc"], ["-p", f"generator:={g}"]) for g in cfg.generators]
            for name, module, extra in nodes:
                plan.append(NodeProc(f"{ns}/{name}", self._argv(module, name, [*extra, *remap]),
                                     logs / ns / f"{name}.log"))
        plant_extra = ["-p", f"clock:={self.clock}", "-p", f"rate:={float(self.rate)!r}"]
        plan.append(NodeProc(PLANT, self._argv(NETWORKED_PLANT_MODULE, PLANT, plant_extra), logs / f"{PLANT}.log"))
        return plan

    def external_instructions(self) -> list[str]:
        """What the user must start for each external participant (printed before the run starts)."""
        if not self.external:
            return []
        contract = self.out / CONTRACT_FILE
        domain = "N" if self.domain_id is None else self.domain_id  # --prepare-only without --domain-id
        env = [f"ROS_DOMAIN_ID={domain}", "RMW_IMPLEMENTATION=rmw_fastrtps_cpp"]
        if self.isolation:
            env.append("ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST")
        key = ("authentication off" if not self.auth else
               f"key file {self.key_file or self.out / KEY_FILE} (keyed BLAKE2s, docs/participant_contract.md)")
        lines = [f"  waiting for external participant(s) {', '.join(self.external)} (contract {CONTRACT_VERSION}); "
                 f"start them within {self.join_timeout_s:g} s:",
                 f"    export {' '.join(env)}"]
        for n in self.external:
            lines.append(f"    YOUR_{n.upper()}_NODE --ros-args -r __node:={n} -p contract:={contract}"
                         f"   # reads {contract.name}; {key}")
        lines.append(f"    (example: {sys.executable} examples/external_mgc/external_mgc.py --ros-args "
                     f"-p contract:={contract})" if MGC in self.external else "")
        return [x for x in lines if x]

    def _place(self, plan: list[NodeProc], env: dict) -> tuple[dict, str]:
        """Put the nodes on their hosts (namespaces or containers); the environment and a description."""
        names = [n.name for n in plan]
        try:
            if self.hosts_arg is None or self.hosts_arg == "per-node":
                hp = per_node(names, CONTAINER_SUBNET) if self.containers is not None else per_node(names)
            else:
                hp = load_hosts_file(self.hosts_arg, names)
            if self.containers is not None:
                remove_stale_containers(self.log)
                self.placement = ContainerHosts(hp, self.containers, self.out).up(sources_root())
            else:
                remove_stale(self.log)
                self.placement = NetnsHosts(hp).up()
        except HostsError as exc:
            raise LaunchError(str(exc)) from None
        hp = self.placement.plan  # containers: a per-node plan may have moved to a free subnet
        env = {**env, **hp.dds_env()}
        for np_ in plan:
            if isinstance(self.placement, ContainerHosts):
                node_env = {**env, **self._rt_env(np_.name)}
                np_.argv = self.placement.wrap(np_.name, np_.argv, node_env, realtime=bool(self._rt_env(np_.name)))
            else:
                np_.argv = self.placement.wrap(np_.name, np_.argv)
        where = f"containers of {self.containers}" if self.containers is not None else "network hosts"
        return env, f"{len(hp.hosts)} {where} ({hp.source}), UDP, unicast discovery"

    def _rt_env(self, name: str) -> dict[str, str]:
        """Realtime: SCHED_FIFO for the report path (every participant but the plant; see protocol)."""
        if self.clock == "realtime" and self.rt_priority > 0 and name not in (PLANT, RECORDER, LIVE_VIEW):
            return {RT_PRIORITY_ENV: str(self.rt_priority)}
        return {}

    def _start(self, np_: NodeProc, env: dict, append: bool = False) -> None:
        np_.log_path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(np_.log_path, "ab" if append else "wb")
        try:
            env = {**env, **self._rt_env(np_.name)}
            np_.proc = subprocess.Popen(np_.argv, env=env, stdin=subprocess.DEVNULL, stdout=fh,
                                        stderr=subprocess.STDOUT, preexec_fn=_pdeathsig, cwd=str(self.out))
        finally:
            fh.close()
        np_.started_wall = time.time()
        self.nodes[np_.name] = np_
        if isinstance(self.placement, ContainerHosts):
            try:
                self.placement.started(np_.name, np_.proc)
            except HostsError as exc:
                raise LaunchError(str(exc)) from None
        self.log(f"  started {np_.name:<13} pid {np_.pid}")

    def _write_run_json(self, outcome: RunOutcome | None = None) -> None:
        data = {
            "scenario": self.name, "clock": self.clock, "rate": self.rate, "max_rate": self.max_rate,
            "domain_id": self.domain_id,
            "isolation": self.isolation, "authentication": self.auth, "out_dir": str(self.out),
            "hosts": None if self.placement is None else self.placement.describe(),
            "launcher_pid": os.getpid(), "contract": CONTRACT_VERSION, "external": self.external,
            "started_unix_s": time.time() - (time.monotonic() - self.t0),
            "nodes": {n.name: {"pid": n.pid, "argv": n.argv, "log": str(n.log_path), "exit_status": n.rc,
                               "exit": describe_exit(n.rc) if n.proc else "not started"}
                      for n in self.nodes.values()},
        }
        if self.respawn:
            data["respawn"] = {"delay_s": self.respawn, "gaps": self.gaps}
        if outcome is not None:
            data.update({"status": outcome.status, "exit_code": outcome.exit_code, "message": outcome.message,
                         "wall_s": outcome.wall_s})
        tmp = self.out / "run.json.tmp"
        try:
            tmp.write_text(json.dumps(data, indent=2))
            tmp.replace(self.out / "run.json")
        except OSError as exc:  # a full disk: the previous run.json stays valid, the run is reported failed
            tmp.unlink(missing_ok=True)
            self.write_errors.append(f"cannot write {self.out / 'run.json'}: {exc.strerror or exc}")
            self.log(f"mgncs run: {self.write_errors[-1]}")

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
                    if sig != signal.SIGINT:
                        n.proc.send_signal(signal.SIGUSR1)  # its stacks to its log (node_base.main_wrapper)
                        time.sleep(0.2)
                    n.proc.send_signal(sig)
                except ProcessLookupError:
                    pass
            t_end = time.monotonic() + wait
            while time.monotonic() < t_end and any(n.poll() is None for n in alive):
                time.sleep(0.05)

    # --- without starting anything (containers) ----------------------------------------------------
    def prepare(self) -> list[NodeProc]:
        """Write run_config.json and scenario.json, return the node command lines (for nodes started
        elsewhere, e.g. on the machines of a hosts file)."""
        prepare_run_dir(self.out, self.overwrite, self.log)
        return self._plan(self._write_inputs())

    def summarise_existing(self) -> RunOutcome:
        """summary.json and plots of a run whose nodes ran elsewhere (their files are in the run dir)."""
        self.domain_id = self.domain_id if self.domain_id is not None else -1
        status, message, code = self._plant_status()
        outcome = RunOutcome(status, code, self.out, self.domain_id, message or "nodes started outside the launcher")
        if self.summarise is not None:
            outcome.summary = self.summarise(self.out, outcome, self.log)
        return outcome

    # --- run --------------------------------------------------------------------------------------
    def run(self) -> RunOutcome:
        prepare_run_dir(self.out, self.overwrite, self.log)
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
        cfg = self._write_inputs()
        env = self._env()
        plan = self._plan(cfg)
        iso = "localhost discovery" if self.isolation else "no isolation"
        if self.hosts_arg is not None or self.containers is not None:
            env, iso = self._place(plan, env)
        auth = "authenticated" if cfg.auth.enabled else "AUTHENTICATION OFF"
        pace = f" x{self.rate:g}" if self.clock == "realtime" else \
            f" (at most x{self.max_rate:g})" if self.max_rate is not None else ""
        self.log(f"mgncs run {self.name}: {cfg.scenario.duration_s:g} s, {self.clock}{pace}, "
                 f"ROS_DOMAIN_ID={self.domain_id} ({iso}), {auth}, out {self.out}")
        for line in self.external_instructions():
            self.log(line)
        status, message, code = "completed", "", 0
        try:
            for np_ in plan:
                if np_.name == PLANT:
                    continue
                self._start(np_, env)
                if np_.name == RECORDER:
                    self._wait_recorder_ready(np_)
            self._start(next(p for p in plan if p.name == PLANT), env)
            self._write_run_json()
            self._watch(env)
            status, message, code = self._plant_status()
            failed = self._failed_nodes()
            if failed and code in (0, EXIT_DIVERGED):
                status, code = "failed", EXIT_FAILED
                message = "; ".join(filter(None, [message, *failed]))
        except _NodeFailed as exc:
            n = exc.node
            status, code = "failed", EXIT_FAILED
            message = f"node {n.name} (pid {n.pid}) {describe_exit(n.rc)}"
            if n.name == PLANT:
                message += self._plant_reason()
            self.log(f"mgncs run: {message}; stopping the others")
            self._stop([x for x in self.nodes if x != n.name])
        except KeyboardInterrupt:
            status, code, message = "interrupted", EXIT_INTERRUPTED, "interrupted (Ctrl-C or SIGTERM)"
            self.log("mgncs run: interrupted; stopping every node")
            self._stop(list(self.nodes))
        finally:
            self._stop(list(self.nodes))
            if self.placement is not None:
                from .impair import stop_keepers

                stop_keepers(self.out, self.log)  # `mgncs impair`: revert and log before the hosts go
                self.placement.down()
            clean_dds_shared_memory()
        for n in self.nodes.values():
            how = describe_exit(n.rc)
            self.log(f"  {n.name:<13} {'stopped' if n.stopped_by_us else 'exited'} ({how})")
        self._gap_sim_times()
        outcome = RunOutcome(status, code, self.out, self.domain_id, message,
                             {n.name: {"pid": n.pid, "exit_status": n.rc} for n in self.nodes.values()},
                             wall_s=time.monotonic() - self.t0, gaps=self.gaps)
        if (self.out / "plant_trajectory.npz").exists() and self.summarise is not None:
            try:
                outcome.summary = self.summarise(self.out, outcome, self.log)
            except Exception as exc:  # noqa: BLE001 - report, do not hide the run's own status
                self.log(f"mgncs run: could not summarise the run: {type(exc).__name__}: {exc}")
                if code == 0:
                    outcome.status, outcome.exit_code, outcome.message = "failed", EXIT_FAILED, f"summary failed: {exc}"
        self._write_run_json(outcome)
        if self.write_errors and outcome.exit_code == 0:
            outcome.status, outcome.exit_code, outcome.message = "failed", EXIT_FAILED, self.write_errors[0]
        if outcome.exit_code:
            self.log(f"mgncs run: {outcome.status.upper()}: {outcome.message}")
        return outcome

    def _failed_nodes(self) -> list[str]:
        """Nodes that ended badly although the plant finished (the recorder included). A node that had
        finished its run (its end-of-run summary written after the plant's END) but did not exit, and
        had to be killed, is not a failure of the run: it is reported as a warning."""
        down = {g["pid"] for g in self.gaps}  # respawnable nodes that died (the run ended before their restart)
        failed = []
        for n in self.nodes.values():
            if n.rc in (0, None) or n.name == PLANT or n.pid in down:
                continue
            if n.name in self.lingering and self._finished_its_run(n.name):
                self.log(f"mgncs run: warning: {n.name} had finished its run (nodes/{n.name}.json written) but did "
                         f"not exit; it was stopped ({describe_exit(n.rc)}; its stacks are in its log)")
                continue
            failed.append(f"node {n.name} {describe_exit(n.rc)}")
        return failed

    def _finished_its_run(self, name: str) -> bool:
        try:
            return bool(json.loads((self.out / "nodes" / f"{name}.json").read_text()).get("end_status"))
        except (OSError, ValueError):
            return False

    def _watch(self, env: dict | None = None) -> None:
        """Until the plant has finished and the participants have exited; raises _NodeFailed."""
        plant_done_at = None
        clean_exit: dict[str, float] = {}  # participants that exited 0 (normally after the plant's END)
        restart_at: dict[str, float] = {}  # respawnable nodes that died: monotonic time of their restart
        while True:
            now = time.monotonic()
            for name, t_restart in list(restart_at.items()):
                if plant_done_at is not None:
                    del restart_at[name]
                    self.gaps[self._open_gap(name)]["note"] = "not restarted: the run ended"
                elif now >= t_restart:
                    del restart_at[name]
                    self._respawn(name, env or self._env())
            for n in list(self.nodes.values()):
                rc = n.poll()
                if rc is None or n.name in restart_at:
                    continue
                # a clean exit is the node's answer to the plant's END: not a death
                if rc != 0 and plant_done_at is None and n.name in self.respawn and self._gap_open(n.name) is None:
                    count = sum(1 for g in self.gaps if g["node"] == n.name)
                    if count < MAX_RESPAWNS:
                        self.gaps.append({"node": n.name, "pid": n.pid, "exit_status": rc, "exit": describe_exit(rc),
                                          "down_wall_unix_s": time.time(), "restarted_wall_unix_s": None,
                                          "restart": count + 1})
                        restart_at[n.name] = now + self.respawn[n.name]
                        self.log(f"mgncs run: node {n.name} (pid {n.pid}) {describe_exit(rc)}; respawn "
                                 f"{count + 1} in {self.respawn[n.name]:g} s")
                        self._write_run_json()
                        continue
                    self.log(f"mgncs run: node {n.name} died {count + 1} times: not restarting it again")
                if rc != 0:
                    if plant_done_at is not None:
                        continue  # reported by _failed_nodes once everything has stopped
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
                others = [n for n in self.nodes.values() if n.name not in (PLANT, RECORDER, LIVE_VIEW)]
                if all(n.poll() is not None for n in others):
                    break
                if now - plant_done_at > 15.0:
                    late = [n.name for n in others if n.poll() is None]
                    self.log(f"mgncs run: {', '.join(late)} still running 15 s after the plant finished: stopping")
                    self.lingering.update(late)
                    self._stop(late)
                    break
            time.sleep(0.05)
        # The recorder drains and writes its footer on SIGINT.
        if RECORDER in self.nodes:
            self._stop([RECORDER], grace_s=30.0)
            rec = self.nodes[RECORDER]
            if rec.rc not in (0, None):
                self.log(f"mgncs run: the recorder {describe_exit(rec.rc)} (see {rec.log_path})")

    def _gap_open(self, name: str) -> dict | None:
        """The gap of a node that died and is not restarted yet."""
        for g in reversed(self.gaps):
            if g["node"] == name:
                return g if g["restarted_wall_unix_s"] is None and "note" not in g else None
        return None

    def _open_gap(self, name: str) -> int:
        return max(i for i, g in enumerate(self.gaps) if g["node"] == name)

    def _respawn(self, name: str, env: dict) -> None:
        old = self.nodes[name]
        gap = self.gaps[self._open_gap(name)]
        np_ = NodeProc(name, old.argv, old.log_path)
        with open(old.log_path, "ab") as fh:
            fh.write(f"\n--- mgncs run: {name} {gap['exit']}; restart {gap['restart']} ---\n".encode())
        self._start(np_, {**env, RESPAWN_ENV: str(gap["restart"])}, append=True)
        gap.update({"restarted_wall_unix_s": np_.started_wall, "new_pid": np_.pid,
                    "down_wall_s": np_.started_wall - gap["down_wall_unix_s"]})
        self._write_run_json()

    def _gap_sim_times(self) -> None:
        """The simulation times of the gaps (realtime: sim = (wall - epoch) * rate, the plant's epoch)."""
        if not self.gaps:
            return
        try:
            epoch = float(json.loads((self.out / "nodes" / "plant.json").read_text())["wall_epoch_s"])
        except (OSError, ValueError, KeyError, TypeError):
            return
        if not math.isfinite(epoch):
            return
        for g in self.gaps:
            for key in ("down", "restarted"):
                w = g.get(f"{key}_wall_unix_s")
                g[f"{key}_sim_s"] = None if w is None else (w - epoch) * self.rate

    def _plant_reason(self) -> str:
        """Why the plant stopped (its status, or the last line of its log), naming the external
        participants that did not join or stopped answering."""
        reason = ""
        try:
            st = json.loads((self.out / "nodes" / "plant.json").read_text()).get("status", "")
            reason = st if st.startswith("aborted") else ""
        except (OSError, ValueError, AttributeError):
            pass
        if not reason:
            try:
                lines = [x for x in self.nodes[PLANT].log_path.read_text(errors="replace").splitlines() if x.strip()]
                reason = next((x for x in reversed(lines) if "plant:" in x), lines[-1] if lines else "")
            except OSError:
                pass
        ext = [x for x in self.external if x in reason]
        if ext and "not ready" in reason:
            reason = f"external participant(s) {', '.join(ext)} did not join: {reason}"
        elif ext and "stalled" in reason:
            m = re.search(r"step (\d+) stalled for (\S+) s", reason)
            at = f" at step {m.group(1)} (no DONE within the round timeout, {m.group(2)} s)" if m else ""
            reason = f"external participant(s) {', '.join(ext)} stopped answering{at}; {reason}"
        return f": {reason.strip()}" if reason else ""

    def _plant_status(self) -> tuple[str, str, int]:
        try:
            plant = json.loads((self.out / "nodes" / "plant.json").read_text())
        except (OSError, json.JSONDecodeError):
            return "failed", "the plant wrote no summary (nodes/plant.json)", EXIT_FAILED
        st = plant.get("status", "")
        if st == "completed":
            return "completed", "", 0
        if st == "diverged":
            return "diverged", f"plant diverged: {(plant.get('diverged') or {}).get('message', '')}", EXIT_DIVERGED
        return "failed", f"plant: {st}", EXIT_FAILED


class _NodeFailed(Exception):
    def __init__(self, node: NodeProc):
        super().__init__(node.name)
        self.node = node
