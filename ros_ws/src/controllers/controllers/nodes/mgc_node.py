"""The microgrid controller (MGC) node: discrete PI regulation and dispatch on each sample set
(``controllers.control_law.MicrogridController``), one Command per generator.

    python -m controllers.nodes.mgc_node --ros-args -p config:=RUN/run_config.json

Reports arrive from the cyber link (/mgc/measurement, each stamped with its emulated delivery time) or
are announced lost (/link/loss). The MGC takes them in simulation-time order, as the offline simulator
does: a sample set is computed when its last report is delivered, or at the deadline (scenario
``mgc.deadline_s``, default one period) with the last values of the missing reporters; reports of a
sample older than the last computed one are stale. Commands go to /mgc/command with
sent_time_s = the compute instant.

Lockstep: step k is handled once the plant announced it and every report of sample k has an outcome;
then every event before the next sample's reports (or, at the last sample, up to the end of the run) is
processed, and the DONE answer lists the commands issued. Realtime: events are processed when the shared
clock reaches them; a report that arrives after its stamped delivery is used on arrival.
"""

from __future__ import annotations

import heapq
import math
import sys

from sim_plant.nodes.protocol import (
    MGC,
    NAN,
    TOPIC_LOSS,
    TOPIC_MGC_COMMAND,
    TOPIC_MGC_MEASUREMENT,
    TOPIC_MGC_ROUND,
    Participant,
    RunConfig,
    control_setup,
    main_wrapper,
    protocol_qos,
)

from ..control_law import ControlParams, MicrogridController

REPORT, DEADLINE = 5, 6  # the offline simulator's priorities of these events


