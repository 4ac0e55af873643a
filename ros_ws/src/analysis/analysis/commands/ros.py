"""ROS graph subcommands: run (launcher), inject (cyber-link faults at run time), and inspection without
ros2cli: nodes, topics, echo, param get / param set."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _domain_args(p) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--domain-id", type=int, default=None,
                   help="ROS_DOMAIN_ID of the running graph (default: $ROS_DOMAIN_ID)")
    g.add_argument("--run", metavar="DIR", default=None, help="a run directory of a running `mgncs run` "
                   "(its domain id is read from DIR/run.json)")
    p.add_argument("--no-isolation", action="store_true",
                   help="do not force ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the graph (default %(default)s)")


def _foxglove_args(p) -> None:
    """--foxglove [PORT] / --foxglove-host (also used by `mgncs replay`)."""
    from microgrid_graph.live_channels import DEFAULT_HOST, DEFAULT_PORT

    p.add_argument("--foxglove", nargs="?", const=DEFAULT_PORT, default=None, metavar="PORT",
                   help="stream a live view over the Foxglove WebSocket protocol on PORT (default "
                   f"{DEFAULT_PORT}): open it in the Foxglove app as ws://localhost:PORT; layout: "
                   "docs/foxglove/mgncs_layout.json")
    p.add_argument("--foxglove-host", default=DEFAULT_HOST, metavar="ADDRESS",
                   help="address the live view listens on (default %(default)s; 0.0.0.0: every interface)")


def foxglove_target(args) -> tuple[str, int] | None:
    """(host, port) of --foxglove, checked (bad number -> a UserError naming the option), or None."""
    from microgrid_graph.live_channels import LiveViewError, check_port

    from ..cli import UserError

    if args.foxglove is None:
        return None
    try:
        return args.foxglove_host, check_port(args.foxglove)
    except LiveViewError as exc:
        raise UserError(str(exc)) from None


def register(sub) -> None:
    p = sub.add_parser("run", help="run a scenario through the ROS 2 graph (every node its own OS process)")
    p.add_argument("scenario", help="built-in scenario name or scenario file (.yaml)")
    p.add_argument("--out", required=True, help="run directory (created)")
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep",
                   help="lockstep: deterministic, as fast as computation allows (default); realtime: paced "
                   "to the wall clock times --rate")
    p.add_argument("--rate", type=float, default=None,
                   help="realtime: simulation seconds per wall second (default 1); lockstep: at most this many "
                        "(default: as fast as computation allows; a cap makes a run watchable live and gives "
                        "tools that join the domain during the run the wall time they need)")
    p.add_argument("--domain-id", type=int, default=None,
                   help="ROS_DOMAIN_ID for the graph (default: a free one, locked host-wide)")
    p.add_argument("--no-isolation", action="store_true", help="use $ROS_DOMAIN_ID (unless --domain-id) and do "
                   "not restrict discovery to localhost (e.g. to reach nodes in containers)")
    p.add_argument("--no-record", action="store_true", help="do not start the recorder")
    p.add_argument("--respawn", action="append", default=None, metavar="NODE[:DELAY_S]",
                   help="realtime: restart NODE (mgc) DELAY_S wall seconds (default 0) after it dies, "
                        "recording the gap, instead of failing the run; repeatable")
    p.add_argument("--hosts", default=None, metavar="per-node|FILE",
                   help="run the nodes on separate network hosts: per-node (every node its own Linux network "
                   "namespace on a private bridge; needs root) or a hosts file (node -> host, host -> address; "
                   "docs/ros_graph.md). DDS then runs over UDP with unicast discovery")
    p.add_argument("--containers", nargs="?", const="mgncs/node:latest", default=None, metavar="IMAGE",
                   help="run every host in a container of IMAGE (default mgncs/node:latest, built by `make image` "
                   "from these sources): one per node, or one per host of --hosts FILE, on a private bridge "
                   "network; needs root and a Docker engine (scripts/docker-engine.sh start)")
    p.add_argument("--external", action="append", default=None, metavar="NODE[,NODE...]",
                   help="do not start NODE (mgc, lc_G1, ..., pcc_reporter, cyber_link): an external implementation "
                   "takes its place and joins the run (docs/participant_contract.md); repeatable or comma list")
    p.add_argument("--join-timeout-s", type=float, default=None, metavar="S",
                   help="with --external: wall seconds to wait for every participant to join (default 120)")
    p.add_argument("--round-timeout-s", type=float, default=None, metavar="S",
                   help="lockstep: wall seconds a round may take before the run ends naming the participants "
                   "that did not answer (default 60)")
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="realtime: SCHED_FIFO priority for the reporters, the cyber link and the MGC, if the "
                   "system permits it (default 10; 0: normal scheduling)")
    _foxglove_args(p)
    p.add_argument("--no-plot", action="store_true")
    p.add_argument("--no-overwrite", action="store_true",
                   help="refuse to run into an existing run directory (default: move it aside to OUT.previous)")
    p.add_argument("--no-auth", action="store_true",
                   help="do not authenticate the control traffic (the summary says so)")
    p.add_argument("--key-file", default=None, metavar="FILE",
                   help="authentication key (64 hex digits, mode 0600) shared by every host; default: a new key "
                   "per run in OUT/run.key")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--prepare-only", action="store_true", help="write run_config.json into --out and print the "
                   "node command lines, start nothing (nodes started elsewhere, e.g. on the machines of a hosts file)")
    g.add_argument("--summarise", action="store_true", help="start nothing: write summary.json and plots for "
                   "--out, a run directory whose nodes ran elsewhere")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("check-participant", help="check an external participant against the participant contract: "
                       "a short scripted lockstep exchange, the bench playing every other role; a report of each "
                       "rule kept or broken (DIR/conformance.json, .md); exit 1 if a rule is broken")
    p.add_argument("name", help="the role under test (mgc)")
    p.add_argument("--out", required=True, help="directory for contract.json, run.key and the report (new or empty)")
    p.add_argument("--scenario", default="restoration", help="scenario whose case and generators the script uses "
                   "(its cyber settings are the script's; default %(default)s)")
    p.add_argument("--steps", type=int, default=12, help="lockstep steps of the script (default %(default)s)")
    p.add_argument("--deadline-s", type=float, default=2.0,
                   help="wall seconds a DONE may take after its STEP (default %(default)s)")
    p.add_argument("--join-timeout-s", type=float, default=120.0,
                   help="wall seconds to wait for the node's READY (default %(default)s)")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: a free one, locked)")
    p.add_argument("--no-isolation", action="store_true", help="do not restrict discovery to localhost")
    p.set_defaults(func=cmd_check_participant)

    p = sub.add_parser("image", help="build the node image for --containers (offline: a debootstrap base, a "
                       "wheelhouse, docker build without network), cached by content: a second build takes seconds")
    p.set_defaults(func=cmd_image)

    p = sub.add_parser("keygen", help="create an authentication key file (64 hex digits, mode 0600) for --key-file: "
                       "the same key on every host of a deployment")
    p.add_argument("file")
    p.set_defaults(func=cmd_keygen)

    p = sub.add_parser("inject", help="change the cyber link of a running graph (delay, jitter, loss, blackout); "
                       "with --run through the run's control socket, without joining the DDS domain")
    p.add_argument("--leg", choices=["up", "down", "both"], default="both")
    p.add_argument("--delay", type=float, default=None, metavar="S", help="one-way delay of the leg(s) in s")
    p.add_argument("--jitter", type=float, default=None, metavar="S", help="extra uniform jitter in [0, S]")
    p.add_argument("--loss", type=float, default=None, metavar="P", help="loss probability per message (0..1)")
    p.add_argument("--blackout", type=float, default=None, metavar="S",
                   help="lose every message on the leg(s) for S simulation seconds from now")
    p.add_argument("--for", dest="for_s", type=float, default=None, metavar="SECONDS",
                   help="revert delay/jitter/loss to the scenario's after SECONDS of simulation time")
    p.add_argument("--node", default="cyber_link", help="the cyber link node (default %(default)s)")
    _domain_args(p)
    p.set_defaults(func=cmd_inject)

    p = sub.add_parser("nodes", help="list the nodes of a running graph")
    _domain_args(p)
    p.set_defaults(func=cmd_nodes)

    p = sub.add_parser("topics", help="list the topics of a running graph")
    p.add_argument("-t", "--show-types", action="store_true")
    _domain_args(p)
    p.set_defaults(func=cmd_topics)

    p = sub.add_parser("echo", help="print messages of a topic (YAML-like)")
    p.add_argument("topic")
    p.add_argument("-n", "--count", type=int, default=1, help="messages to print (default %(default)s)")
    p.add_argument("--type", default=None, help="message type pkg/msg/Type (default: from the graph)")
    _domain_args(p)
    p.set_defaults(func=cmd_echo)

    p = sub.add_parser("param", help="get or set a parameter of a running node")
    psub = p.add_subparsers(dest="param_command", metavar="get|set")
    psub.required = True
    g = psub.add_parser("get", help="print parameter values")
    g.add_argument("node")
    g.add_argument("names", nargs="+")
    _domain_args(g)
    g.set_defaults(func=cmd_param_get)
    s = psub.add_parser("set", help="set a parameter (converted to the type of its current value)")
    s.add_argument("node")
    s.add_argument("name")
    s.add_argument("value")
    _domain_args(s)
    s.set_defaults(func=cmd_param_set)

    register_impair(sub)


def cmd_run(args) -> int:
    from functools import partial

    from microgrid_graph.launcher import DEFAULT_JOIN_TIMEOUT_S, GraphRun, LaunchError, parse_external, parse_respawn

    from ..cli import UserError
    from ..graph_results import resolve_run_config, summarise_run
    from ..scenario import load_scenario

    sc = load_scenario(args.scenario)
    try:
        sched = {} if args.rt_priority is None else {"rt_priority": args.rt_priority}
        respawn = parse_respawn(args.respawn)
        timeouts = {} if args.round_timeout_s is None else {"round_s": args.round_timeout_s}
        if args.round_timeout_s is not None and not args.round_timeout_s > 0:
            raise UserError(f"--round-timeout-s must be > 0 (got {args.round_timeout_s})")
        join = DEFAULT_JOIN_TIMEOUT_S if args.join_timeout_s is None else args.join_timeout_s
        run = GraphRun(resolve_run_config(sc), sc.raw, Path(args.out), clock=args.clock, rate=args.rate,
                       domain_id=args.domain_id, isolation=not args.no_isolation, record=not args.no_record,
                       auth=not args.no_auth, key_file=args.key_file, overwrite=not args.no_overwrite,
                       summarise=partial(summarise_run, plots=not args.no_plot), respawn=respawn, hosts=args.hosts,
                       external=parse_external(args.external), join_timeout_s=join, timeouts=timeouts,
                       live_view=foxglove_target(args), containers=args.containers, **sched)
        if args.prepare_only:
            _print_plan(run.prepare(), args)
            for line in run.external_instructions():
                print(line.strip())
            return 0
        if args.summarise:
            if not (Path(args.out) / "plant_trajectory.npz").exists():
                raise UserError(f"{args.out} has no plant_trajectory.npz (did the plant run with output_dir there?)")
            return run.summarise_existing().exit_code
        if run.live_view is not None:
            print(f"mgncs run: live view on ws://{run.live_view[0]}:{run.live_view[1]} (Foxglove app: Open connection "
                  "-> Foxglove WebSocket; layout docs/foxglove/mgncs_layout.json)", flush=True)
        outcome = run.run()
    except LaunchError as exc:
        raise UserError(str(exc)) from None
    return outcome.exit_code


def cmd_check_participant(args) -> int:
    from microgrid_graph.conformance import CheckError, check_participant

    from ..cli import UserError
    from ..graph_results import resolve_run_config
    from ..scenario import load_scenario

    cfg = resolve_run_config(load_scenario(args.scenario))
    try:
        res = check_participant(args.name, cfg, Path(args.out), steps=args.steps, deadline_s=args.deadline_s,
                                join_timeout_s=args.join_timeout_s, domain_id=args.domain_id,
                                isolation=not args.no_isolation)
    except CheckError as exc:
        raise UserError(str(exc)) from None
    return 0 if res.passed else 1


def cmd_image(args) -> int:
    from microgrid_graph.containers import ContainerError, build_image, sources_root

    from ..cli import UserError

    root = sources_root()
    if root is None:
        raise UserError("mgncs image: needs the checkout's docker/ and sources (an editable install of mgncs)")
    try:
        tag = build_image(root, log=lambda m: print(m, flush=True))
    except ContainerError as exc:
        raise UserError(str(exc)) from None
    print(tag)
    return 0


def cmd_keygen(args) -> int:
    from microgrid_graph.auth import KeyFileError, create_key_file, key_id

    from ..cli import UserError

    try:
        key = create_key_file(args.file)
    except (KeyFileError, FileExistsError) as exc:
        raise UserError(f"keygen {args.file}: {exc}") from None
    print(f"wrote {args.file} (key id {key_id(key)}, mode 0600): copy it to every host, pass --key-file")
    return 0


def _print_plan(plan, args) -> None:
    """Each node's command line; with a hosts file, grouped by host with the environment to set there
    (what a user runs on each machine of a real deployment)."""
    import shlex

    from microgrid_graph.hosts import HostsError, load_hosts_file

    from ..cli import UserError

    if args.hosts is None or args.hosts == "per-node":
        for n in plan:
            print(f"{n.name}: {shlex.join(n.argv)}")
    else:
        try:
            hp = load_hosts_file(args.hosts, [n.name for n in plan])
        except HostsError as exc:
            raise UserError(str(exc)) from None
        domain = args.domain_id if args.domain_id is not None else "N  # the same id on every host"
        for host in sorted(hp.hosts):
            print(f"# on host {host} ({hp.hosts[host]}): the run directory at the same path, then")
            env = {"ROS_DOMAIN_ID": domain, **hp.dds_env()}
            print("\n".join(f"export {k}={shlex.quote(str(v)) if k != 'ROS_DOMAIN_ID' else v}" for k, v in env.items()))
            for n in plan:
                if hp.host_of(n.name) == host:
                    print(f"{shlex.join(n.argv)} &")
    print(f"wrote {Path(args.out) / 'run_config.json'}")


def _client(args):
    from microgrid_graph.client import GraphClient

    from ..cli import UserError

    domain = args.domain_id
    if args.run:
        try:
            domain = int(json.loads((Path(args.run) / "run.json").read_text())["domain_id"])
        except (OSError, KeyError, ValueError) as exc:
            raise UserError(f"--run {args.run}: cannot read the domain id from run.json ({exc})") from None
    return GraphClient(domain, isolation=not args.no_isolation)


def _inject_client(args):
    """--run DIR: the run's control socket (joins no DDS domain: a participant joining and leaving stalled the
    graph's traffic by up to 0.28 s, docs/ros_graph.md); --domain-id, or a run without the socket: DDS."""
    from microgrid_graph.control_socket import ControlClient, ControlError, socket_path
    from microgrid_graph.names import LINK

    if args.run and args.node.lstrip("/") == LINK and socket_path(args.run).exists():
        try:
            return ControlClient(args.run, timeout_s=args.timeout)
        except ControlError:
            pass  # gone in between: the run ended; the DDS path says so in its own words
    return _client(args)


