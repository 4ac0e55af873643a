"""The live view's channels: what the graph's messages become on the Foxglove WebSocket protocol.

Plain Python (no rclpy): the live-view node (``nodes/live_view.py``, messages from DDS) and ``mgncs replay
--foxglove`` (messages decoded from a recording) turn the same messages into the same JSON channels.
Every channel has a JSON schema, so the Foxglove app plots them without ROS on the viewer's side, and
every message is logged with the simulation time of what it describes as its log time (ns), so the
app's time axis is simulation time in lockstep and realtime runs alike.

=========================  ===========================  ============================================
channel                    from                         one message per
=========================  ===========================  ============================================
``/mgncs/pcc``             ``/plant/sample``            sample: f_pcc_pu, v_pcc_pu at t_k
``/mgncs/generator/G1``..  ``/plant/sample``            sample and generator: p_pu, q_pu, v_pu, omega_pu
``/mgncs/delay``           ``/plant/applied`` (realtime setpoint applied: achieved and configured
                           runs) or ``/plant/setpoint``  sample-to-application delay, their difference
                           (lockstep: achieved = set)
``/mgncs/link/loss``       ``/link/loss``               lost report or command
``/mgncs/link/status``     ``/link/status``             leg status report (every 1 s wall)
``/mgncs/events``          ``/run/events``              run event (its fields)
``/mgncs/log``             ``/run/events``              the same event as a ``foxglove.Log`` (Log panel)
=========================  ===========================  ============================================
"""

from __future__ import annotations

import errno
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from .names import TOPIC_APPLIED, TOPIC_EVENTS, TOPIC_LINK_STATUS, TOPIC_LOSS, TOPIC_SAMPLE, TOPIC_SETPOINT

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
CH_PCC = "/mgncs/pcc"
CH_DELAY = "/mgncs/delay"
CH_LOSS = "/mgncs/link/loss"
CH_STATUS = "/mgncs/link/status"
CH_EVENTS = "/mgncs/events"
CH_LOG = "/mgncs/log"
LOG_LEVEL_INFO, LOG_LEVEL_WARNING = 2, 3  # foxglove.Log levels
WARNING_KINDS = ("diverged", "fallback", "injection", "impairment")


def ch_generator(generator: str) -> str:
    return f"/mgncs/generator/{generator}"


def _num(title: str, unit: str = "") -> dict:
    return {"type": ["number", "null"], "description": f"{title}{f' [{unit}]' if unit else ''}"}


def _obj(title: str, props: dict) -> dict:
    return {"title": title, "type": "object", "properties": props, "required": sorted(props)}


_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}
SCHEMAS = {
    CH_PCC: _obj("mgncs.Pcc", {
        "time_s": _num("sample instant t_k", "s, sim clock"), "sample_index": _INT,
        "f_pcc_pu": _num("PCC frequency", "pu on f_base"), "v_pcc_pu": _num("PCC voltage magnitude", "pu on V_base")}),
    "generator": _obj("mgncs.Generator", {
        "time_s": _num("sample instant t_k", "s, sim clock"), "sample_index": _INT, "generator": _STR,
        "p_pu": _num("active power", "pu on S_base"), "q_pu": _num("reactive power", "pu on S_base"),
        "v_pu": _num("terminal voltage", "pu on V_base"), "omega_pu": _num("rotor speed", "pu")}),
    CH_DELAY: _obj("mgncs.Delay", {
        "generator": _STR, "sample_index": _INT, "sampled_time_s": _num("sample instant t_k", "s, sim clock"),
        "applied_time_s": _num("achieved application time", "s, sim clock"),
        "delay_s": _num("achieved sample-to-application delay", "s"),
        "configured_delay_s": _num("emulated sample-to-application delay", "s"),
        "excess_delay_s": _num("achieved - configured delay: the real graph's latency", "s"),
        "stale": _BOOL, "fallback": _BOOL}),
    CH_LOSS: _obj("mgncs.Loss", {
        "leg": _STR, "endpoint": _STR, "sample_index": _INT, "sampled_time_s": _num("sample instant", "s"),
        "sent_time_s": _num("handed to the link", "s"), "reason": _STR}),
    CH_STATUS: _obj("mgncs.LinkStatus", {
        "leg": _STR, "time_s": _num("report time", "s, sim clock"), "delivered": _INT, "lost": _INT,
        "in_flight": _INT, "delay_mean_s": _num("mean one-way delay", "s"),
        "delay_p99_s": _num("p99 one-way delay", "s"), "extra_delay_s": _num("injected extra delay", "s"),
        "loss_probability": _num("loss probability per message"), "blackout": _BOOL}),
    CH_EVENTS: _obj("mgncs.RunEvent", {
        "time_s": _num("event time", "s, sim clock"), "source": _STR, "kind": _STR, "name": _STR, "detail": _STR}),
    # the app's Log panel shows channels of the schema foxglove.Log (JSON encoding is accepted)
    CH_LOG: _obj("foxglove.Log", {
        "timestamp": _obj("time", {"sec": _INT, "nsec": _INT}), "level": _INT, "message": _STR, "name": _STR,
        "file": _STR, "line": _INT}),
}