class MgcCore:
    """The MGC's handling of reports, deadlines and sample sets, without ROS.

    The rules are those of the offline simulator (analysis.hybrid.HybridSimulation._on_report,
    _on_deadline and _compute), which the dependency direction (analysis -> controllers) keeps out of
    reach; the event keys (time, priority, sample, source) reproduce its order of simultaneous events.
    """

    def __init__(self, cfg: RunConfig, params: ControlParams):
        sc = cfg.scenario
        self.cfg = cfg
        self.sources = cfg.sources
        self.gens = list(params.generators)
        self.mgc = MicrogridController(params, cfg.phases[0]["h_s"])
        self.deadline_s = sc.get("mgc_deadline_s")
        self.perturbations = [(p["at_s"], p["delta_f_pu"], p["delta_v_pu"]) for p in sc.get("perturbations", [])]
        self.perturbations.sort(key=lambda p: p[0])  # stable: same-time perturbations keep their order
        self._pert = 0
        self.heap: list = []
        self.sample_time: dict[int, float] = {}
        self._pending: dict[int, dict[str, tuple]] = {}
        self._sched: dict[int, float] = {}
        self._latest: dict[str, tuple[int, tuple]] = {}
        self._last_computed = -1
        self.counters = {"stale_reports": 0, "incomplete_samples": 0, "computed_samples": 0, "reports": 0,
                         "lost_reports": 0, "late_events": 0}
        self.computed: list[tuple[int, float, bool]] = []

    def add_sample(self, k: int, t_k: float, h_s: float) -> None:
        self.sample_time[k] = t_k
        deadline = self.deadline_s if self.deadline_s is not None else h_s
        heapq.heappush(self.heap, (t_k + deadline, DEADLINE, k, 0, None))

    def add_report(self, k: int, src: str, vals: tuple[float, float], t_delivered: float, lateness_s: float) -> None:
        """A report of sample k delivered at t (emulated); lateness = its sent - sampled time."""
        self.counters["reports"] += 1
        heapq.heappush(self.heap, (t_delivered, REPORT, k, self.sources.index(src), (src, vals, lateness_s)))

    def process(self, until_key: tuple | None = None, until_t: float | None = None, now: float | None = None):
        """Handle queued events with key < until_key (lockstep) or time <= until_t (realtime, the
        compute instant is then max(event time, now)). Returns [(t_c, scheduled, k, t_k, [Command])]."""
        out = []
        while self.heap:
            e = self.heap[0]
            if until_key is not None and e[:3] >= until_key:
                break
            if until_t is not None and e[0] > until_t:
                break
            t, prio, k, _, payload = heapq.heappop(self.heap)
            t_c = t if now is None else max(t, now)
            if t_c > t:
                self.counters["late_events"] += 1
            while self._pert < len(self.perturbations) and self.perturbations[self._pert][0] <= t:
                _, dfp, dvp = self.perturbations[self._pert]
                self.mgc.int_f += dfp
                self.mgc.int_v += dvp
                self._pert += 1
            if prio == REPORT:
                src, vals, lateness = payload
                res = self._on_report(t_c, k, src, vals, t - lateness)
            else:
                res = self._on_deadline(t_c, k, t)
            if res is not None:
                out.append(res)
        return out

    def _on_report(self, t: float, k: int, src: str, vals, scheduled: float):
        last = self._latest.get(src)
        if last is None or k > last[0]:
            self._latest[src] = (k, vals)
        if k <= self._last_computed:
            self.counters["stale_reports"] += 1
            return None
        self._pending.setdefault(k, {})[src] = vals
        self._sched[k] = max(self._sched.get(k, -math.inf), scheduled)
        if len(self._pending[k]) == len(self.sources):
            return self._compute(t, k, True, self._sched[k])
        return None

    def _on_deadline(self, t: float, k: int, t_deadline: float):
        if k > self._last_computed and k in self._pending:
            self.counters["incomplete_samples"] += 1
            return self._compute(t, k, False, t_deadline)
        return None

    def _compute(self, t: float, k: int, complete: bool, scheduled: float):
        have = self._pending.pop(k, {})
        self._sched.pop(k, None)
        vals = {src: have.get(src, self._latest.get(src, (None, None))[1]) for src in self.sources}
        if any(v is None for v in vals.values()):
            return None  # a reporter has never been heard from: nothing sensible to compute
        for old in [j for j in self._pending if j < k]:
            del self._pending[old]
            self._sched.pop(old, None)
        self._last_computed = k
        self.computed.append((k, t, complete))
        self.counters["computed_samples"] += 1
        # The reporting period in force at the compute instant (the offline simulator sets it at the
        # start of each cyber phase, before any report of that instant).
        self.mgc.set_period(self.cfg.phases[self.cfg.phase_index_at(t)]["h_s"])
        f, v = vals["PCC"]
        p = [vals[g][0] for g in self.gens]
        q = [vals[g][1] for g in self.gens]
        return t, scheduled, k, self.sample_time.get(k, NAN), self.mgc.step(k, f, v, p, q)


