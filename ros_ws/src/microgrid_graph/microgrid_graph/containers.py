"""The graph in containers: the node image (``mgncs image``) and the placement of a run's hosts in
containers (``mgncs run SCENARIO --containers``).

**The image** is built without any registry and cached by content:

1. a base image from a Debian 12 rootfs made by ``debootstrap`` and ``docker import``, tagged by a hash of
   its recipe (suite, mirror, package list);
2. a wheelhouse of every pinned requirement (``pip wheel -r requirements.txt``), in a directory named by
   a hash of requirements.txt;
3. the node image (docker/Dockerfile, ``docker build --network none``: the project's own set-up, offline),
   tagged ``mgncs/node:<digest>`` where the digest covers everything in its build context. An image with
   that tag already there is the build's result: a second build takes seconds.

``mgncs/node:latest`` names the newest build. A run checks that the image's digest label is the digest of
the sources it runs from, so a run in containers never uses code other than the checkout's.

**A run in containers** puts each host of a ``HostPlan`` (by default one per node, as ``--hosts
per-node``) in a container on a user-defined bridge network of its own, with the host's address. The
launcher runs ``docker run`` (attached, signals proxied through ``--init``) as each node's process, so
stopping, exit statuses and logs work as for processes. The run directory is mounted at the same path,
so every path in a command line and in run_config.json holds inside the container. DDS runs over UDP
with unicast discovery, as across namespaces (``HostPlan.dds_env``). Nodes that share a host of a hosts
file share its container's network namespace (``--network container:``).

For ``mgncs impair`` every container's network namespace gets a name (``ip netns attach``), and the
bridge side of its link is the container's veth peer in the engine's namespace: the same shaping, drops
and floods as on namespace hosts. Names carry the launcher's pid (``mgncs-c<pid>-...``): containers,
networks and names left by a launcher that died are removed by the next run (``remove_stale``); these
names never match ``hosts.remove_stale``, which kills the processes of the namespaces it removes.
"""

from __future__ import annotations

import fcntl
import hashlib
import ipaddress
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from .hosts import PREFIX as HOSTS_PREFIX
from .hosts import HostPlan, HostsError, _alive, _ip, observer_address, per_node

IMAGE_REPO = "mgncs/node"
LATEST = f"{IMAGE_REPO}:latest"
BASE_REPO = "mgncs/debian-bookworm"
DIGEST_LABEL = "org.mgncs.digest"
RUN_LABEL = "org.mgncs.launcher_pid"
PREFIX = f"{HOSTS_PREFIX}c"          # mgncs-c<pid>-<host>: containers and netns names; mgncs-c<pid>: network
DEFAULT_SUBNET = "10.214.0.0/24"    # private, and only the run's own bridge network has it
DEBIAN_SUITE = "bookworm"
DEBIAN_MIRROR = "http://deb.debian.org/debian"
# What scripts/setup.sh needs inside the image: CPython 3.11 with venv, cmake >= 3.20, a compiler, make;
# iproute2 and nftables because setup.sh checks them as root (the nodes do not use them).
BASE_PACKAGES = ("python3", "python3-venv", "python3-dev", "cmake", "make", "gcc", "g++", "ca-certificates",
                 "procps", "iproute2", "nftables")
# The variables a node's process gets inside its container (everything else comes from the image).
_ENV_PREFIXES = ("ROS_", "RMW_", "FASTDDS_", "RCUTILS_", "MGNCS_")
_ENV_OWN = ("MGNCS_ROOT", "MGNCS_VENV")  # where the checkout is: the image's, set by its scripts/env.sh
_ENV_NAMES = ("PYTHONUNBUFFERED", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "MPLBACKEND")
# SCHED_FIFO inside a container needs real-time runtime in its cgroup (cgroup v1 with RT group
# scheduling): this much per second, per container whose node asks for it. Its sum must fit in the
# engine's --cpu-rt-runtime (scripts/docker-engine.sh gives 950 ms).
RT_RUNTIME_US = 100_000


class ContainerError(HostsError):
    pass


def docker(*args: str, check: bool = True, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    try:
        res = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout, **kw)
    except FileNotFoundError:
        raise ContainerError("--containers: the docker command is not installed") from None
    except subprocess.TimeoutExpired:
        raise ContainerError(f"docker {' '.join(args[:2])}: no answer within {timeout:g} s") from None
    if check and res.returncode != 0:
        raise ContainerError(f"docker {' '.join(args[:3])}: {res.stderr.strip() or res.stdout.strip()}")
    return res