def _f(x) -> float | None:
    """JSON has no NaN or infinity (json.dumps would write invalid JSON): they become null."""
    x = float(x)
    return x if math.isfinite(x) else None


def log_time_ns(t_s: float) -> int:
    """Simulation seconds -> the log time of a message (ns); negative or non-finite -> 0."""
    t = float(t_s)
    return int(round(t * 1e9)) if math.isfinite(t) and t > 0 else 0


Item = tuple[str, dict, int]  # (channel, JSON message, log time ns)


def from_sample(m) -> list[Item]:
    t = log_time_ns(m.time_s)
    k = int(m.sample_index)
    out = [(CH_PCC, {"time_s": float(m.time_s), "sample_index": k, "f_pcc_pu": _f(m.f_pcc_pu),
                     "v_pcc_pu": _f(m.v_pcc_pu)}, t)]
    for i, g in enumerate(m.generators):
        out.append((ch_generator(g), {"time_s": float(m.time_s), "sample_index": k, "generator": str(g),
                                      "p_pu": _f(m.p_pu[i]), "q_pu": _f(m.q_pu[i]), "v_pu": _f(m.v_pu[i]),
                                      "omega_pu": _f(m.omega_pu[i])}, t))
    return out


def from_setpoint(m) -> list[Item]:
    """A setpoint as applied (``/plant/applied``; in lockstep the LC's ``/plant/setpoint``, applied exactly
    at its stamped time): its achieved delay against the configured one."""
    delay = float(m.applied_time_s) - float(m.sampled_time_s)
    conf = float(m.configured_delay_s)
    return [(CH_DELAY, {"generator": str(m.generator), "sample_index": int(m.sample_index),
                        "sampled_time_s": _f(m.sampled_time_s), "applied_time_s": _f(m.applied_time_s),
                        "delay_s": _f(delay), "configured_delay_s": _f(conf), "excess_delay_s": _f(delay - conf),
                        "stale": bool(m.stale), "fallback": bool(m.fallback)}, log_time_ns(m.applied_time_s))]


def from_loss(m) -> list[Item]:
    return [(CH_LOSS, {"leg": str(m.leg), "endpoint": str(m.endpoint), "sample_index": int(m.sample_index),
                       "sampled_time_s": _f(m.sampled_time_s), "sent_time_s": _f(m.sent_time_s),
                       "reason": str(m.reason)}, log_time_ns(m.sent_time_s))]


def from_status(m) -> list[Item]:
    return [(CH_STATUS, {"leg": str(m.leg), "time_s": _f(m.time_s), "delivered": int(m.delivered),
                         "lost": int(m.lost), "in_flight": int(m.in_flight), "delay_mean_s": _f(m.delay_mean_s),
                         "delay_p99_s": _f(m.delay_p99_s), "extra_delay_s": _f(m.extra_delay_s),
                         "loss_probability": _f(m.loss_probability), "blackout": bool(m.blackout)},
             log_time_ns(m.time_s))]


def from_event(m) -> list[Item]:
    t = log_time_ns(m.time_s)
    ev = {"time_s": _f(m.time_s), "source": str(m.source), "kind": str(m.kind), "name": str(m.name),
          "detail": str(m.detail)}
    sec, nsec = divmod(t, 1_000_000_000)
    level = LOG_LEVEL_WARNING if ev["kind"] in WARNING_KINDS else LOG_LEVEL_INFO
    text = f"{ev['kind']} {ev['name']}" + (f": {ev['detail']}" if ev["detail"] else "")
    log = {"timestamp": {"sec": sec, "nsec": nsec}, "level": level, "message": text, "name": ev["source"],
           "file": "", "line": 0}
    return [(CH_EVENTS, ev, t), (CH_LOG, log, t)]


