"""The cyber link node: the network between the field and the MGC (``controllers.network_model``).

    python -m microgrid_graph.nodes.cyber_link --ros-args -p config:=RUN/run_config.json

Every message gets, from its leg's ``Leg.transit(sent_time_s)``, an emulated delivery time on the
SIMULATION clock, or is lost; it is forwarded at once (wall clock) with delivered_time_s stamped, or a
LossNotice is published (nothing disappears silently). Legs: up/<source> for the reports (PCC, G1..)
and down/<generator> for the commands, each with its own random stream (seeded by the scenario).
The scenario's cyber phases reconfigure the legs at their start times (in simulation time).

Run-time parameters (validated; a refusal names the parameter and the reason):
  up.delay_kind, up.delay_s, up.delay_std_s, up.delay_min_s, up.delay_max_s, up.jitter_s,
  up.loss_probability, and the same for down.*   -- the leg's LegConfig (DoS windows stay as scheduled)
  blackout_until_s  every message sent before this simulation time is lost (0: none)
  blackout_leg      up | down | both (default both)
  injection_until_s at this simulation time the injected leg settings revert to the scenario's (-1: never)
  status_period_s   LinkStatus period on the wall clock (default 1.0)

They are set through the parameter services or, without joining the domain, through RUN/control.sock
(``microgrid_graph.control_socket``, what `mgncs inject --run RUN` uses): both end in
``set_parameters_atomically`` on this node's thread.
"""

from __future__ import annotations

import heapq
import math
import sys

import numpy as np

from controllers.network_model import DELAY_KINDS, CyberLink
from controllers.networked_loop import area_seed

from ..areas import area_index
from ..checks import check_command, check_measurement
from ..control_socket import ControlServer, socket_path
from ..names import (
    LINK,
    MGC,
    PCC_REPORTER,
    TOPIC_FIELD_MEASUREMENT,
    TOPIC_LINK_STATUS,
    TOPIC_LOSS,
    TOPIC_MGC_COMMAND,
    TOPIC_MGC_MEASUREMENT,
    lc_name,
    topic_field_command,
)
from ..node_base import main_wrapper
from ..participant import Participant
from ..qos import protocol_qos, status_qos

LEG_PARAMS = ("delay_kind", "delay_s", "delay_std_s", "delay_min_s", "delay_max_s", "jitter_s", "loss_probability")
LEGS = ("up", "down")