def engine_answers() -> bool:
    try:
        return docker("version", "--format", "{{.Server.Version}}", check=False, timeout=15).returncode == 0
    except ContainerError:
        return False


def image_digest(image: str) -> str | None:
    """The digest label of a local image, '' if it has none, None if there is no such image."""
    res = docker("image", "inspect", "--format", f'{{{{index .Config.Labels "{DIGEST_LABEL}"}}}}', image, check=False)
    if res.returncode != 0:
        return None
    return res.stdout.strip().replace("<no value>", "")


# --- the image ------------------------------------------------------------------------------------------
def _hash(*parts: bytes | str) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode() if isinstance(p, str) else p)
        h.update(b"\0")
    return h.hexdigest()


def _context_files(root: Path) -> list[Path]:
    """What the node image is built from (relative to the repository root)."""
    files = [Path(p) for p in ("requirements.txt", "requirements-andes.txt", "pyproject.toml",
                               "docker/Dockerfile", "docker/entrypoint.sh")]
    for top in ("scripts", "ros_ws/src"):
        for p in sorted((root / top).rglob("*")):
            rel = p.relative_to(root)
            if p.is_file() and not any(part == "__pycache__" or part.endswith(".egg-info") for part in rel.parts):
                files.append(rel)
    return files


def base_tag(mirror: str = DEBIAN_MIRROR) -> str:
    return f"{BASE_REPO}:{_hash(DEBIAN_SUITE, mirror, *BASE_PACKAGES)[:12]}"


def source_digest(root: Path, mirror: str = DEBIAN_MIRROR) -> str:
    """The digest of the node image the sources under ``root`` make (base recipe + context files)."""
    parts: list[bytes | str] = [base_tag(mirror)]
    for rel in _context_files(root):
        parts += [str(rel), (root / rel).read_bytes()]
    return _hash(*parts)[:16]