def converters(realtime: bool) -> dict[str, Callable[[object], list[Item]]]:
    """Graph topic -> converter. Delays: realtime from /plant/applied (the achieved application time);
    lockstep from /plant/setpoint (the plant applies every setpoint at its stamped time)."""
    return {TOPIC_SAMPLE: from_sample, (TOPIC_APPLIED if realtime else TOPIC_SETPOINT): from_setpoint,
            TOPIC_LOSS: from_loss, TOPIC_LINK_STATUS: from_status, TOPIC_EVENTS: from_event}


def channel_names(generators: Iterable[str]) -> list[str]:
    return [CH_PCC, *[ch_generator(g) for g in generators], CH_DELAY, CH_LOSS, CH_STATUS, CH_EVENTS, CH_LOG]


def schema_of(channel: str) -> dict:
    return SCHEMAS["generator"] if channel.startswith("/mgncs/generator/") else SCHEMAS[channel]


class LiveViewError(ValueError):
    """Bad live-view input (the port, the host): one line naming the option."""


def check_port(port, option: str = "--foxglove") -> int:
    try:
        p = int(port)
    except (TypeError, ValueError):
        raise LiveViewError(f"{option} {port}: the port must be an integer in 1..65535") from None
    if not 1 <= p <= 65535:
        raise LiveViewError(f"{option} {port}: the port must be in 1..65535")
    return p


def check_free(host: str, port: int, option: str = "--foxglove") -> None:
    """Fail before anything starts if the port cannot be bound (in use, or a host that is not ours)."""
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise LiveViewError(f"--foxglove-host {host!r}: not a usable address ({exc.strerror})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        # as the server will bind it (SO_REUSEADDR: a port in TIME_WAIT after a previous run is free)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise LiveViewError(f"{option} {port}: cannot listen on {host}:{port}: in use") from None
            raise LiveViewError(f"--foxglove-host {host}: cannot listen on {host}:{port}: "
                                f"{exc.strerror or exc}") from None


@dataclass
class ChannelCount:
    logged: int = 0


class LiveServer:
    """A Foxglove WebSocket server with the live view's channels. ``publish(topic, msg)`` converts and logs
    without blocking: the SDK queues per client (``message_backlog_size``) and drops the oldest data
    message when a client's queue is full, so a slow or absent viewer never stalls the caller."""

    def __init__(self, generators: Iterable[str], realtime: bool, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 name: str = "mgncs live view", backlog: int = 4096, listener=None, playback_range=None):
        import foxglove

        self.generators = list(generators)
        self.convert = converters(realtime)
        self.counts: dict[str, ChannelCount] = {c: ChannelCount() for c in channel_names(self.generators)}
        self.unknown_generators: set[str] = set()
        self.context = foxglove.Context()
        self.channels = {c: foxglove.Channel(c, schema=schema_of(c), context=self.context) for c in self.counts}
        try:
            self.server = foxglove.start_server(name=name, host=host, port=int(port), context=self.context,
                                                message_backlog_size=backlog, server_listener=listener,
                                                playback_time_range=playback_range)
        except Exception as exc:  # the SDK raises a RuntimeError on a bind failure
            raise LiveViewError(f"--foxglove {port}: cannot listen on {host}:{port}: {exc}") from None
        self.host, self.port = host, int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def topics(self) -> list[str]:
        return list(self.convert)

    def publish(self, topic: str, msg) -> None:
        conv = self.convert.get(topic)
        if conv is None:
            return
        for ch, data, t_ns in conv(msg):
            channel = self.channels.get(ch)
            if channel is None:  # a generator not in the run configuration: say so once, do not crash
                self.unknown_generators.add(ch)
                continue
            channel.log(data, log_time=t_ns)
            self.counts[ch].logged += 1

    def summary(self) -> dict:
        return {"url": self.url, "logged": {c: n.logged for c, n in self.counts.items()},
                "unknown_channels": sorted(self.unknown_generators)}

    def stop(self) -> None:
        self.server.stop()