class CyberLinkNode(Participant):
    def __init__(self):
        super().__init__(LINK)
        from rcl_interfaces.msg import ParameterDescriptor

        from microgrid_interfaces.msg import Command, LinkStatus, LossNotice, Measurement

        self._LossNotice, self._LinkStatus = LossNotice, LinkStatus
        sc = self.cfg.scenario
        area = area_index(self)  # networked microgrids: each microgrid's link has its own random streams
        self.seed = sc.seed if area is None else area_seed(sc.seed, area)
        self.phase_links = [ph.link(self.seed) for ph in self.cfg.phases]
        self.link = CyberLink(self.phase_links[0], self.cfg.sources)
        self._phase = 0
        self.sources = self.cfg.sources
        q = protocol_qos()
        nd = self.node
        ch = self.channels
        self.pub_measurement = ch.publisher(Measurement, TOPIC_MGC_MEASUREMENT, q)
        self.pub_command = {g: ch.publisher(Command, topic_field_command(g), q) for g in self.cfg.generators}
        self.pub_loss = ch.publisher(LossNotice, TOPIC_LOSS, q)
        self.pub_status = nd.create_publisher(LinkStatus, TOPIC_LINK_STATUS, status_qos())
        reporter_of = {"PCC": PCC_REPORTER, **{g: lc_name(g) for g in self.cfg.generators}}
        measurement_ok = check_measurement(self.sources, delivered=False)

        def check_report(m):
            # a report comes from its own reporter: an LC cannot speak for another generator or the PCC
            if m.source in reporter_of and m.auth.sender_id and m.auth.sender_id != reporter_of[m.source]:
                return f"source = {m.source!r} from {m.auth.sender_id!r}"
            return measurement_ok(m)
        ch.subscription(Measurement, TOPIC_FIELD_MEASUREMENT, self._on_measurement, q,
                        senders=reporter_of.values(), check=check_report)
        ch.subscription(Command, TOPIC_MGC_COMMAND, self._on_command, q, senders=[MGC],
                        check=check_command(self.cfg.generators))

        # parameters: the legs of the first phase, then the run-time knobs
        self._internal = False
        for leg in LEGS:
            cfg = getattr(self.link.config, leg)
            for p in LEG_PARAMS:
                desc = ParameterDescriptor(description=f"{leg}link {p} (see controllers.network_model.LegConfig)")
                nd.declare_parameter(f"{leg}.{p}", getattr(cfg, p), desc)
        nd.declare_parameter("blackout_until_s", 0.0, ParameterDescriptor(
            description="messages sent before this simulation time are lost (0: no blackout)"))
        nd.declare_parameter("blackout_leg", "both", ParameterDescriptor(description="up | down | both"))
        nd.declare_parameter("injection_until_s", -1.0, ParameterDescriptor(
            description="simulation time at which injected leg settings revert to the scenario's (-1: never)"))
        period = float(nd.declare_parameter("status_period_s", 1.0).value)
        self.blackout_until_s = 0.0
        self.blackout_leg = "both"
        self.injection_until_s = -1.0
        self.injected: set[str] = set()
        self.injections: list[dict] = []
        self.lost_blackout = {"up": 0, "down": 0}
        self.lost_by_reason = {"random": 0, "dos": 0, "blackout": 0}
        self._in_flight: dict[str, list[float]] = {"up": [], "down": []}
        self._last_t = 0.0
        self._up_seen: dict[int, int] = {}
        self._done = -1
        self.arrival_lateness: list[float] = []  # realtime: arrival - sent time of each report
        nd.add_on_set_parameters_callback(self._on_set_parameters)
        if period > 0:
            nd.create_timer(period, self.publish_status)
        self.control = None
        if self.output_dir is not None:
            try:
                self.control = ControlServer(socket_path(self.output_dir))
            except OSError as exc:
                self.log.warning(f"no control socket in {self.output_dir} ({exc}): `mgncs inject --run` "
                                 "falls back to the parameter services")

    # --- control socket -------------------------------------------------------------------------------
    def poll(self) -> None:
        if self.control is not None:
            self.control.serve_pending(self._on_control)

    def _on_control(self, req: dict) -> dict:
        """A request from RUN/control.sock, on this node's thread (see control_socket)."""
        from rclpy.parameter import Parameter

        op = req.get("op")
        if op == "get":
            names = req.get("names")
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                return {"ok": False, "error": "get: names must be a list of parameter names"}
            missing = [n for n in names if not self.node.has_parameter(n)]
            if missing:
                return {"ok": False, "error": f"node {self.name} has no parameter {missing[0]!r}"}
            return {"ok": True, "values": {n: self.node.get_parameter(n).value for n in names}}
        if op == "set":
            values = req.get("values")
            if not isinstance(values, dict) or not values:
                return {"ok": False, "error": "set: values must be a non-empty object {name: value}"}
            try:
                params = [Parameter(n, value=v) for n, v in values.items()]
            except TypeError as exc:
                return {"ok": False, "error": f"set: {exc}"}
            # what the parameter service does: undeclared names are refused, the callback validates
            undeclared = [p.name for p in params if not self.node.has_parameter(p.name)]
            if undeclared:
                return {"ok": True, "successful": False, "reason": f"{undeclared[0]}: parameter not declared"}
            res = self.node.set_parameters_atomically(params)
            return {"ok": True, "successful": bool(res.successful), "reason": res.reason}
        if op == "sim_time":
            if not self.started:
                return {"ok": False, "error": "the run has not started (no step yet)"}
            return {"ok": True, "sim_time_s": float(self.clock.now())}
        return {"ok": False, "error": f"unknown op {op!r} (get, set, sim_time)"}

    # --- parameters -------------------------------------------------------------------------------
    def _on_set_parameters(self, params):
        from rcl_interfaces.msg import SetParametersResult

        if self._internal:
            return SetParametersResult(successful=True)
        changes: dict[str, dict] = {"up": {}, "down": {}}
        other = {}
        for p in params:
            name, value = p.name, p.value
            if "." in name and name.split(".", 1)[0] in LEGS:
                leg, field = name.split(".", 1)
                if field not in LEG_PARAMS:
                    return SetParametersResult(successful=False, reason=f"{name}: unknown leg parameter")
                if field == "delay_kind":
                    if value not in DELAY_KINDS:
                        return SetParametersResult(
                            successful=False, reason=f"{name}: must be one of {', '.join(DELAY_KINDS)} (got {value!r})")
                elif not isinstance(value, float):
                    return SetParametersResult(successful=False, reason=f"{name}: expected a number (double)")
                changes[leg][field] = value
            elif name in ("blackout_until_s", "injection_until_s"):
                if not isinstance(value, float) or math.isnan(value):
                    return SetParametersResult(successful=False, reason=f"{name}: expected a number (double)")
                if name == "blackout_until_s" and value < 0:
                    return SetParametersResult(successful=False, reason=f"{name}: must be >= 0 (got {value})")
                other[name] = value
            elif name == "blackout_leg":
                if value not in ("up", "down", "both"):
                    return SetParametersResult(successful=False,
                                               reason=f"{name}: must be up, down or both (got {value!r})")
                other[name] = value
            elif name == "status_period_s":
                return SetParametersResult(successful=False, reason=f"{name}: read-only after start")
            # anything else (e.g. use_sim_time) is left to rclpy
        new_cfg = {}
        for leg in LEGS:
            if changes[leg]:
                try:
                    new_cfg[leg] = getattr(self.link.config, leg).with_changes(**changes[leg])
                except ValueError as exc:
                    bad = next(iter(changes[leg]))
                    for f in changes[leg]:
                        if f in str(exc):
                            bad = f
                    return SetParametersResult(successful=False, reason=f"{leg}.{bad}: {exc}")
        t = self._last_t
        for leg, cfg in new_cfg.items():
            self.link.reconfigure(leg, cfg)
            self.injected.add(leg)
        if "blackout_until_s" in other:
            self.blackout_until_s = other["blackout_until_s"]
        if "blackout_leg" in other:
            self.blackout_leg = other["blackout_leg"]
        if "injection_until_s" in other:
            self.injection_until_s = other["injection_until_s"]
        desc = ", ".join(f"{p.name}={p.value}" for p in params)
        self.injections.append({"t_s": t, "set": {p.name: p.value for p in params}})
        self.log.info(f"injection at t = {t:.3f} s: {desc}")
        self.event(self.pub_events, t, "injection", "set_parameters", desc)
        return SetParametersResult(successful=True)

    def _set_internal(self, values: dict) -> None:
        from rclpy.parameter import Parameter

        self._internal = True
        try:
            self.node.set_parameters([Parameter(n, value=v) for n, v in values.items()])
        finally:
            self._internal = False

    def _reflect(self, legs=LEGS) -> None:
        vals = {}
        for leg in legs:
            cfg = getattr(self.link.config, leg)
            vals.update({f"{leg}.{p}": getattr(cfg, p) for p in LEG_PARAMS})
        self._set_internal(vals)

    # --- time-driven changes ----------------------------------------------------------------------
    def _at(self, t: float) -> None:
        """Everything scheduled up to simulation time t: cyber phases, end of an injection."""
        self._last_t = max(self._last_t, t)
        phases = self.cfg.phases
        while self._phase + 1 < len(phases) and phases[self._phase + 1].start_s <= t:
            self._phase += 1
            lk = self.phase_links[self._phase]
            self.link.reconfigure("up", lk.up)
            self.link.reconfigure("down", lk.down)
            self.injected.clear()
            self._reflect()
            self.event(self.pub_events, phases[self._phase].start_s, "phase", f"phase {self._phase}",
                       "cyber link reconfigured from the scenario")
        if self.injection_until_s >= 0 and t >= self.injection_until_s:
            lk = self.phase_links[self._phase]
            for leg in sorted(self.injected):
                self.link.reconfigure(leg, getattr(lk, leg))
            self._reflect(sorted(self.injected))
            self.event(self.pub_events, self.injection_until_s, "injection", "revert",
                       f"legs {sorted(self.injected)} back to the scenario's settings")
            self.injected.clear()
            self.injection_until_s = -1.0
            self._set_internal({"injection_until_s": -1.0})

    def _transit(self, direction: str, endpoint: str, t_send: float):
        """(delivery time or None, loss reason)."""
        leg = getattr(self.link, direction)[endpoint]
        dos_before = leg.stats.lost_dos
        t_del = leg.transit(t_send)
        if t_del is None:
            reason = "dos" if leg.stats.lost_dos > dos_before else "random"
        elif t_send < self.blackout_until_s and self.blackout_leg in (direction, "both"):
            # The draw happened (the random stream stays aligned); the outcome is overridden.
            leg.stats.delivered -= 1
            leg.stats.delays_s.pop()
            leg.stats.lost += 1
            self.lost_blackout[direction] += 1
            t_del, reason = None, "blackout"
        else:
            reason = ""
            heapq.heappush(self._in_flight[direction], t_del)
        if t_del is None:
            self.lost_by_reason[reason] += 1
        return t_del, reason

    # --- messages ---------------------------------------------------------------------------------
    def _on_measurement(self, msg) -> None:
        if self.clock.mode == "realtime" and self.clock.known:
            self.arrival_lateness.append(self.clock.now() - float(msg.sent_time_s))
        self._forward("up", msg.source, msg, self.pub_measurement)
        k = int(msg.sample_index)
        self._up_seen[k] = self._up_seen.get(k, 0) + 1
        self._send_dones()

    def _on_command(self, msg) -> None:
        self._forward("down", msg.target, msg, self.pub_command[msg.target])

    def _forward(self, direction: str, endpoint: str, msg, pub) -> None:
        """Through the leg: delivered with its emulated delivery time stamped, or a LossNotice."""
        self.touch()
        t = float(msg.sent_time_s)
        self._at(t)
        t_del, reason = self._transit(direction, endpoint, t)
        if t_del is None:
            self.pub_loss.publish(self._LossNotice(leg=direction, endpoint=endpoint, sample_index=msg.sample_index,
                                                   sampled_time_s=msg.sampled_time_s, sent_time_s=t, reason=reason))
        else:
            msg.delivered_time_s = t_del
            pub.publish(msg)

    def on_step(self, msg) -> None:
        self._send_dones()

    def critical_time_s(self) -> float | None:
        step = self.steps.get(self._done + 1)  # the sample whose reports are still to pass
        return None if step is None else float(step.time_s)

    def _send_dones(self) -> None:
        """DONE for step k once every report of sample k went through the link."""
        n = len(self.sources)
        while (self._done + 1) in self.steps and self._up_seen.get(self._done + 1, 0) >= n:
            k = self._done + 1
            step = self.steps.pop(k)
            self._up_seen.pop(k, None)
            self.send_done(k, step.time_s)
            self._done = k

    # --- status -----------------------------------------------------------------------------------
    def publish_status(self) -> None:
        now = self.clock.now() if self.clock.mode == "realtime" else self._last_t
        for fl in self._in_flight.values():
            while fl and fl[0] <= now:
                heapq.heappop(fl)
        lk = self.phase_links[self._phase]
        for leg in LEGS:
            legs = getattr(self.link, leg).values()
            cfg = getattr(self.link.config, leg)
            delays = np.concatenate([np.asarray(lg.stats.delays_s) for lg in legs])
            extra = max(0.0, cfg.nominal_delay_s - getattr(lk, leg).nominal_delay_s)
            extra += sum(w.extra_delay_s for w in cfg.dos if w.active(now) and not w.loss)
            blackout = (now < self.blackout_until_s and self.blackout_leg in (leg, "both")) or any(
                w.loss and w.active(now) for w in cfg.dos)
            self.pub_status.publish(self._LinkStatus(
                leg=leg, time_s=float(now), delivered=sum(lg.stats.delivered for lg in legs),
                lost=sum(lg.stats.lost for lg in legs),
                in_flight=len(self._in_flight[leg]),
                delay_mean_s=float(delays.mean()) if delays.size else math.nan,
                delay_p99_s=float(np.percentile(delays, 99)) if delays.size else math.nan,
                extra_delay_s=float(extra), loss_probability=float(cfg.loss_probability), blackout=bool(blackout)))

    def on_end(self, msg) -> None:
        if self.control is not None:
            self.control.close()
        try:
            self.publish_status()
        except Exception:  # noqa: BLE001 - stopped by a signal: the context is already shut down
            pass
        late = sorted(self.arrival_lateness)
        self.write_summary({"report_arrival_lateness_s": {
                                "count": len(late), "p50": late[len(late) // 2] if late else None,
                                "p99": late[int(0.99 * (len(late) - 1))] if late else None,
                                "max": late[-1] if late else None},
                            "stats": self.link.stats(), "lost_by_reason": self.lost_by_reason,
                            "lost_blackout": self.lost_blackout, "injections": self.injections,
                            "phase": self._phase, "end_status": self.end_status})


def main(argv: list[str] | None = None) -> int:
    return main_wrapper(CyberLinkNode, argv)


if __name__ == "__main__":
    sys.exit(main())
