"""The graph on separate network hosts: which node runs where, and, on this machine, the hosts as Linux
network namespaces joined by veth pairs to a bridge.

A hosts file (YAML) says which node runs on which host and each host's address, so the same file
describes a real multi-machine deployment::

    hosts:
      control: {address: 10.213.0.1}          # the MGC in the control room
      field1:  {address: 10.213.0.2}          # a board next to G1
    nodes:
      mgc: control
      lc_G1: field1
      ...                                     # every node of the run; the recorder too

``per-node`` puts every node on a host of its own (h1, h2, ...). DDS then runs over UDP only (no shared
memory, which no network rule would see) with unicast discovery: ``ROS_STATIC_PEERS`` lists every
host's address and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` keeps multicast off (measured on this
kernel: discovery 0.05-0.2 s; ``OFF`` would ignore the static peers, and ``lo`` must be up in every
namespace for two processes on one host to find each other).

Namespaces are named ``mgncs-<tag>-br`` (the bridge) and ``mgncs-<tag>-<host>``; the tag holds the
launcher's pid, so namespaces left by a launcher that was killed are found and removed by the next one
(``remove_stale``). Creating them needs root (CAP_SYS_ADMIN).
"""

from __future__ import annotations

import ipaddress
import os
import re
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

PREFIX = "mgncs-"
DEFAULT_SUBNET = "10.213.0.0/24"   # private, and only ever inside the namespaces made here
_NAME = re.compile(r"^[a-z][a-z0-9_]{0,11}$")  # short: Linux interface names are at most 15 characters


class HostsError(ValueError):
    pass


@dataclass(frozen=True)
class HostPlan:
    """Node -> host, host -> address."""

    hosts: dict[str, str]                       # host name -> IPv4 address
    nodes: dict[str, str]                       # node name -> host name
    subnet: str = DEFAULT_SUBNET
    source: str = "per-node"

    @property
    def peers(self) -> str:
        """ROS_STATIC_PEERS: every host's address."""
        return ";".join(self.hosts[h] for h in sorted(self.hosts, key=lambda h: ipaddress.ip_address(self.hosts[h])))

    def host_of(self, node: str) -> str:
        if node not in self.nodes:
            raise HostsError(f"hosts: node {node!r} has no host (nodes: {', '.join(sorted(self.nodes))})")
        return self.nodes[node]

    def dds_env(self) -> dict[str, str]:
        return {"FASTDDS_BUILTIN_TRANSPORTS": "UDPv4", "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
                "ROS_STATIC_PEERS": self.peers}

    def to_dict(self) -> dict:
        return {"source": self.source, "subnet": self.subnet, "hosts": dict(self.hosts), "nodes": dict(self.nodes)}


def per_node(node_names: list[str], subnet: str = DEFAULT_SUBNET) -> HostPlan:
    net = ipaddress.ip_network(subnet)
    addrs = list(net.hosts())
    if len(node_names) > len(addrs):
        raise HostsError(f"hosts: {len(node_names)} nodes do not fit in {subnet}")
    hosts = {f"h{i + 1}": str(addrs[i]) for i in range(len(node_names))}
    return HostPlan(hosts, {n: f"h{i + 1}" for i, n in enumerate(node_names)}, str(net), "per-node")