def _guard(fn):
    """GraphError -> one-line user error."""
    def wrapped(args):
        from microgrid_graph.client import GraphError
        from microgrid_graph.control_socket import ControlError

        from ..cli import UserError

        try:
            return fn(args)
        except (GraphError, ControlError) as exc:
            raise UserError(str(exc)) from None
    return wrapped


@_guard
def cmd_inject(args) -> int:
    from microgrid_graph.client import GraphClient, inject

    with _inject_client(args) as c:
        ok, reason, values = inject(c, args.leg, args.delay, args.jitter, args.loss, args.blackout, args.for_s,
                                    node=args.node, timeout=args.timeout)
    sent = ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items())
    if not ok:
        print(f"mgncs inject: refused by /{args.node.lstrip('/')}: {reason}", file=sys.stderr)
        return 2
    via = f"ROS_DOMAIN_ID {c.domain_id}" if isinstance(c, GraphClient) else "control socket"
    print(f"injected into /{args.node.lstrip('/')} ({via}): {sent}")
    return 0


@_guard
def cmd_nodes(args) -> int:
    with _client(args) as c:
        names = c.nodes(wait_s=max(args.timeout, 1.0))
    for n in names:
        print(n)
    return 0


@_guard
def cmd_topics(args) -> int:
    with _client(args) as c:
        topics = c.topics(wait_s=max(args.timeout, 1.0))
    for t, types in topics:
        print(f"{t} [{', '.join(types)}]" if args.show_types else t)
    return 0


