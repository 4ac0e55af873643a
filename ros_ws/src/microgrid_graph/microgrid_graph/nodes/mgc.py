"""The microgrid controller (MGC) node: discrete PI regulation and dispatch on each sample set
(``controllers.control_law.MicrogridController``), one Command per generator.

    python -m microgrid_graph.nodes.mgc --ros-args -p config:=RUN/run_config.json

Reports arrive from the cyber link (/mgc/measurement, each stamped with its emulated delivery time) or
are announced lost (/link/loss). The MGC takes them in simulation-time order with the offline
simulator's rules (``controllers.sample_sets``: complete sets, deadlines, stale reports). Commands go
to /mgc/command with sent_time_s = the compute instant.

Lockstep: step k is handled once the plant announced it and every report of sample k has an outcome;
then every event before the next sample's reports (or, at the last sample, up to the end of the run) is
processed, and the DONE answer lists the commands issued. Realtime: events are processed when the shared
clock reaches them; a report that arrives after its stamped delivery is used on arrival.

Realtime restart (``mgncs run --respawn mgc``): an MGC that joins a running graph (the launcher's
respawn flag, or the clock past its first STEP) does not replay the history the transient-local
protocol topics hand it: STEPs, reports and loss notices of samples before its join time are ignored,
and it starts at the next sample. Its integrators are initialised at its first sample set from the
references the LCs report holding (the Measurement's ``omega_ref_pu``, ``v_ref_pu``, ``q_trim_pu``:
``MicrogridController.init_from_references``), so that its first command leaves them where they are
(bumpless transfer). A fresh MGC (step 0 first) behaves as before.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys

import numpy as np

from controllers.closed_loop import build_closed_loop
from controllers.control_law import MicrogridController, TieBiasController
from controllers.sample_sets import REPORT, SampleSets

from ..areas import area_index, networked_loop
from ..checks import check_loss, check_measurement
from ..launcher import RESPAWN_ENV
from ..names import LINK, MGC, TOPIC_LOSS, TOPIC_MGC_COMMAND, TOPIC_MGC_MEASUREMENT, TOPIC_MGC_ROUND
from ..node_base import main_wrapper
from ..participant import NAN, Participant
from ..qos import protocol_qos
from .lc import REFERENCE_NAMES


class _RejoiningController(MicrogridController):
    """The restarted MGC's controller: before its first update, the integrators are set from the
    references the LCs hold (bumpless transfer)."""

    def __init__(self, node: MgcNode, params, h_s: float):
        super().__init__(params, h_s)
        self.node, self.initialised = node, False

    def step(self, k, f_pcc_pu, v_pcc_pu, p_pu, q_pu):
        if not self.initialised:
            self.initialised = True
            self.node.init_integrators(self, k, f_pcc_pu, v_pcc_pu, p_pu, q_pu)
        return super().step(k, f_pcc_pu, v_pcc_pu, p_pu, q_pu)


class MgcNode(Participant):
    def __init__(self):
        super().__init__(MGC)
        from microgrid_interfaces.msg import Command, LossNotice, Measurement

        self._Command = Command
        sc = self.cfg.scenario
        # networked microgrids: this microgrid's parameters and its tie-bias controller (microgrid_graph.areas)
        self.area = area_index(self)
        kw = {}
        if self.area is None:
            params = build_closed_loop(sc.case, sc.loads, plant_model=sc.plant_model).params
            if sc.mgc_pi is not None:  # the scenario's tuning (mgc.pi), as the offline simulator's
                params = dataclasses.replace(params, **sc.mgc_pi)
        else:
            loop = networked_loop(sc)
            params = loop.params[self.area]  # mgc.pi already in
            kw = {"controller": TieBiasController, "p_tie_sched_pu": float(loop.p_tie_sched_pu[self.area]),
                  "tie_bias_pu": float(loop.tie_bias_pu[self.area])}
        self.core = SampleSets(params, self.cfg.sources, [(ph.start_s, ph.h_s) for ph in self.cfg.phases],
                               sc.mgc_deadline_s, [(p.at_s, p.delta_f_pu, p.delta_v_pu) for p in sc.perturbations],
                               **kw)
        self.sources = self.cfg.sources
        q = protocol_qos()
        ch = self.channels
        self.pub_command = ch.publisher(Command, TOPIC_MGC_COMMAND, q)
        # The DONE answer also goes to the LCs: its list tells each LC which commands of the round to
        # wait for before applying any (so that none can be overtaken).
        self.pub_round = ch.publisher(self._SyncStep, TOPIC_MGC_ROUND, q)
        ch.subscription(Measurement, TOPIC_MGC_MEASUREMENT, self._on_measurement, q, senders=[LINK],
                        check=check_measurement(self.cfg.sources, delivered=True))
        ch.subscription(LossNotice, TOPIC_LOSS, self._on_loss, q, senders=[LINK],
                        check=check_loss(self.cfg.sources, self.cfg.generators))
        self.duration = self.cfg.scenario.duration_s
        self.outcomes: dict[int, dict[str, object]] = {}
        self.next_round = 0
        self._issued: list[tuple[int, str]] = []  # realtime: commands since the last DONE
        self.arrival_lateness: list[float] = []  # realtime: arrival - stamped delivery of each report
        # Realtime restart: the sim time this MGC joined (-inf: fresh, from step 0; None: no STEP yet),
        # messages before the first STEP, and the references the LCs report, by sample, until used.
        self.respawned = bool(os.environ.get(RESPAWN_ENV))
        self.join_s: float | None = None
        self._early: list = []
        self.ignored = {"steps": 0, "reports": 0, "losses": 0}
        self.lc_refs: dict[int, dict[str, tuple[float, float, float]]] = {}
        self.rejoin: dict = {}

    def _current(self, handler, msg, kind: str) -> bool:
        """Realtime: whether a report or loss notice belongs to this MGC's run (held until its first STEP
        says when it joined; older ones, a restarted MGC's history, are counted and dropped)."""
        if self.clock.mode != "realtime":
            return True
        if self.join_s is None:
            self._early.append((handler, msg))
            return False
        if msg.sampled_time_s < self.join_s:
            self.ignored[kind] += 1
            return False
        return True

    def _on_measurement(self, msg) -> None:
        self.touch()
        if not self._current(self._on_measurement, msg, "reports"):
            return
        if self.rejoin.get("pending") and msg.source != "PCC":  # realtime, a restarted MGC
            refs = dict(zip(msg.names, msg.values, strict=False))
            if all(n in refs for n in REFERENCE_NAMES):
                self.lc_refs.setdefault(int(msg.sample_index), {})[msg.source] = tuple(
                    float(refs[n]) for n in REFERENCE_NAMES)
        k = int(msg.sample_index)
        self.outcomes.setdefault(k, {})[msg.source] = msg
        if self.clock.mode == "realtime":
            self.arrival_lateness.append(self.clock.now() - msg.delivered_time_s)
            self._add_report(msg)

    def _on_loss(self, msg) -> None:
        if msg.leg != "up":
            return
        self.touch()
        if not self._current(self._on_loss, msg, "losses"):
            return
        self.core.counters["lost_reports"] += 1
        self.outcomes.setdefault(int(msg.sample_index), {})[msg.endpoint] = None

    def _add_report(self, msg) -> None:
        if msg.source == "PCC":  # networked: the PCC also measures the tie-line power (p_pu)
            vals = (msg.f_pu, msg.v_pu) if self.area is None else (msg.f_pu, msg.v_pu, msg.p_pu)
        else:
            vals = (msg.p_pu, msg.q_pu)
        self.core.add_report(int(msg.sample_index), msg.source, vals, msg.delivered_time_s,
                             msg.sent_time_s - msg.sampled_time_s, sampled_s=msg.sampled_time_s)

    def on_step(self, msg) -> None:
        if self.clock.mode != "realtime":
            return
        if self.join_s is None:
            self._join(msg)
        if msg.time_s < self.join_s:
            self.steps.pop(int(msg.step_index), None)  # history: no report of it will be used
            self.ignored["steps"] += 1
            return
        self.core.add_sample(int(msg.step_index), msg.time_s, msg.h_s)

    def _join(self, msg) -> None:
        """Realtime, the first STEP: a fresh MGC gets step 0 at once; a restarted one gets the topics'
        history and starts at the next sample instant."""
        now = self.clock.now()
        if not (self.respawned or int(msg.step_index) > 0 or now > float(msg.time_s) + float(msg.h_s)):
            self.join_s = -math.inf
        else:
            self.join_s = now
            params = self.core.mgc.params
            self.core.mgc = _RejoiningController(self, params, self.core.mgc.h_s)
            self.core._pert = sum(1 for p in self.core.perturbations if p[0] < now)  # already in the references
            self.rejoin = {"pending": True, "joined_s": now, "respawned": self.respawned}
            self.log.info(f"joined a running graph at t = {now:.3f} s: history ignored; integrators to be "
                          "initialised from the LCs' references")
        early, self._early = self._early, []
        for handler, m in early:
            handler(m)

    def init_integrators(self, mgc: MicrogridController, k: int, f, v, p, q) -> None:
        """Bumpless: integrators from the references the LCs held at sample k (or their latest)."""
        refs: dict[str, tuple] = {}
        for j in sorted(self.lc_refs):
            if j <= k:
                refs.update(self.lc_refs[j])
        self.lc_refs.clear()
        gens = list(mgc.params.generators)
        info = self.rejoin
        info.update({"pending": False, "first_sample": k, "first_compute_s": self.clock.now()})
        p_ = mgc.params
        e_f, e_v = p_.f_op_pu - f, p_.v_pcc_op_pu - v
        # what a cold start (zero integrators) would command: the bump avoided
        info["cold_delta_f_pu"] = (p_.kp_f + p_.ki_f * mgc.h_s) * e_f
        info["cold_delta_v_pu"] = (p_.kp_v + p_.ki_v * mgc.h_s) * e_v
        missing = [g for g in gens if g not in refs]
        if missing:
            info["initialised"] = False
            self.log.warning(f"sample {k}: no references reported by {', '.join(missing)}: integrators start at 0")
            return
        w, vr, trim = (np.array([refs[g][i] for g in gens]) for i in range(3))
        h_lc = self.cfg.phases[self.cfg.phase_index_at(self.clock.now())].h_s
        df, dv = mgc.init_from_references(f, v, p, q, w, vr, trim, self.cfg.scenario.envelope, h_lc)
        info.update({"initialised": True, "delta_f_pu": df, "delta_v_pu": dv, "int_f": mgc.int_f,
                     "int_v": mgc.int_v, "held_omega_ref_pu": w.tolist(), "held_v_ref_pu": vr.tolist()})
        self.log.info(f"sample {k}: integrators initialised from the LCs' references: delta_f {df:+.6f}, "
                      f"delta_v {dv:+.6f} pu (a cold start: {info['cold_delta_f_pu']:+.6f}, "
                      f"{info['cold_delta_v_pu']:+.6f})")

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
        for s in computes:
            for c in s.commands:
                self.pub_command.publish(Command(
                    sample_index=s.k, target=c.generator, sampled_time_s=float(s.sampled_s), sent_time_s=float(s.t_s),
                    delivered_time_s=NAN, applied_time_s=NAN, scheduled_time_s=float(s.scheduled_s),
                    p_des_pu=float(c.p_des_pu), q_des_pu=float(c.q_des_pu), delta_f_pu=float(c.delta_f_pu),
                    delta_v_pu=float(c.delta_v_pu)))
                issued.append((s.k, c.generator))
        return issued

    def on_end(self, msg) -> None:
        late = sorted(self.arrival_lateness)
        self.write_summary({"counters": self.core.counters, "computed": self.core.computed,
                            "report_arrival_lateness_s": {
                                "count": len(late), "p50": late[len(late) // 2] if late else None,
                                "p99": late[int(0.99 * (len(late) - 1))] if late else None,
                                "max": late[-1] if late else None},
                            "integrators": [self.core.mgc.int_f, self.core.mgc.int_v], "end_status": self.end_status,
                            **({"rejoin": {**self.rejoin, "ignored_history": self.ignored}} if self.rejoin else {})})


def main(argv: list[str] | None = None) -> int:
    return main_wrapper(MgcNode, argv)


if __name__ == "__main__":
    sys.exit(main())