def load_hosts_file(path: str | Path, node_names: list[str]) -> HostPlan:
    """A hosts file, checked against the run's nodes: every node placed, every address in one /24 (or
    the file's ``subnet``), distinct, host names usable as interface names."""
    import yaml

    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise HostsError(f"--hosts {p}: cannot be read ({exc.strerror or exc})") from None
    except yaml.YAMLError as exc:
        raise HostsError(f"--hosts {p}: not valid YAML ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("hosts"), dict) or not isinstance(data.get("nodes"), dict):
        raise HostsError(f"--hosts {p}: expected a mapping with 'hosts' and 'nodes'")
    subnet = str(data.get("subnet", DEFAULT_SUBNET))
    try:
        net = ipaddress.ip_network(subnet)
    except ValueError as exc:
        raise HostsError(f"--hosts {p}: subnet: {exc}") from None
    hosts: dict[str, str] = {}
    for name, spec in data["hosts"].items():
        if not isinstance(name, str) or not _NAME.match(name):
            raise HostsError(f"--hosts {p}: hosts.{name}: a host name is 1-12 lowercase letters, digits or _")
        addr = spec.get("address") if isinstance(spec, dict) else None
        try:
            ip = ipaddress.ip_address(str(addr))
        except ValueError:
            raise HostsError(f"--hosts {p}: hosts.{name}.address: not an IPv4 address (got {addr!r})") from None
        if ip not in net or ip in (net.network_address, net.broadcast_address):
            raise HostsError(f"--hosts {p}: hosts.{name}.address: {ip} is not a host address of {net}")
        if str(ip) in hosts.values():
            raise HostsError(f"--hosts {p}: hosts.{name}.address: {ip} is used twice")
        hosts[name] = str(ip)
    nodes = {str(k): str(v) for k, v in data["nodes"].items()}
    for node, host in nodes.items():
        if host not in hosts:
            raise HostsError(f"--hosts {p}: nodes.{node}: unknown host {host!r} (hosts: {', '.join(hosts)})")
    unknown = sorted(set(nodes) - set(node_names))
    if unknown:
        raise HostsError(f"--hosts {p}: nodes.{unknown[0]}: not a node of this run ({', '.join(node_names)})")
    missing = [n for n in node_names if n not in nodes]
    if missing:
        raise HostsError(f"--hosts {p}: nodes: {', '.join(missing)} have no host")
    return HostPlan(hosts, nodes, str(net), str(p))


def observer_address(plan: HostPlan) -> str:
    """The bridge's own address on this machine (the subnet's highest host address no host uses): tools
    such as ``mgncs impair``'s keepers join the graph from there, on no host's link."""
    used = set(plan.hosts.values())
    return str(next(a for a in reversed(list(ipaddress.ip_network(plan.subnet).hosts())) if str(a) not in used))


def bridge_port(hosts: dict[str, str], host: str) -> str:
    """The name of a host's veth in the bridge's namespace (the bridge side of its link)."""
    return f"v{sorted(hosts).index(host)}"


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def _namespaces() -> list[str]:
    out = _ip("netns", "list", check=False).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def remove_stale(log=print) -> list[str]:
    """Delete the namespaces of launchers that are no longer running (a crash, SIGKILL)."""
    removed = []
    for ns in _namespaces():
        m = re.match(rf"^{PREFIX}(\d+)-", ns)
        if m and not _alive(int(m.group(1))):
            _kill_in(ns)
            _ip("netns", "del", ns, check=False)
            removed.append(ns)
    if removed:
        log(f"mgncs run: removed {len(removed)} network namespaces left by an earlier run ({', '.join(removed)})")
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def _kill_in(ns: str) -> None:
    pids = _ip("netns", "pids", ns, check=False).stdout.split()
    for pid in pids:
        try:
            os.kill(int(pid), 9)
        except (ProcessLookupError, ValueError):
            pass


@dataclass
class NetnsHosts:
    """The plan's hosts as namespaces on this machine (a context manager: removed on exit)."""

    plan: HostPlan
    tag: str = field(default_factory=lambda: str(os.getpid()))
    created: list[str] = field(default_factory=list)

    def ns(self, host: str) -> str:
        return f"{PREFIX}{self.tag}-{host}"

    @property
    def bridge_ns(self) -> str:
        return f"{PREFIX}{self.tag}-br"

    def up(self) -> NetnsHosts:
        if os.geteuid() != 0:
            raise HostsError("--hosts: creating network namespaces needs root")
        prefix = ipaddress.ip_network(self.plan.subnet).prefixlen
        try:
            br = self.bridge_ns
            self._add(br)
            _ip("-n", br, "link", "add", "br0", "type", "bridge")
            _ip("-n", br, "link", "set", "br0", "up")
            _ip("-n", br, "addr", "add", f"{observer_address(self.plan)}/{prefix}", "dev", "br0")
            for host, addr in sorted(self.plan.hosts.items()):
                ns = self.ns(host)
                self._add(ns)
                veth = bridge_port(self.plan.hosts, host)
                _ip("link", "add", veth, "netns", br, "type", "veth", "peer", "name", "eth0", "netns", ns)
                _ip("-n", br, "link", "set", veth, "master", "br0")
                _ip("-n", br, "link", "set", veth, "up")
                _ip("-n", ns, "addr", "add", f"{addr}/{prefix}", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
        except subprocess.CalledProcessError as exc:
            self.down()
            raise HostsError(f"--hosts: {' '.join(exc.cmd)}: {exc.stderr.strip() or exc}") from None
        return self

    def _add(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self.created.append(ns)
        _ip("-n", ns, "link", "set", "lo", "up")

    def down(self) -> None:
        for ns in reversed(self.created):
            _kill_in(ns)
            _ip("netns", "del", ns, check=False)
        self.created.clear()

    def describe(self) -> dict:
        """What run.json says of the hosts (read by ``mgncs impair``)."""
        return {**self.plan.to_dict(), "placement": "namespaces",
                "namespaces": {h: self.ns(h) for h in self.plan.hosts}, "bridge_namespace": self.bridge_ns,
                "bridge_ports": {h: bridge_port(self.plan.hosts, h) for h in self.plan.hosts}}

    def wrap(self, node: str, argv: list[str]) -> list[str]:
        """The command line that runs ``argv`` on the node's host (``ip netns exec`` execs it: the pid
        the launcher watches is the node's)."""
        return ["ip", "netns", "exec", self.ns(self.plan.host_of(node)), *argv]

    def __enter__(self) -> NetnsHosts:
        return self.up()

    def __exit__(self, *exc) -> None:
        self.down()