@_guard
def cmd_echo(args) -> int:
    from ..cli import UserError

    if args.count < 1:
        raise UserError(f"--count must be >= 1 (got {args.count})")
    with _client(args) as c:
        n = c.echo(args.topic, args.count, timeout=max(args.timeout, 1.0), type_name=args.type)
    if n < args.count:
        print(f"mgncs echo: only {n} of {args.count} messages on {args.topic} within {args.timeout:g} s",
              file=sys.stderr)
        return 1
    return 0


@_guard
def cmd_param_get(args) -> int:
    with _client(args) as c:
        vals = c.param_get(args.node, args.names, timeout=args.timeout)
    for k, v in vals.items():
        print(f"{k}: {v}")
    return 0


@_guard
def cmd_param_set(args) -> int:
    from microgrid_graph.client import parse_value

    with _client(args) as c:
        cur = c.param_get(args.node, [args.name], timeout=args.timeout)[args.name]
        value = parse_value(args.value, cur)
        ok, reason = c.param_set(args.node, {args.name: value}, timeout=args.timeout)
    if not ok:
        print(f"mgncs param set: refused by /{args.node.lstrip('/')}: {reason}", file=sys.stderr)
        return 2
    print(f"set {args.node}: {args.name} = {value}")
    return 0


# --- mgncs impair: network-layer impairments of a run across hosts (microgrid_graph.impair) -------------------
def register_impair(sub) -> None:
    p = sub.add_parser("impair", help="shape the real network interface of one host of a running `mgncs run "
                       "--hosts` run: rate limit, random loss, a flood, a partition (reverted at the end)")
    p.add_argument("--run", metavar="DIR", required=True, help="the run directory of the running run")
    p.add_argument("--host", required=True, help="the host (a name of the hosts file; per-node: h1, h2, ... as in "
                   "DIR/run.json)")
    p.add_argument("--rate", default=None, metavar="RATE", help="tbf rate limit of the host's link, both directions "
                   "(e.g. 256kbit, 2mbit)")
    p.add_argument("--queue", type=float, default=None, metavar="S", help="with --rate: the queue in seconds at that "
                   "rate before tail drops (default 2)")
    p.add_argument("--loss", type=float, default=None, metavar="P",
                   help="drop each packet on the host's link with probability P (nftables numgen), both directions")
    p.add_argument("--flood", type=float, default=None, metavar="MBIT",
                   help="UDP flood of MBIT Mbit/s each way between the host and another host of the run (congests a "
                   "rate-limited link: queueing delay, as under a DoS)")
    p.add_argument("--partition", action="store_true", help="drop every packet on the host's link")
    p.add_argument("--for", dest="for_s", type=float, default=None, metavar="SECONDS",
                   help="revert after SECONDS wall seconds (default: at the end of the run)")
    p.add_argument("--at", dest="at_s", type=float, default=None, metavar="SIM_S",
                   help="start when the run's simulation time reaches SIM_S (default: now)")
    p.set_defaults(func=cmd_impair)


