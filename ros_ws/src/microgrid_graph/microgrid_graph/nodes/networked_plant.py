"""The plant node of a networked run (scenario ``microgrids: M`` > 1, microgrid_graph.areas): the whole networked
plant (``sim_plant.networked_sim.NetworkedSimulator``) and the time master of every microgrid's sub-graph.

It is ``nodes.plant.PlantNode`` (the same queue, the same integration intervals as the offline simulator
``analysis.networked_hybrid``, the same lockstep barrier) with one set of protocol endpoints per microgrid i:
/mgI/plant/sample (that microgrid's PCC and generators), /mgI/plant/tie (the tie-line power out of it, for its
PCC reporter), /mgI/sync/step, /mgI/sync/done, /mgI/plant/setpoint. A step is complete when every participant
of every microgrid answered DONE and every setpoint the LCs listed has arrived. Lockstep only.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from controllers.networked_loop import build_networked_loop
from sim_plant.networked_sim import NetworkedSimulator
from sim_plant.schedule import SampleSchedule

from ..areas import in_area
from ..checks import DONE, END, READY, check_setpoint, check_sync
from ..names import (
    MGC,
    PLANT,
    TOPIC_CLOCK,
    TOPIC_DONE,
    TOPIC_SAMPLE,
    TOPIC_SETPOINT,
    TOPIC_STATE,
    TOPIC_STEP,
    TOPIC_TIE,
    lc_name,
)
from ..node_base import GraphNode, main_wrapper
from ..participant import NAN
from ..qos import clock_qos, protocol_qos
from .plant import PlantNode, RoundStalled, _Rows


class NetworkedPlantNode(PlantNode):
    def __init__(self):
        GraphNode.__init__(self, PLANT)
        from rosgraph_msgs.msg import Clock

        from microgrid_interfaces.msg import PlantSample, PlantState, RunEvent, Setpoint, SyncStep

        self.M = {"PlantSample": PlantSample, "PlantState": PlantState, "Setpoint": Setpoint, "SyncStep": SyncStep,
                  "Clock": Clock, "RunEvent": RunEvent}
        nd = self.node
        self.mode = nd.declare_parameter("clock", self.cfg.clock_mode).value
        self.rate = float(nd.declare_parameter("rate", self.cfg.rate).value)
        if self.mode != "lockstep":
            raise SystemExit(f"plant: a networked run is lockstep only (got clock {self.mode!r})")
        self.max_rate = self.cfg.clock.max_rate
        sc = self.cfg.scenario
        self.n_areas = sc.microgrids
        loop = build_networked_loop(sc.case, sc.loads, sc.microgrids, sc.mgc_pi)
        self.model = model = loop.model
        self.sim = NetworkedSimulator(model, dt_s=sc.dt_s, op=loop.op)
        self.dt = sc.dt_s
        self.area_gens = list(loop.params[0].generators)
        if self.area_gens != self.cfg.generators:
            raise SystemExit(f"plant: the case's generators {self.area_gens} differ from the run's "
                             f"{self.cfg.generators}")
        self.ng = len(self.area_gens)
        self.gens = [f"{g}_mg{i + 1}" for i in range(self.n_areas) for g in self.area_gens]
        self.u = np.asarray(loop.op.u, float).copy()
        self.duration = sc.duration_s
        self.participants = self.cfg.participants
        self.lc_names = {lc_name(g) for g in self.area_gens}
        self.heap: list = []
        self._seq = 0
        for ev in sc.events:  # an event that names no microgrid is mg1's, as offline
            self._push(ev.at_s, "plant_event", ev.event if "/" in ev.event else f"mg1/{ev.event}")
        for i, ph in enumerate(self.cfg.phases):
            self._push(ph.start_s, "phase", i)
        self._push(self.duration, "end")
        self.schedule = SampleSchedule()
        self.rows = _Rows()
        self._rows_published = 0
        self.samples: list[tuple] = []
        self.applied: list[tuple] = []
        self.plant_events: list[tuple[float, str]] = []
        self.counters = {"samples": 0, "commands_applied": 0, "stale_commands": 0, "late_setpoints": 0,
                         "clamped_setpoints": 0}
        self.diverged: dict | None = None
        self.status = "running"
        # graph state, keyed by microgrid
        self.ready: set[tuple[int, str]] = set()
        self.done_by: dict[int, set[tuple[int, str]]] = {}
        self.lc_lists: dict[int, list[tuple[int, int, str]]] = {}  # step -> (microgrid, sample, generator)
        self.setpoints_in: dict[tuple[int, int, str], object] = {}
        self.end_acks: set[tuple[int, str]] = set()
        self.last_done: dict[str, int] = {}
        self._next_watch = 0.0
        q = protocol_qos()
        ch = self.channels
        self.pub_sample, self.pub_tie, self.pub_step = [], [], []
        for i in range(self.n_areas):
            self.pub_sample.append(ch.publisher(PlantSample, in_area(TOPIC_SAMPLE, i), q))
            self.pub_tie.append(ch.publisher(PlantSample, in_area(TOPIC_TIE, i), q))
            self.pub_step.append(ch.publisher(SyncStep, in_area(TOPIC_STEP, i), q))
            ch.subscription(Setpoint, in_area(TOPIC_SETPOINT, i), lambda m, i=i: self._on_setpoint_area(i, m), q,
                            senders=sorted(self.lc_names), check=check_setpoint(self.area_gens))
            ch.subscription(SyncStep, in_area(TOPIC_DONE, i), lambda m, i=i: self._on_done_area(i, m), q,
                            senders=self.participants, check=check_sync(self.participants, self.area_gens,
                                                                        (READY, DONE, END)))
        self.pub_state = nd.create_publisher(PlantState, TOPIC_STATE, q)
        self.pub_clock = nd.create_publisher(Clock, TOPIC_CLOCK, clock_qos())
        self.wall_epoch_s = NAN
        self.wall_s = 0.0
        self.round_wait_s = 0.0
        self._t_run: float | None = None
        self.round_times: list[tuple[float, float]] = []

    @property
    def _all(self) -> set[tuple[int, str]]:
        return {(i, p) for i in range(self.n_areas) for p in self.participants}

    # --- callbacks --------------------------------------------------------------------------------
    def _on_setpoint_area(self, i: int, msg) -> None:
        self._envelope(msg)
        self.setpoints_in[(i, int(msg.sample_index), msg.generator)] = msg

    def _on_done_area(self, i: int, msg) -> None:
        S = self.M["SyncStep"]
        who = (i, msg.participant)
        if msg.kind == S.READY:
            self.ready.add(who)
        elif msg.kind == S.DONE:
            k = int(msg.step_index)
            self.done_by.setdefault(k, set()).add(who)
            name = f"mg{i + 1}/{msg.participant}"
            self.last_done[name] = max(k, self.last_done.get(name, -1))
            if msg.participant in self.lc_names and msg.command_samples:
                self.lc_lists.setdefault(k, []).extend(
                    (i, int(kk), g) for kk, g in zip(msg.command_samples, msg.command_targets, strict=True))
        elif msg.kind == S.END:
            self.end_acks.add(who)

    # --- run ----------------------------------------------------------------------------------------
    def wait_ready(self) -> None:
        timeout = self.cfg.timeout("startup_s")
        t_end = time.monotonic() + timeout
        need = self._all
        while not need <= self.ready:
            if time.monotonic() > t_end:
                missing = sorted(f"mg{i + 1}/{p}" for i, p in need - self.ready)
                raise SystemExit(f"plant: participants not ready after {timeout:.0f} s: {', '.join(missing)}")
            self.spin_once(0.05)
        t_match = time.monotonic() + self.cfg.timeout("match_s")
        while self.unmatched_publishers():
            if time.monotonic() > t_match:
                self.log.warning(f"starting with unmatched readers: {', '.join(self.unmatched_publishers())}")
                break
            self.spin_once(0.02)
        self.freeze_heap()
        self.log.info(f"all {len(need)} participants of {self.n_areas} microgrids ready; lockstep run of "
                      f"{self.duration:g} s starts")

    def _on_command(self, t: float, payload) -> None:
        i, sp = payload
        if sp.stale:
            self.counters["stale_commands"] += 1
            return
        gi = self.area_gens.index(sp.generator)
        base = i * 2 * self.ng
        self.u = self.u.copy()
        self.u[base + gi], self.u[base + self.ng + gi] = sp.omega_ref_pu, sp.v_ref_pu
        self.counters["commands_applied"] += 1
        self.applied.append((int(sp.sample_index), i * self.ng + gi, sp.sampled_time_s, sp.applied_time_s, t,
                             sp.configured_delay_s, sp.omega_ref_pu, sp.v_ref_pu))

    def _on_sample(self, t: float, payload) -> None:
        due = self.schedule.take_and_queue_next(payload, self._push)
        if due is None:
            return
        k, h = due.k, due.h_s
        y = self.sim.outputs()
        st = self.sim.state
        M, ng = self.M, self.ng
        per = 2 + 2 * ng
        vt = self.model.terminal_voltages(st.y)
        om = st.x[self.model.i_omega]
        ptie = y[self.n_areas * per:]
        self.counters["samples"] += 1
        nxt, final = self._next_sample()
        S = M["SyncStep"]
        for i in range(self.n_areas):
            o = i * per
            self.pub_tie[i].publish(M["PlantSample"](
                sample_index=k, time_s=float(t), h_s=float(h), f_pcc_pu=float(y[o]), v_pcc_pu=float(y[o + 1]),
                generators=["tie"], p_pu=[float(ptie[i])], q_pu=[NAN], v_pu=[float(y[o + 1])], omega_pu=[NAN]))
            self.pub_sample[i].publish(M["PlantSample"](
                sample_index=k, time_s=float(t), h_s=float(h), f_pcc_pu=float(y[o]), v_pcc_pu=float(y[o + 1]),
                generators=self.area_gens, p_pu=[float(v) for v in y[o + 2:o + 2 + ng]],
                q_pu=[float(v) for v in y[o + 2 + ng:o + per]], v_pu=[float(v) for v in vt[i * ng:(i + 1) * ng]],
                omega_pu=[float(v) for v in om[i * ng:(i + 1) * ng]]))
            self.pub_step[i].publish(S(step_index=k, time_s=float(t), next_time_s=float(nxt), participant=PLANT,
                                       done=False, kind=S.STEP, final=final, h_s=float(h), clock_mode=self.mode,
                                       rate=self.rate, wall_epoch_s=self.wall_epoch_s))
        from ..clock import time_msg
        from .plant import STATE_BATCH_ROWS

        self.pub_clock.publish(M["Clock"](clock=time_msg(t)))
        if len(self.rows.t_s) - self._rows_published >= STATE_BATCH_ROWS:
            self.publish_state()
        self.samples.append((k, t, h, time.time()))
        tw = time.perf_counter()
        self.wait_round(k)
        self.round_wait_s += time.perf_counter() - tw

    def wait_round(self, k: int) -> None:
        stall = self.cfg.timeout("round_s")
        t0 = time.monotonic()
        t_end = t0 + stall
        need = self._all
        mgcs = {(i, MGC) for i in range(self.n_areas)}
        t_mgc = None
        while True:
            done = self.done_by.get(k)
            if t_mgc is None and done is not None and mgcs <= done:
                t_mgc = time.monotonic()
            if done is not None and need <= done:
                if all(key in self.setpoints_in for key in self.lc_lists.get(k, ())):
                    self.round_times.append((t_mgc - t0, time.monotonic() - t0))
                    break
            if time.monotonic() > t_end:
                done = self.done_by.get(k, set())
                missing = sorted(f"mg{i + 1}/{p}" for i, p in need - done)
                pend = [f"mg{i + 1}/{g}@{kk}" for i, kk, g in self.lc_lists.get(k, ())
                        if (i, kk, g) not in self.setpoints_in]
                raise RoundStalled(f"step {k} stalled for {stall:g} s: no DONE from {missing or 'nobody'}, "
                                   f"setpoints not received: {pend or 'none'}")
            self.spin_once(0.5)
        del self.done_by[k]
        for i, kk, g in self.lc_lists.pop(k, []):
            sp = self.setpoints_in.pop((i, kk, g))
            # the offline order of simultaneous commands: by sample, then microgrid, then generator
            self._push(max(sp.applied_time_s, self.sim.t_s), "command", (i, sp),
                       seq=(kk, i, self.area_gens.index(g)))

    def finish(self) -> None:
        from ..clock import time_msg
        from ..node_base import linger

        self.publish_state()
        S = self.M["SyncStep"]
        for pub in self.pub_step:
            pub.publish(S(step_index=self.schedule.next_k, time_s=float(self.sim.t_s), next_time_s=NAN,
                          participant=PLANT, done=False, kind=S.END, clock_mode=self.mode, rate=self.rate,
                          wall_epoch_s=self.wall_epoch_s, status=self.status))
        self.pub_clock.publish(self.M["Clock"](clock=time_msg(self.sim.t_s)))
        self.save()
        t_end = time.monotonic() + self.cfg.timeout("end_ack_s")
        while not self._all <= self.end_acks and time.monotonic() < t_end:
            self.spin_once(0.05)
        linger(self, 0.2)
        self.log.info(f"{self.status}: {self.sim.t_s:g} s simulated in {self.wall_s:.2f} s wall, "
                      f"{self.counters['samples']} samples, {self.counters['commands_applied']} setpoints applied, "
                      f"{self.n_areas} microgrids")


def main(argv: list[str] | None = None) -> int:
    return main_wrapper(NetworkedPlantNode, argv)


if __name__ == "__main__":
    sys.exit(main())