class MgcNode(Participant):
    def __init__(self):
        super().__init__(MGC)
        from microgrid_interfaces.msg import Command, LossNotice, Measurement

        self._Command = Command
        _, _, _, params = control_setup(self.cfg)
        self.core = MgcCore(self.cfg, params)
        self.sources = self.cfg.sources
        q = protocol_qos()
        self.pub_command = self.node.create_publisher(Command, TOPIC_MGC_COMMAND, q)
        # The DONE answer also goes to the LCs: its list tells each LC which commands of the round to
        # wait for before applying any (so that none can be overtaken).
        self.pub_round = self.node.create_publisher(self._SyncStep, TOPIC_MGC_ROUND, q)
        self.node.create_subscription(Measurement, TOPIC_MGC_MEASUREMENT, self._on_measurement, q)
        self.node.create_subscription(LossNotice, TOPIC_LOSS, self._on_loss, q)
        self.duration = float(self.cfg.scenario["duration_s"])
        self.outcomes: dict[int, dict[str, object]] = {}
        self.next_round = 0
        self._issued: list[tuple[int, str]] = []  # realtime: commands since the last DONE
        self.arrival_lateness: list[float] = []  # realtime: arrival - stamped delivery of each report

    def _on_measurement(self, msg) -> None:
        self.touch()
        k = int(msg.sample_index)
        self.outcomes.setdefault(k, {})[msg.source] = msg
        if self.clock.mode == "realtime":
            self.arrival_lateness.append(self.clock.now() - msg.delivered_time_s)
            self._add_report(msg)

    def _on_loss(self, msg) -> None:
        if msg.leg != "up":
            return
        self.touch()
        self.core.counters["lost_reports"] += 1
        self.outcomes.setdefault(int(msg.sample_index), {})[msg.endpoint] = None

    def _add_report(self, msg) -> None:
        vals = (msg.f_pu, msg.v_pu) if msg.source == "PCC" else (msg.p_pu, msg.q_pu)
        self.core.add_report(int(msg.sample_index), msg.source, vals, msg.delivered_time_s,
                             msg.sent_time_s - msg.sampled_time_s)

    def on_step(self, msg) -> None:
        if self.clock.mode == "realtime":
            self.core.add_sample(int(msg.step_index), msg.time_s, msg.h_s)

    def poll(self) -> None:
        if self.clock.mode == "realtime":
            self._poll_realtime()
            return
        while True:
            k = self.next_round
            step = self.steps.get(k)
            got = self.outcomes.get(k)
            if step is None or got is None or len(got) < len(self.sources):
                return
            self.core.add_sample(k, step.time_s, step.h_s)
            for src in self.sources:
                if got[src] is not None:
                    self._add_report(got[src])
            if step.final:
                key = (self.duration, 9, -1)  # everything up to the end of the run
            else:
                key = (step.next_time_s, REPORT, k + 1)  # before the next sample's first report
            issued = self._publish(self.core.process(until_key=key))
            del self.outcomes[k]
            del self.steps[k]
            msg = self.send_done(k, step.time_s, command_samples=[c[0] for c in issued],
                                 command_targets=[c[1] for c in issued])
            self.pub_round.publish(msg)
            self.next_round = k + 1

    def _poll_realtime(self) -> None:
        now = self.clock.now()
        self._issued += self._publish(self.core.process(until_t=now, now=now))
        for k in sorted(self.outcomes):
            if k in self.steps and len(self.outcomes[k]) >= len(self.sources):
                step = self.steps.pop(k)
                del self.outcomes[k]
                msg = self.send_done(k, step.time_s, command_samples=[c[0] for c in self._issued],
                                     command_targets=[c[1] for c in self._issued])
                self.pub_round.publish(msg)
                self._issued = []

    def critical_time_s(self) -> float | None:
        # realtime: a step stays in self.steps until every report of it has arrived (or was lost)
        return float(self.steps[min(self.steps)].time_s) if self.steps else None

    def next_wakeup_s(self) -> float:
        if self.clock.mode != "realtime" or not self.core.heap:
            return 0.1
        return max(0.0, min(0.1, self.clock.wall_until(self.core.heap[0][0])))

    def _publish(self, computes) -> list[tuple[int, str]]:
        issued = []
        Command = self._Command
        for t_c, scheduled, k, t_k, cmds in computes:
            for c in cmds:
                self.pub_command.publish(Command(
                    sample_index=k, target=c.generator, sampled_time_s=float(t_k), sent_time_s=float(t_c),
                    delivered_time_s=NAN, applied_time_s=NAN, scheduled_time_s=float(scheduled),
                    p_des_pu=float(c.p_des_pu), q_des_pu=float(c.q_des_pu), delta_f_pu=float(c.delta_f_pu),
                    delta_v_pu=float(c.delta_v_pu)))
                issued.append((k, c.generator))
        return issued

    def on_end(self, msg) -> None:
        late = sorted(self.arrival_lateness)
        self.write_summary({"counters": self.core.counters, "computed": self.core.computed,
                            "report_arrival_lateness_s": {
                                "count": len(late), "p50": late[len(late) // 2] if late else None,
                                "p99": late[int(0.99 * (len(late) - 1))] if late else None,
                                "max": late[-1] if late else None},
                            "integrators": [self.core.mgc.int_f, self.core.mgc.int_v], "end_status": self.end_status})


def main(argv: list[str] | None = None) -> int:
    return main_wrapper(MgcNode, argv)


if __name__ == "__main__":
    sys.exit(main())