def cmd_impair(args) -> int:
    from microgrid_graph.impair import DEFAULT_QUEUE_S, build_spec, start

    if args.queue is not None and args.rate is None:
        from ..cli import UserError

        raise UserError(f"--queue {args.queue:g}: only with --rate")
    spec = build_spec(args.run, args.host, rate=args.rate, loss=args.loss, flood_mbit=args.flood,
                      partition=args.partition, for_s=args.for_s, at_s=args.at_s,
                      queue_s=DEFAULT_QUEUE_S if args.queue is None else args.queue)
    spec, first = start(spec)
    nodes = sorted(n for n, h in json.loads((Path(args.run) / "run.json").read_text())["hosts"]["nodes"].items()
                   if h == spec.host)
    where = []
    if spec.rate_bps is not None:
        where.append(f"tbf on eth0 in {spec.ns} (out) and {spec.bridge_port} in {spec.bridge_ns} (in)")
    if spec.loss is not None or spec.partition:
        where.append(f"nftables on eth0 in {spec.ns} (in and out)")
    until = f"for {spec.for_s:g} s" if spec.for_s is not None else "until the run ends"
    print(f"impairment #{spec.id} on host {spec.host} ({spec.address}; {', '.join(nodes)}): {spec.what()}; "
          f"{'; '.join(where) or 'floods only'}; {first.split(' ', 1)[1] if ' ' in first else first}, {until}; "
          f"logged in {Path(args.run) / 'impairments.jsonl'} and on /run/events")
    return 0