def build_image(root: Path, log=print, mirror: str = DEBIAN_MIRROR, cache_dir: Path | None = None) -> str:
    """Build (or find) the node image of the sources under ``root``; returns its tag."""
    if not engine_answers():
        raise ContainerError("mgncs image: no Docker engine answers (start one: scripts/docker-engine.sh start, "
                             "then export the DOCKER_HOST it prints)")
    cache = cache_dir or root / "build" / "docker"
    cache.mkdir(parents=True, exist_ok=True)
    # One build at a time per checkout: a second caller waits, then finds the image built.
    with open(cache / "image.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log("mgncs image: another build of this checkout is running; waiting for it")
            fcntl.flock(lock, fcntl.LOCK_EX)
        return _build_image(root, log, mirror, cache)


def _build_image(root: Path, log, mirror: str, cache: Path) -> str:
    digest = source_digest(root, mirror)
    tag = f"{IMAGE_REPO}:{digest}"
    if image_digest(tag) == digest:
        docker("tag", tag, LATEST)
        log(f"mgncs image: {tag} is up to date (built from these sources)")
        return tag
    base = base_tag(mirror)
    if image_digest(base) is None:
        _build_base(base, mirror, log)
    else:
        log(f"mgncs image: base {base} is there")
    wheels = _wheelhouse(root, cache, log)
    t0 = time.monotonic()
    log(f"mgncs image: docker build {tag} (no network: the base image and the wheelhouse only)")
    with tempfile.TemporaryDirectory(prefix="mgncs-image-") as ctx:
        c = Path(ctx)
        for rel in _context_files(root):
            (c / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(root / rel, c / rel)
        shutil.copytree(wheels, c / "wheelhouse")
        res = subprocess.run(["docker", "build", "--network", "none", "--build-arg", f"BASE_IMAGE={base}",
                              "--label", f"{DIGEST_LABEL}={digest}", "-f", str(c / "docker" / "Dockerfile"),
                              "-t", tag, str(c)], capture_output=True, text=True)
    (cache / "image-build.log").parent.mkdir(parents=True, exist_ok=True)
    (cache / "image-build.log").write_text(res.stdout + res.stderr)
    if res.returncode != 0:
        tail = "\n".join((res.stdout + res.stderr).strip().splitlines()[-15:])
        raise ContainerError(f"mgncs image: docker build failed (log: {cache / 'image-build.log'}):\n{tail}")
    docker("tag", tag, LATEST)
    log(f"mgncs image: built {tag} in {time.monotonic() - t0:.0f} s (also tagged {LATEST})")
    # earlier builds of this checkout: a GB each, and nothing runs them any more
    old = [f"{IMAGE_REPO}:{t}" for t in docker("image", "ls", IMAGE_REPO, "--format", "{{.Tag}}").stdout.split()
           if t not in (digest, "latest", "<none>")]
    if old:
        docker("image", "rm", *old, check=False)
        docker("image", "prune", "-f", check=False)
    return tag


def _build_base(tag: str, mirror: str, log) -> None:
    if os.geteuid() != 0:
        raise ContainerError("mgncs image: building the base image (debootstrap) needs root")
    if shutil.which("debootstrap") is None:
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        install = ["apt-get", "install", "-y", "-q", "debootstrap"]
        res = subprocess.run(install, capture_output=True, text=True, env=env)
        if res.returncode != 0:  # a fresh machine may have no package lists yet
            subprocess.run(["apt-get", "update", "-q"], capture_output=True, env=env)
            res = subprocess.run(install, capture_output=True, text=True, env=env)
        if res.returncode != 0:
            raise ContainerError(f"mgncs image: apt-get install debootstrap failed: {res.stderr.strip()[-300:]}")
    t0 = time.monotonic()
    log(f"mgncs image: base {tag}: debootstrap {DEBIAN_SUITE} from {mirror} (about a minute)")
    with tempfile.TemporaryDirectory(prefix="mgncs-rootfs-") as rootfs:
        res = subprocess.run(["debootstrap", "--variant=minbase", f"--include={','.join(BASE_PACKAGES)}",
                              DEBIAN_SUITE, rootfs, mirror], capture_output=True, text=True)
        if res.returncode != 0:
            raise ContainerError(f"mgncs image: debootstrap failed: {(res.stdout + res.stderr).strip()[-500:]}")
        subprocess.run(["chroot", rootfs, "apt-get", "clean"], check=False, capture_output=True)
        shutil.rmtree(Path(rootfs) / "var" / "lib" / "apt" / "lists", ignore_errors=True)
        tar = subprocess.Popen(["tar", "-C", rootfs, "-c", "."], stdout=subprocess.PIPE)
        res = subprocess.run(["docker", "import", "--change", "ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:"
                              "/usr/bin:/sbin:/bin", "--change", 'CMD ["/bin/bash"]', "--change",
                              f"LABEL {DIGEST_LABEL}={tag.split(':')[1]}", "-", tag],
                             stdin=tar.stdout, capture_output=True, text=True)
        tar.stdout.close()
        tar.wait()
        if res.returncode != 0:
            raise ContainerError(f"mgncs image: docker import failed: {res.stderr.strip()}")
    log(f"mgncs image: base {tag} in {time.monotonic() - t0:.0f} s")


def _wheelhouse(root: Path, cache: Path, log) -> Path:
    """Every wheel the image installs (sdists built into wheels here), named by requirements.txt's hash."""
    req = root / "requirements.txt"
    wh = cache / f"wheelhouse-{_hash(req.read_bytes())[:12]}"
    if (wh / ".complete").is_file():
        return wh
    shutil.rmtree(wh, ignore_errors=True)
    wh.mkdir(parents=True)
    t0 = time.monotonic()
    log(f"mgncs image: wheelhouse {wh.name} (pip wheel -r requirements.txt)")
    for argv in ([sys.executable, "-m", "pip", "wheel", "--wheel-dir", str(wh), "-r", str(req)],
                 [sys.executable, "-m", "pip", "download", "--dest", str(wh), "--only-binary=:all:",
                  "setuptools", "wheel", "pip"]):
        res = subprocess.run(argv, capture_output=True, text=True, env={**os.environ, "PIP_NO_INPUT": "1"})
        if res.returncode != 0:
            raise ContainerError(f"mgncs image: {' '.join(argv[2:4])} failed: {res.stderr.strip()[-500:]}")
    (wh / ".complete").write_text("")
    log(f"mgncs image: wheelhouse of {len(list(wh.glob('*.whl')))} wheels in {time.monotonic() - t0:.0f} s")
    return wh


# --- a run in containers --------------------------------------------------------------------------------
def remove_stale(log=print) -> None:
    """Containers, networks and netns names of launchers that are no longer running."""
    if not engine_answers():
        return
    for kind in ("container", "network"):
        fmt = '{{.ID}} {{.Label "' + RUN_LABEL + '"}}'
        listing = docker(kind, "ls", *(["-a"] if kind == "container" else []), "--filter", f"label={RUN_LABEL}",
                         "--format", fmt, check=False).stdout
        dead = [line.split()[0] for line in listing.splitlines()
                if len(line.split()) == 2 and line.split()[1].isdigit() and not _alive(int(line.split()[1]))]
        if dead:
            docker(kind, "rm", *(["-f"] if kind == "container" else []), *dead, check=False)
            log(f"mgncs run: removed {len(dead)} {kind}(s) left by an earlier run")
    netns = Path("/run/netns")
    for p in sorted(netns.glob(f"{PREFIX}*")) if netns.is_dir() else []:
        m = re.match(rf"^{re.escape(PREFIX)}(\d+)-", p.name)
        if m and not _alive(int(m.group(1))):
            _ip("netns", "del", p.name, check=False)  # a name only: the processes went with their containers


@dataclass
class ContainerHosts:
    """The plan's hosts as containers (a context manager: removed on exit). ``wrap`` gives a node's
    command line (``docker run ...``); ``started`` names the container's network namespace once it runs."""

    plan: HostPlan
    image: str
    run_dir: Path
    tag: str = field(default_factory=lambda: str(os.getpid()))
    bridge_ports: dict[str, str] = field(default_factory=dict)
    _host_container: dict[str, str] = field(default_factory=dict)
    _named: list[str] = field(default_factory=list)
    _up: bool = False

    @property
    def network(self) -> str:
        return f"{PREFIX}{self.tag}"

    def ns(self, host: str) -> str:
        return f"{PREFIX}{self.tag}-{host}"

    @property
    def bridge_ns(self) -> str:
        """The engine's network namespace, where Docker's bridge and the containers' veth peers are."""
        return f"{PREFIX}{self.tag}-br"

    def container(self, node: str) -> str:
        return f"{PREFIX}{self.tag}-{node.replace('_', '-')}"

    def up(self, sources_root: Path | None = None) -> ContainerHosts:
        if os.geteuid() != 0:
            raise ContainerError("--containers: needs root (the run's network and its namespaces)")
        if not engine_answers():
            raise ContainerError("--containers: no Docker engine answers on "
                                 f"{os.environ.get('DOCKER_HOST', 'the default socket')} (start one: "
                                 "scripts/docker-engine.sh start, then export the DOCKER_HOST it prints)")
        have = image_digest(self.image)
        if have is None:
            raise ContainerError(f"--containers: image {self.image} not found (build it: make image)")
        if sources_root is not None and self.image == LATEST and have != source_digest(sources_root):
            raise ContainerError(f"--containers: image {self.image} was built from other sources (digest {have or '?'}"
                                 f", these sources {source_digest(sources_root)}): rebuild it with make image")
        remove_stale()
        for attempt in range(32):
            net = ipaddress.ip_network(self.plan.subnet)
            res = docker("network", "create", "--driver", "bridge", "--subnet", str(net),
                         "--gateway", observer_address(self.plan), "--label", f"{RUN_LABEL}={self.tag}",
                         "-o", f"com.docker.network.bridge.name={self.network}", self.network, check=False)
            if res.returncode == 0:
                break
            if "overlap" not in res.stderr or self.plan.source != "per-node" or attempt == 31:
                raise ContainerError(f"--containers: docker network create {net}: {res.stderr.strip()}")
            # another run (or network) has this subnet: a per-node plan moves to the next /24
            nxt = ipaddress.ip_network((int(net.network_address) + net.num_addresses, net.prefixlen))
            self.plan = per_node(sorted(self.plan.nodes, key=lambda n: int(self.plan.host_of(n)[1:])), str(nxt))
        self._up = True
        # A name for the engine's namespace (impairments shape the bridge side there). This assumes the
        # engine runs on this machine, in this namespace: the bridge must be visible here.
        if _ip("link", "show", self.network, check=False).returncode == 0:
            _ip("netns", "attach", self.bridge_ns, str(os.getpid()))
            self._named.append(self.bridge_ns)
        return self

    def wrap(self, node: str, argv: list[str], env: dict[str, str], realtime: bool = False) -> list[str]:
        host = self.plan.host_of(node)
        name = self.container(node)
        if host in self._host_container:
            network = ["--network", f"container:{self._host_container[host]}"]
        else:
            network = ["--network", self.network, "--ip", self.plan.hosts[host], "--hostname", host]
            self._host_container[host] = name
        fwd = sorted(k for k in env if (k.startswith(_ENV_PREFIXES) or k in _ENV_NAMES) and k not in _ENV_OWN)
        # root in the container with CAP_SYS_NICE may take SCHED_FIFO whatever RLIMIT_RTPRIO says (raising
        # that limit is refused where the engine lacks CAP_SYS_RESOURCE, as here)
        rt = ["--cap-add", "SYS_NICE", f"--cpu-rt-runtime={RT_RUNTIME_US}"] if realtime else []
        out = str(self.run_dir)
        cmd = ["python" if a == sys.executable else a for a in argv]
        return ["docker", "run", "--rm", "--init", "--name", name, "--label", f"{RUN_LABEL}={self.tag}",
                *network, "-v", f"{out}:{out}", "-w", out, *rt,
                *[x for k in fwd for x in ("-e", f"{k}={env[k]}")], self.image, *cmd]

    def started(self, node: str, cli: subprocess.Popen | None = None, timeout_s: float = 60.0) -> None:
        """Wait until the node's container runs; name its network namespace (first node of a host).
        ``cli``: the node's ``docker run``; if it has ended, the launcher reports its exit."""
        name = self.container(node)
        t_end = time.monotonic() + timeout_s
        while cli is None or cli.poll() is None:
            res = docker("inspect", "--format", "{{.State.Pid}} {{.State.Status}}", name, check=False)
            pid, _, status = res.stdout.strip().partition(" ")
            if res.returncode == 0 and status == "running" and pid.isdigit() and int(pid) > 0:
                break
            if res.returncode == 0 and status in ("exited", "dead"):
                return  # the launcher sees the node's exit and reports it
            if time.monotonic() > t_end:
                raise ContainerError(f"--containers: container {name} did not start within {timeout_s:g} s")
            time.sleep(0.1)
        else:
            return
        host = self.plan.host_of(node)
        if self._host_container.get(host) != name or self.ns(host) in self._named:
            return
        _ip("netns", "attach", self.ns(host), pid)
        self._named.append(self.ns(host))
        iflink = _ip("netns", "exec", self.ns(host), "cat", "/sys/class/net/eth0/iflink").stdout.strip()
        for line in _ip("-o", "link", "show").stdout.splitlines():
            idx, _, rest = line.partition(": ")
            if idx.strip() == iflink:
                self.bridge_ports[host] = rest.split(":")[0].split("@")[0]

    def describe(self) -> dict:
        """What run.json says of the hosts (read by ``mgncs impair``)."""
        return {**self.plan.to_dict(), "placement": "containers", "image": self.image,
                "image_digest": image_digest(self.image), "network": self.network,
                "namespaces": {h: self.ns(h) for h in self.plan.hosts},
                "bridge_namespace": self.bridge_ns if self.bridge_ns in self._named else None,
                "bridge_ports": dict(self.bridge_ports),
                "containers": dict(self._host_container)}

    def down(self) -> None:
        if not self._up:
            return
        ids = docker("ps", "-aq", "--filter", f"label={RUN_LABEL}={self.tag}", check=False).stdout.split()
        if ids:
            docker("rm", "-f", *ids, check=False)
        docker("network", "rm", self.network, check=False)
        for ns in reversed(self._named):
            _ip("netns", "del", ns, check=False)
        self._named.clear()
        self._up = False

    def __enter__(self) -> ContainerHosts:
        return self.up()

    def __exit__(self, *exc) -> None:
        self.down()


def sources_root() -> Path | None:
    """The checkout these packages run from (editable install), if it has the image recipe."""
    root = Path(__file__).resolve().parents[4]
    return root if (root / "docker" / "Dockerfile").is_file() else None
