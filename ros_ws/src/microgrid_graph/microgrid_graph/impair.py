"""Network-layer impairments of a run across hosts (``mgncs impair``): the real kind of DoS-like latency.

On the interface of one host of a ``mgncs run --hosts`` run (microgrid_graph.hosts), with what this
kernel has (no netem, fq_codel or cake):

* ``--rate``: a tbf rate limit on both directions of the host's link: the egress of ``eth0`` in the
  host's namespace (what the host sends) and the egress of its bridge port ``v<i>`` in the bridge's
  namespace (what it receives). The queue holds ``--queue`` seconds of traffic at that rate; beyond
  it packets are dropped at the tail, as in a router's buffer.
* ``--loss P``: random drops with nftables ``numgen random`` in the host's namespace, on eth0, both
  directions (each direction independently with probability P).
* ``--partition``: nftables drops everything on the host's eth0 (both directions).
* ``--flood MBIT``: two bounded UDP senders, one from the host to another host of the run and one
  from that host to this one, each at MBIT Mbit/s: through a rate-limited link they fill its queue,
  so that every packet of the graph waits the whole queue (seconds at 256 kbit/s), as under a DoS.
  Their datagrams go to the discard port of an address of the run's own hosts, from inside those
  namespaces, which have no route anywhere else; a sender refuses to run in the machine's own
  network namespace, is capped in rate (FLOOD_MAX_MBIT) and in time (``--for``, at most
  FLOOD_MAX_S), and stops by itself when the launcher has gone.

Each ``mgncs impair`` call starts a keeper (``python -m microgrid_graph.impair keep``) inside the
run's bridge namespace. It joins the run's DDS domain from the bridge's own address (on no host's
link, so no impairment delays it), applies the impairment (at ``--at`` simulation
seconds, read from /clock, or at once), logs start and stop on /run/events (kind ``impairment``,
simulation times) and in ``impairments.jsonl`` of the run directory (what, host, parameters, wall and
simulation times, the qdiscs' counters), and reverts it after ``--for`` wall seconds, on SIGTERM
(the launcher stops every keeper before it removes the namespaces: ``stop_keepers``), or when the
launcher has died. Being inside the run's namespaces, a keeper and its floods are also killed with
them by ``hosts.remove_stale`` after a crash, and qdiscs and rules vanish with their namespace.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

LOG_NAME = "impairments.jsonl"
EVENT_KIND = "impairment"
DEFAULT_QUEUE_S = 2.0
FLOOD_MAX_MBIT = 100.0         # a Python sender cannot do much more; the bound is what matters
FLOOD_MAX_S = 600.0            # a flood without --for stops after this anyway
FLOOD_PORT = 9                 # discard
FLOOD_PAYLOAD_BYTES = 1200     # below every MTU here: no fragments
NFT_TABLE = "mgncs_impair_{id}"
_RATE = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:e[+-]?[0-9]+)?)\s*(bit|kbit|mbit|gbit|bps|kbps|mbps|gbps)?\s*$", re.I)
_UNIT_BITS = {"bit": 1.0, "kbit": 1e3, "mbit": 1e6, "gbit": 1e9, "bps": 8.0, "kbps": 8e3, "mbps": 8e6, "gbps": 8e9}


class ImpairError(ValueError):
    pass


def parse_rate(text: str) -> float:
    """'256kbit' -> 256000.0 bit/s (tc's units: bit, kbit, mbit, gbit; bps, kbps, ... are bytes/s)."""
    m = _RATE.match(str(text))
    if not m:
        raise ImpairError(f"--rate {text}: not a rate (a number with bit, kbit, mbit or gbit, e.g. 256kbit)")
    bps = float(m.group(1)) * _UNIT_BITS[(m.group(2) or "bit").lower()]
    if not (math.isfinite(bps) and 8e3 <= bps <= 10e9):
        raise ImpairError(f"--rate {text}: must be between 8kbit and 10gbit")
    return bps


@dataclass
class Spec:
    """One impairment of one host (what a keeper applies and reverts)."""

    id: int
    host: str
    rate_bps: float | None = None
    loss: float | None = None
    flood_mbit: float | None = None
    partition: bool = False
    for_s: float | None = None
    at_s: float | None = None
    queue_s: float = DEFAULT_QUEUE_S
    # where (from run.json)
    run_dir: str = ""
    launcher_pid: int = 0
    domain_id: int = 0
    ns: str = ""
    bridge_ns: str = ""
    bridge_port: str = ""
    address: str = ""
    partner_host: str = ""
    partner_ns: str = ""
    partner_address: str = ""
    subnet: str = ""
    peers: str = ""
    recorded: bool = True         # a recorder reads /run/events (the keeper waits for it before it starts)

    def what(self) -> str:
        parts = []
        if self.rate_bps is not None:
            parts.append(f"rate {_fmt_rate(self.rate_bps)} (tbf, queue {self.queue_s:g} s)")
        if self.loss is not None:
            parts.append(f"loss {self.loss:g}")
        if self.flood_mbit is not None:
            parts.append(f"flood {self.flood_mbit:g} Mbit/s each way with {self.partner_host}")
        if self.partition:
            parts.append("partition")
        return ", ".join(parts)

    def params(self) -> dict:
        return {k: v for k, v in (("rate_bps", self.rate_bps), ("loss", self.loss), ("flood_mbit", self.flood_mbit),
                                  ("partition", self.partition or None), ("queue_s", self.queue_s
                                                                           if self.rate_bps else None),
                                  ("for_s", self.for_s), ("at_s", self.at_s)) if v is not None}


def _fmt_rate(bps: float) -> str:
    for unit, f in (("gbit", 1e9), ("mbit", 1e6), ("kbit", 1e3)):
        if bps >= f:
            return f"{bps / f:g}{unit}"
    return f"{bps:g}bit"


# --- the run ------------------------------------------------------------------------------------------------
def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def build_spec(run_dir: str | Path, host: str, rate: str | None = None, loss: float | None = None,
               flood_mbit: float | None = None, partition: bool = False, for_s: float | None = None,
               at_s: float | None = None, queue_s: float = DEFAULT_QUEUE_S) -> Spec:
    """Check the options against the running run; raises ImpairError naming the option and the value."""
    rate_bps = None if rate is None else parse_rate(rate)
    if loss is not None and not (math.isfinite(loss) and 0.0 <= loss <= 1.0):
        raise ImpairError(f"--loss {loss:g}: must be a probability in [0, 1]")
    if flood_mbit is not None and not (math.isfinite(flood_mbit) and 0.0 < flood_mbit <= FLOOD_MAX_MBIT):
        raise ImpairError(f"--flood {flood_mbit:g}: must be in (0, {FLOOD_MAX_MBIT:g}] Mbit/s")
    if for_s is not None and not (math.isfinite(for_s) and for_s > 0):
        raise ImpairError(f"--for {for_s:g}: must be a positive number of seconds")
    if at_s is not None and not (math.isfinite(at_s) and at_s >= 0):
        raise ImpairError(f"--at {at_s:g}: must be a simulation time >= 0 s")
    if not (math.isfinite(queue_s) and 0.001 <= queue_s <= 60.0):
        raise ImpairError(f"--queue {queue_s:g}: must be in [0.001, 60] s")
    if rate_bps is None and loss is None and flood_mbit is None and not partition:
        raise ImpairError("nothing to do: give --rate, --loss, --flood or --partition")
    run = Path(run_dir)
    try:
        info = json.loads((run / "run.json").read_text())
    except OSError:
        raise ImpairError(f"--run {run_dir}: no such run (no run.json there)") from None
    except ValueError as exc:
        raise ImpairError(f"--run {run_dir}: run.json is not valid JSON ({exc})") from None
    if "exit_code" in info or not _alive(int(info.get("launcher_pid", 0) or 0)):
        raise ImpairError(f"--run {run_dir}: the run is not running (its launcher, pid {info.get('launcher_pid')}, "
                          "has finished)")
    hosts = info.get("hosts")
    if not hosts:
        raise ImpairError(f"--run {run_dir}: the run is on one host: impairments need `mgncs run --hosts ...`")
    if host not in hosts["hosts"]:
        raise ImpairError(f"--host {host}: unknown host (hosts of this run: {', '.join(sorted(hosts['hosts']))})")
    if flood_mbit is not None and len(hosts["hosts"]) < 2:
        raise ImpairError(f"--flood {flood_mbit:g}: needs a second host to flood with; this run has one")
    others = sorted((h for h in hosts["hosts"] if h != host), key=lambda h: ipaddress.ip_address(hosts["hosts"][h]))
    partner = others[0] if others else ""
    ns = hosts["namespaces"]
    bridge_ns, ports = hosts.get("bridge_namespace"), hosts.get("bridge_ports") or {}
    if not bridge_ns or host not in ports:
        raise ImpairError(f"--host {host}: the bridge side of its link is not known on this machine (a run in "
                          "containers on an engine of another machine or network namespace)")
    from .hosts import HostPlan

    plan = HostPlan(dict(hosts["hosts"]), dict(hosts["nodes"]), hosts["subnet"], hosts["source"])
    return Spec(id=0, host=host, rate_bps=rate_bps, loss=loss, flood_mbit=flood_mbit, partition=partition, for_s=for_s,
                at_s=at_s, queue_s=queue_s, run_dir=str(run.resolve()), launcher_pid=int(info["launcher_pid"]),
                domain_id=int(info["domain_id"]), ns=ns[host], bridge_ns=bridge_ns,
                bridge_port=ports[host], address=hosts["hosts"][host], partner_host=partner,
                partner_ns=ns.get(partner, ""), partner_address=hosts["hosts"].get(partner, ""),
                subnet=hosts["subnet"], peers=plan.peers, recorded="recorder" in info.get("nodes", {}))


def _claim_id(run: Path) -> int:
    """The next impairment number of the run (an exclusively created file, so two calls never share one)."""
    d = run / "impair"
    d.mkdir(exist_ok=True)
    for i in range(1, 10000):
        try:
            os.close(os.open(d / f"{i}.json", os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
            return i
        except FileExistsError:
            continue
    raise ImpairError(f"--run {run}: too many impairments")


def _tc(ns: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", "netns", "exec", ns, "tc", *args], capture_output=True, text=True, check=check,
                          timeout=30)


def _nft(ns: str, *args: str, stdin: str | None = None, check: bool = False) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", "netns", "exec", ns, "nft", *args], input=stdin, capture_output=True, text=True,
                          check=check, timeout=30)


def _has_tbf(ns: str, dev: str) -> bool:
    out = _tc(ns, "-j", "qdisc", "show", "dev", dev, check=False).stdout
    try:
        return any(q.get("kind") == "tbf" and q.get("root") for q in json.loads(out or "[]"))
    except ValueError:
        return False


def start(spec: Spec, log=print, ready_timeout_s: float = 30.0) -> tuple[Spec, str]:
    """Start the keeper of ``spec`` in the host's namespace; return once it has applied the impairment
    (or, with ``at_s``, scheduled it). Returns the spec (with its id) and the keeper's first report."""
    import shutil

    for tool in ("ip", "tc", "nft"):
        if shutil.which(tool) is None:
            raise ImpairError(f"mgncs impair: `{tool}` is not installed (scripts/setup.sh installs it)")
    if spec.rate_bps is not None and (_has_tbf(spec.ns, "eth0") or _has_tbf(spec.bridge_ns, spec.bridge_port)):
        raise ImpairError(f"--rate {_fmt_rate(spec.rate_bps)}: host {spec.host} already has a rate limit "
                          "(an earlier `mgncs impair` that has not ended)")
    run = Path(spec.run_dir)
    spec.id = _claim_id(run)
    (run / "impair" / f"{spec.id}.json").write_text(json.dumps(asdict(spec), indent=2))
    logs = run / "logs"
    logs.mkdir(exist_ok=True)
    log_path = logs / f"impair-{spec.id}.log"
    from .hosts import HostPlan

    env = dict(os.environ)
    env.update(HostPlan({"x": "127.0.0.1"}, {}).dds_env())
    env.update({"ROS_STATIC_PEERS": spec.peers, "ROS_DOMAIN_ID": str(spec.domain_id),
                "ROS_LOG_DIR": str(run / "ros_log"), "ROS_HOME": str(run / "ros_home"), "PYTHONUNBUFFERED": "1"})
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    # The keeper joins DDS from the bridge's namespace (hosts.observer_address): on no host's link, so
    # that no impairment, its own included, delays its /clock or its events.
    argv = ["ip", "netns", "exec", spec.bridge_ns, sys.executable, "-m", "microgrid_graph.impair", "keep",
            str(run / "impair" / f"{spec.id}.json")]
    with open(log_path, "wb") as fh:
        proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True, cwd=str(run))
    t_end = time.monotonic() + ready_timeout_s
    while time.monotonic() < t_end:
        text = log_path.read_text(errors="replace")
        for line in text.splitlines():
            if line.startswith(("IMPAIR_APPLIED", "IMPAIR_SCHEDULED")):
                return spec, line.split(" ", 1)[1] if " " in line else line
        if proc.poll() is not None:
            tail = "; ".join(text.strip().splitlines()[-3:])
            raise ImpairError(f"mgncs impair: the keeper ended ({proc.returncode}) before applying: {tail}")
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    raise ImpairError(f"mgncs impair: the keeper did not report within {ready_timeout_s:g} s (see {log_path})")


def stop_keepers(run_dir: str | Path, log=print, timeout_s: float = 5.0) -> list[int]:
    """End of a run: ask every keeper still running to revert and log its stop (SIGTERM), wait for them.
    Returns the ids of the keepers that were stopped."""
    d = Path(run_dir) / "impair"
    pids: dict[int, int] = {}
    for f in sorted(d.glob("*.pid")) if d.is_dir() else []:
        try:
            pid = int(f.read_text())
        except (OSError, ValueError):
            continue
        if _alive(pid):
            pids[int(f.stem)] = pid
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and any(_alive(p) for p in pids.values()):
        time.sleep(0.05)
    if pids:
        log(f"mgncs run: reverted {len(pids)} network impairment(s) at the end of the run "
            f"({', '.join(f'#{i}' for i in sorted(pids))})")
    return sorted(pids)


def read_log(run_dir: str | Path) -> list[dict]:
    p = Path(run_dir) / LOG_NAME
    try:
        lines = p.read_text().splitlines()
    except OSError:
        return []
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except ValueError:
            continue
    return out


# --- the keeper (inside the host's namespace) ------------------------------------------------------------
class Keeper:
    def __init__(self, spec: Spec):
        self.spec = spec
        self.applied: list[tuple[str, ...]] = []   # what to undo
        self.floods: list[subprocess.Popen] = []
        self.stop_reason = ""
        self.node = None
        self.sim_s = math.nan
        self.pub = None

    # ROS side: /clock in, /run/events out
    def join(self) -> None:
        import rclpy
        from rclpy.signals import SignalHandlerOptions
        from rosgraph_msgs.msg import Clock

        from microgrid_interfaces.msg import RunEvent

        from .qos import clock_qos, protocol_qos

        rclpy.init(signal_handler_options=SignalHandlerOptions.NO)  # SIGTERM is ours: revert, log, exit
        self.node = rclpy.create_node(f"impair_{self.spec.id}")
        self.pub = self.node.create_publisher(RunEvent, "/run/events", protocol_qos())
        self.node.create_subscription(Clock, "/clock", self._on_clock, clock_qos())
        t_end = time.monotonic() + 15.0
        readers = 1 if self.spec.recorded else 0
        while time.monotonic() < t_end and (self.pub.get_subscription_count() < readers
                                            or not math.isfinite(self.sim_s)):
            rclpy.spin_once(self.node, timeout_sec=0.05)

    def _on_clock(self, msg) -> None:
        self.sim_s = msg.clock.sec + msg.clock.nanosec * 1e-9

    def spin(self, seconds: float) -> None:
        import rclpy

        t_end = time.monotonic() + seconds
        while True:
            rclpy.spin_once(self.node, timeout_sec=max(0.0, min(0.05, t_end - time.monotonic())))
            if time.monotonic() >= t_end:
                return

    def event(self, name: str, detail: str) -> None:
        from microgrid_interfaces.msg import RunEvent

        t = self.sim_s if math.isfinite(self.sim_s) else -1.0
        self.pub.publish(RunEvent(time_s=float(t), source=f"impair_{self.spec.id}", kind=EVENT_KIND, name=name,
                                  detail=detail))

    def record(self, event: str, **extra) -> None:
        s = self.spec
        rec = {"id": s.id, "event": event, "host": s.host, "address": s.address, "what": s.what(),
               "params": s.params(), "wall_unix_s": time.time(),
               "sim_s": self.sim_s if math.isfinite(self.sim_s) else None, **extra}
        with open(Path(s.run_dir) / LOG_NAME, "a") as fh:
            fh.write(json.dumps(rec) + "\n")

    # kernel side
    def apply(self) -> None:
        s = self.spec
        if s.rate_bps is not None:
            rate_Bps = s.rate_bps / 8.0
            burst = max(3000, int(rate_Bps * 0.01))
            args = ["rate", f"{int(s.rate_bps)}bit", "burst", str(burst), "latency", f"{int(s.queue_s * 1000)}ms"]
            _tc(s.ns, "qdisc", "replace", "dev", "eth0", "root", "tbf", *args)
            self.applied.append(("tc", s.ns, "eth0"))
            _tc(s.bridge_ns, "qdisc", "replace", "dev", s.bridge_port, "root", "tbf", *args)
            self.applied.append(("tc", s.bridge_ns, s.bridge_port))
        if s.loss is not None or s.partition:
            table = NFT_TABLE.format(id=s.id)
            if s.partition:
                match = "counter drop"
            else:
                # numgen draws 0..999 per packet: a drop probability to 1e-3
                match = f"numgen random mod 1000 < {int(round(s.loss * 1000))} counter drop"
            ruleset = (f"add table inet {table}\n"
                       f"add chain inet {table} in {{ type filter hook input priority -10; }}\n"
                       f"add chain inet {table} out {{ type filter hook output priority -10; }}\n"
                       f"add rule inet {table} in iifname \"eth0\" {match}\n"
                       f"add rule inet {table} out oifname \"eth0\" {match}\n")
            _nft(s.ns, "-f", "-", stdin=ruleset, check=True)
            self.applied.append(("nft", s.ns, table))
        if s.flood_mbit is not None:
            dur = min(s.for_s or FLOOD_MAX_S, FLOOD_MAX_S)
            for src_ns, dst in ((s.ns, s.partner_address), (s.partner_ns, s.address)):
                argv = ["ip", "netns", "exec", src_ns, sys.executable, "-m", "microgrid_graph.impair", "flood",
                        "--to", dst, "--mbit", f"{s.flood_mbit!r}", "--for", f"{dur!r}", "--subnet", s.subnet,
                        "--launcher", str(s.launcher_pid), "--ns", src_ns]
                self.floods.append(subprocess.Popen(argv, stdin=subprocess.DEVNULL, preexec_fn=_pdeathsig))

    def counters(self) -> dict:
        out = {}
        for item in self.applied:
            if item[0] == "tc":
                q = _tc(item[1], "-s", "-j", "qdisc", "show", "dev", item[2], check=False).stdout
                try:
                    root = next(x for x in json.loads(q or "[]") if x.get("kind") == "tbf")
                    out[f"tbf {item[2]}"] = {k: root.get(k) for k in ("bytes", "packets", "drops", "overlimits")}
                except (ValueError, StopIteration):
                    pass
            else:
                r = _nft(item[1], "-j", "list", "table", "inet", item[2])
                try:
                    rules = [x["rule"] for x in json.loads(r.stdout)["nftables"] if "rule" in x]
                    for rule in rules:
                        c = next(e["counter"] for e in rule["expr"] if "counter" in e)
                        out[f"nft {rule['chain']}"] = {"dropped_packets": c["packets"], "dropped_bytes": c["bytes"]}
                except (ValueError, KeyError, StopIteration):
                    pass
        for i, f in enumerate(self.floods):
            out[f"flood {i}"] = "running" if f.poll() is None else f"exit {f.returncode}"
        return out

    def revert(self) -> list[str]:
        errors = []
        for f in self.floods:
            if f.poll() is None:
                f.terminate()
        for f in self.floods:
            try:
                f.wait(timeout=3)
            except subprocess.TimeoutExpired:
                f.kill()
        for item in reversed(self.applied):
            if item[0] == "tc":
                r = _tc(item[1], "qdisc", "del", "dev", item[2], "root", check=False)
            else:
                r = _nft(item[1], "delete", "table", "inet", item[2])
            if r.returncode != 0 and "Cannot find" not in r.stderr:
                errors.append(f"{' '.join(r.args)}: {r.stderr.strip()}")
        self.applied.clear()
        return errors

    def run(self) -> int:
        s = self.spec
        (Path(s.run_dir) / "impair" / f"{s.id}.pid").write_text(str(os.getpid()))

        def on_term(signum, frame):
            self.stop_reason = self.stop_reason or "end of the run"

        signal.signal(signal.SIGTERM, on_term)
        signal.signal(signal.SIGINT, on_term)
        self.join()
        if s.at_s is not None and not (math.isfinite(self.sim_s) and self.sim_s >= s.at_s):
            print(f"IMPAIR_SCHEDULED #{s.id} at t = {s.at_s:g} s (now t = {self.sim_s:.2f} s)", flush=True)
            self.record("scheduled")
            while not self.stop_reason and not (math.isfinite(self.sim_s) and self.sim_s >= s.at_s):
                self.spin(0.02)
                if not _alive(s.launcher_pid):
                    self.stop_reason = "the launcher has gone"
            if self.stop_reason:
                self.record("cancelled", reason=self.stop_reason)
                return 0
        try:
            self.apply()
        except subprocess.CalledProcessError as exc:
            errs = self.revert()
            msg = f"{' '.join(exc.cmd)}: {(exc.stderr or '').strip()}"
            print(f"IMPAIR_FAILED {msg}", flush=True)
            self.record("failed", error=msg, revert_errors=errs)
            return 3
        t_on = time.monotonic()
        self.record("start")
        self.event("start", f"#{s.id} host {s.host} ({s.address}): {s.what()}"
                   + (f", for {s.for_s:g} s" if s.for_s else ""))
        print(f"IMPAIR_APPLIED #{s.id} at t = {self.sim_s:.2f} s", flush=True)
        while not self.stop_reason:
            self.spin(0.05)
            if s.for_s is not None and time.monotonic() - t_on >= s.for_s:
                self.stop_reason = f"--for {s.for_s:g} s elapsed"
            elif not _alive(s.launcher_pid):
                self.stop_reason = "the launcher has gone"
        counters = self.counters()
        errs = self.revert()
        self.record("stop", reason=self.stop_reason, wall_on_s=time.monotonic() - t_on, counters=counters,
                    revert_errors=errs)
        self.event("stop", f"#{s.id} host {s.host}: {s.what()} reverted ({self.stop_reason})")
        if self.stop_reason.startswith("--for"):
            self.pub.wait_for_all_acked(_duration(3.0))
        print(f"IMPAIR_REVERTED #{s.id} at t = {self.sim_s:.2f} s ({self.stop_reason})", flush=True)
        return 0 if not errs else 3


def _duration(s: float):
    from rclpy.duration import Duration

    return Duration(nanoseconds=int(s * 1e9))


def _pdeathsig():
    import ctypes

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


# --- the flood ------------------------------------------------------------------------------------------------
def flood(to: str, mbit: float, for_s: float, subnet: str, launcher_pid: int, ns: str) -> int:
    """Send UDP datagrams to ``to``:discard at ``mbit`` Mbit/s for ``for_s`` s; only to an address of
    ``subnet`` and only from inside ``ns``, a namespace of a run across hosts."""
    from .hosts import PREFIX

    try:
        inside = ns.startswith(PREFIX) and os.stat(f"/run/netns/{ns}").st_ino == os.stat("/proc/self/ns/net").st_ino
    except OSError:
        inside = False
    if not inside:
        print(f"flood: refused: runs only inside a namespace of a run across hosts (not in {ns!r})", file=sys.stderr)
        return 2
    if ipaddress.ip_address(to) not in ipaddress.ip_network(subnet):
        print(f"flood: refused: {to} is not an address of the run's hosts ({subnet})", file=sys.stderr)
        return 2
    mbit, for_s = min(mbit, FLOOD_MAX_MBIT), min(for_s, FLOOD_MAX_S)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    payload = b"\0" * FLOOD_PAYLOAD_BYTES
    per_s = mbit * 1e6 / 8.0 / (FLOOD_PAYLOAD_BYTES + 28)   # + IP and UDP headers
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.monotonic()
    sent = 0
    # Paced by a running count (catching up after a late wake-up) rather than a fixed sleep: the rate
    # holds on a loaded machine.
    while not stop and (now := time.monotonic()) - t0 < for_s:
        due = int((now - t0) * per_s) + 1
        while sent < due:
            try:
                sock.sendto(payload, (to, FLOOD_PORT))
            except OSError:   # ENOBUFS from a full local queue: the datagram is dropped, as the kernel would
                pass
            sent += 1
        if sent % 64 == 0 and not _alive(launcher_pid):
            break
        time.sleep(max(0.0, t0 + sent / per_s - time.monotonic()))
    print(f"flood: {sent} datagrams of {FLOOD_PAYLOAD_BYTES} bytes to {to} in {time.monotonic() - t0:.1f} s")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m microgrid_graph.impair")
    sub = ap.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("keep")
    k.add_argument("spec")
    f = sub.add_parser("flood")
    f.add_argument("--to", required=True)
    f.add_argument("--mbit", type=float, required=True)
    f.add_argument("--for", dest="for_s", type=float, required=True)
    f.add_argument("--subnet", required=True)
    f.add_argument("--launcher", type=int, required=True)
    f.add_argument("--ns", required=True, help="the namespace this runs in (checked)")
    a = ap.parse_args(argv)
    if a.cmd == "flood":
        return flood(a.to, a.mbit, a.for_s, a.subnet, a.launcher, a.ns)
    spec = Spec(**json.loads(Path(a.spec).read_text()))
    keeper = Keeper(spec)
    try:
        return keeper.run()
    finally:
        if keeper.applied:
            keeper.revert()
        if keeper.node is not None:
            import rclpy

            keeper.node.destroy_node()
            rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
