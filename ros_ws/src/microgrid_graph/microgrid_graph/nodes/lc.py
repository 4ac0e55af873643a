"""A local controller (LC) of one generator: reporter of its generator, and the droop conversion of
the MGC's commands into governor and AVR references (``controllers.control_law.LocalController``,
with its reactive-sharing trim, which makes the LC stateful).

    python -m microgrid_graph.nodes.lc --ros-args -r __node:=lc_G1 -p generator:=G1 \\
        -p config:=RUN/run_config.json

* /plant/sample -> Measurement(source = generator: P, Q, terminal V, rotor speed) on /field/measurement.
* /field/<generator>/command (delivered by the cyber link, stamped with its emulated delivery time):
  the LC applies its commands in simulation-time order (delivery time, then sample index), skips stale
  ones under drop_stale, updates the sharing trim with its own Q of the command's sample, and publishes
  the resulting references as a Setpoint on /plant/setpoint with applied_time_s = the delivery time.
  Lockstep: a command delivered before the next sample instant is applied once the MGC's list of the
  round's commands (/mgc/round) is known and each of them arrived or was announced lost (/link/loss),
  so no later message can overtake it; the DONE answer lists the setpoints published.
  Realtime: a command is applied when the shared clock is within ``lead_s`` of its delivery time (default:
  the plant's lead, 2.5 integration steps, plus 0.05 s, so that the setpoint reaches the plant before the
  plant integrates past its application time).
* Command timeout: at every sample the LC checks ``LocalController.check_timeout`` and reports
  entering/leaving its fallback on /run/events (and lists both instants in its summary).
* Realtime: each Measurement also carries the references the LC holds at t_k and its sharing trim
  (names ``omega_ref_pu``, ``v_ref_pu``, ``q_trim_pu``), from which a restarted MGC initialises its
  integrators (bumpless transfer).
"""

from __future__ import annotations

import math
import sys

from controllers.closed_loop import build_closed_loop
from controllers.control_law import Command, LocalController

from ..areas import area_index, networked_loop
from ..checks import DONE, check_command, check_loss, check_sync
from ..clock import default_lc_lead_s
from ..names import LINK, MGC, TOPIC_LOSS, TOPIC_MGC_ROUND, TOPIC_SETPOINT, lc_name, topic_field_command
from ..node_base import main_wrapper
from ..qos import protocol_qos
from .reporting import Reporter

# Realtime: the LC's state in its Measurement's names/values (what a restarted MGC starts from).
REFERENCE_NAMES = ("omega_ref_pu", "v_ref_pu", "q_trim_pu")


class LcNode(Reporter):
    def __init__(self):
        # The node name follows the generator unless remapped (-r __node:=...).
        gen = _generator_from_args()
        super().__init__(lc_name(gen) if gen else "lc")
        gen = self.node.declare_parameter("generator", gen or "").value
        if gen not in self.cfg.generators:
            raise SystemExit(f"{self.name}: parameter generator must be one of {self.cfg.generators} (got {gen!r})")
        self.lead_s = float(self.node.declare_parameter("lead_s", default_lc_lead_s(self.cfg.scenario.dt_s)).value)
        self.generator = self.source = gen
        sc = self.cfg.scenario
        area = area_index(self)  # networked microgrids: calibrated on its own microgrid's operating point
        params = (build_closed_loop(sc.case, sc.loads, plant_model=sc.plant_model).params if area is None
                  else networked_loop(sc).params[area])
        self.i = params.generators.index(gen)
        self.reorder = self.cfg.phases[0].reorder  # as the offline simulator: the first phase's policy
        self.lc = LocalController(params, gen, self.cfg.lc_timeout_s, self.cfg.phases[0].h_s,
                                  self.cfg.scenario.envelope)
        from microgrid_interfaces.msg import Command as CommandMsg
        from microgrid_interfaces.msg import LossNotice, Setpoint, SyncStep

        self._Setpoint = Setpoint
        q = protocol_qos()
        ch = self.channels
        self.pub_setpoint = ch.publisher(Setpoint, TOPIC_SETPOINT, q)
        ch.subscription(CommandMsg, topic_field_command(gen), self._on_command_msg, q, senders=[LINK],
                        check=check_command(self.cfg.generators, target=gen, delivered=True))
        ch.subscription(SyncStep, TOPIC_MGC_ROUND, self._on_round_msg, q, senders=[MGC],
                        check=check_sync(self.cfg.participants, self.cfg.generators, (DONE,)))
        ch.subscription(LossNotice, TOPIC_LOSS, self._on_loss_msg, q, senders=[LINK],
                        check=check_loss(self.cfg.sources, self.cfg.generators))
        self.q_sampled: dict[int, float] = {}         # own Q of each sample (for the sharing trim)
        self.arrived: dict[int, object] = {}          # commands received, by sample index
        self.lost: set[int] = set()                   # sample indices of my commands the link lost
        self.rounds: dict[int, list[int]] = {}        # step -> sample indices of my commands issued in it
        self.pending: list[tuple[float, int, object]] = []  # (delivery, k, msg) not applied yet
        self._finalized = -1                          # last step whose commands are all applied
        self._published: list[tuple[int, str]] = []   # setpoints published since the last DONE
        self.counters = {"commands": 0, "applied": 0, "stale_commands": 0, "lost_commands": 0,
                         "fallback_entries": 0}
        self._fallback = False
        self._last_applied_t = -1.0
        self.fallbacks: list[dict] = []  # each fallback: entry and exit (simulation s)
        if self.cfg.clock_mode == "realtime":
            plain = self._Measurement

            def with_references(**fields):
                w, v = self.lc.references
                return plain(**fields, names=list(REFERENCE_NAMES), values=[float(w), float(v), float(self.lc.q_trim)])

            self._Measurement = with_references

    # --- reporter side --------------------------------------------------------------------------
    def measurement_values(self, s):
        i = self.i
        self.q_sampled[int(s.sample_index)] = float(s.q_pu[i])
        return float(s.p_pu[i]), float(s.q_pu[i]), float(s.v_pu[i]), float(s.omega_pu[i])

    def ready_for_done(self, k: int) -> bool:
        if self.clock.mode == "realtime":
            return True
        self._finalize_rounds()
        return self._finalized >= k

    def done_fields(self, k: int) -> dict:
        pub, self._published = self._published, []
        return {"command_samples": [p[0] for p in pub], "command_targets": [p[1] for p in pub]}

    def after_sample(self, s) -> None:
        """Command timeout at t_k (counted as the offline simulator counts: an entry when the timeout
        holds at a sample and did not hold at the previous one)."""
        t_k = float(s.time_s)
        if self.lc.check_timeout(t_k) and not self._fallback:
            self.counters["fallback_entries"] += 1
            since = self.lc.last_command_time_s or 0.0
            self.fallbacks.append({"enter_s": t_k, "last_command_s": self.lc.last_command_time_s,
                                   "exit_s": None, "exit_sample": None})
            self.event(self.pub_events, t_k, "fallback", "enter",
                       f"no command for {t_k - since:.3f} s (timeout {self.lc.command_timeout_s:g} s): "
                       "holding the last references")
        self._fallback = self.lc.fallback
        self.q_sampled.pop(int(s.sample_index) - 1000, None)  # one sample in, one out: a bounded book

    # --- commands ---------------------------------------------------------------------------------
    def _on_command_msg(self, msg) -> None:
        self.touch()
        if msg.target != self.generator:
            return
        k = int(msg.sample_index)
        self.counters["commands"] += 1
        self.arrived[k] = msg
        self.pending.append((float(msg.delivered_time_s), k, msg))
        self._progress()

    def _on_loss_msg(self, msg) -> None:
        if msg.leg == "down" and msg.endpoint == self.generator:
            self.lost.add(int(msg.sample_index))
            self.counters["lost_commands"] += 1
            self._progress()

    def _on_round_msg(self, msg) -> None:
        if msg.participant != MGC:
            return
        self.rounds[int(msg.step_index)] = [int(k) for k, g in zip(msg.command_samples, msg.command_targets,
                                                                    strict=True) if g == self.generator]
        self._progress()

    def _progress(self) -> None:
        if self.clock.mode == "realtime":
            self._apply_due(self.clock.now() + self.lead_s)
        else:
            self._finalize_rounds()
            self._advance()

    def poll(self) -> None:
        super().poll()
        if self.clock.mode == "realtime":
            self._apply_due(self.clock.now() + self.lead_s)

    def next_wakeup_s(self) -> float:
        base = super().next_wakeup_s()
        if self.clock.mode != "realtime" or not self.pending or not self.clock.known:
            return base
        t_next = min(p[0] for p in self.pending) - self.lead_s
        return max(0.0, min(base, self.clock.wall_until(t_next)))

    def _finalize_rounds(self) -> None:
        """Lockstep: apply every command that can no longer be overtaken."""
        while True:
            r = self._finalized + 1
            step, mine = self.steps.get(r), self.rounds.get(r)
            if step is None or mine is None or any(k not in self.arrived and k not in self.lost for k in mine):
                return
            if step.final:
                self._apply_due(self.cfg.scenario.duration_s)
            else:
                self._apply_due(float(step.next_time_s))
            for k in mine:
                self.arrived.pop(k, None)
                self.lost.discard(k)
            del self.rounds[r]
            self._finalized = r

    def _apply_due(self, t_until: float) -> None:
        """Apply the pending commands delivered up to t_until, in the offline simulator's order."""
        due = [p for p in self.pending if p[0] <= t_until]
        if not due:
            return
        self.pending = [p for p in self.pending if p[0] > t_until]
        phases = self.cfg.phases
        for t_app, k, msg in sorted(due, key=lambda p: (p[0], p[1])):
            if self.reorder == "drop_stale" and k <= self.lc.last_sample_index:
                # Not applied; announced all the same, because the offline simulator integrates the plant
                # up to the arrival of every delivered command, stale or not.
                self.counters["stale_commands"] += 1
                w, v = self.lc.references
                self.pub_setpoint.publish(self._Setpoint(
                    sample_index=k, generator=self.generator, applied_time_s=t_app,
                    sampled_time_s=msg.sampled_time_s, scheduled_time_s=t_app, configured_delay_s=math.nan,
                    omega_ref_pu=w, v_ref_pu=v, fallback=self.lc.fallback, stale=True))
                self._published.append((k, self.generator))
                continue
            was = self.lc.fallback
            self.lc.set_period(phases[self.cfg.phase_index_at(t_app)].h_s)
            cmd = Command(k, msg.target, msg.p_des_pu, msg.q_des_pu, msg.delta_f_pu, msg.delta_v_pu)
            w, v = self.lc.apply(cmd, t_app, self.q_sampled.get(k))
            configured = (msg.scheduled_time_s - msg.sampled_time_s) + (msg.delivered_time_s - msg.sent_time_s)
            self.pub_setpoint.publish(self._Setpoint(
                sample_index=k, generator=self.generator, applied_time_s=t_app, sampled_time_s=msg.sampled_time_s,
                scheduled_time_s=t_app, configured_delay_s=float(configured), omega_ref_pu=w, v_ref_pu=v,
                fallback=False))
            self._published.append((k, self.generator))
            self.counters["applied"] += 1
            if was:
                if self.fallbacks and self.fallbacks[-1]["exit_s"] is None:
                    self.fallbacks[-1].update({"exit_s": t_app, "exit_sample": k})
                self.event(self.pub_events, t_app, "fallback", "exit", f"command of sample {k} applied")

    def on_end(self, msg) -> None:
        self.write_summary({"generator": self.generator, "reports": self.reports, **self.counters,
                            "fallback_at_end": self._fallback, "fallbacks": self.fallbacks,
                            "q_trim": self.lc.q_trim,
                            "end_status": self.end_status})


def _generator_from_args() -> str | None:
    """generator:=X from the command line, to name the node before the parameter can be read."""
    argv = sys.argv
    for i, a in enumerate(argv):
        if a == "-p" and i + 1 < len(argv) and argv[i + 1].startswith("generator:="):
            return argv[i + 1].split(":=", 1)[1]
    return None


def main(argv: list[str] | None = None) -> int:
    return main_wrapper(LcNode, argv)


if __name__ == "__main__":
    sys.exit(main())
