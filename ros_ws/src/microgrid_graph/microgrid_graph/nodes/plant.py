"""The plant node: the simulated microgrid and the time master of the graph.

It integrates ``sim_plant.simulate.Simulator`` over exactly the intervals the offline hybrid
simulator uses (``analysis.hybrid``: the distinct times of samples, setpoint applications, scenario
plant events and the end, in time order, with the inputs switched at the application instants).
At every sample instant t_k it publishes the sensors (/plant/sample), the clock (/clock) and the
step announcement (/sync/step).

* lockstep (default): before integrating past t_k it waits until every participant answered DONE
  for step k and every command the MGC issued in that step has an outcome (a Setpoint from the LC or
  a LossNotice from the cyber link). Deterministic; equal to the offline simulator.
* realtime: sim time = (wall - epoch) * rate; the plant integrates at most 2.5 steps ahead of that
  clock and never waits for the graph. A setpoint that arrives after its stamped application time
  is applied on arrival; /plant/applied records the achieved time.

Parameters: config (run_config.json, required), clock (lockstep|realtime), rate, output_dir.
Outputs (output_dir): plant_trajectory.npz (every integration step), nodes/plant.json.
"""

from __future__ import annotations

import array
import heapq
import math
import sys
import time

import numpy as np

from controllers.closed_loop import build_closed_loop
from sim_plant.errors import SimulationDiverged
from sim_plant.schedule import PLANT_TIMES, PRIORITY, SampleSchedule
from sim_plant.simulate import Simulator

from ..checks import DONE, END, READY, check_setpoint, check_sync
from ..clock import realtime_plant_lead_s, time_msg
from ..names import (
    MGC,
    PLANT,
    TOPIC_APPLIED,
    TOPIC_CLOCK,
    TOPIC_DONE,
    TOPIC_SAMPLE,
    TOPIC_SETPOINT,
    TOPIC_STATE,
    TOPIC_STEP,
    lc_name,
)
from ..node_base import GraphNode, linger, main_wrapper
from ..participant import NAN
from ..qos import clock_qos, protocol_qos

STATE_BATCH_ROWS = 50


class RoundStalled(RuntimeError):
    pass


class _Discard(list):
    def append(self, _):  # the plant keeps no state history
        pass


class _Rows:
    """A Simulator trace without the states."""

    def __init__(self):
        self.t_s: list[float] = []
        self.outputs: list[np.ndarray] = []
        self.inputs: list[np.ndarray] = []
        self.states = _Discard()


class PlantNode(GraphNode):
    def __init__(self):
        super().__init__(PLANT)
        from rosgraph_msgs.msg import Clock

        from microgrid_interfaces.msg import PlantSample, PlantState, RunEvent, Setpoint, SyncStep

        self.M = {"PlantSample": PlantSample, "PlantState": PlantState, "Setpoint": Setpoint, "SyncStep": SyncStep,
                  "Clock": Clock, "RunEvent": RunEvent}
        nd = self.node
        self.mode = nd.declare_parameter("clock", self.cfg.clock_mode).value
        self.rate = float(nd.declare_parameter("rate", self.cfg.rate).value)
        if self.mode not in ("lockstep", "realtime"):
            raise SystemExit(f"plant: clock must be lockstep or realtime (got {self.mode!r})")
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise SystemExit(f"plant: rate must be > 0 (got {self.rate})")
        self.max_rate = self.cfg.clock.max_rate  # lockstep: a cap on the pace, None for none
        sc = self.cfg.scenario
        loop = build_closed_loop(sc.case, sc.loads, plant_model=sc.plant_model)
        case, model, op = loop.case, loop.model, loop.op
        self.model = model
        self.sim = Simulator(model, dt_s=sc.dt_s, op=op)
        self.dt = sc.dt_s
        self.gens = [g.name for g in case.generators]
        if self.gens != self.cfg.generators:
            raise SystemExit(f"plant: the case's generators {self.gens} differ from the run's {self.cfg.generators}")
        self.ng = len(self.gens)
        # The LCs' initial references are the operating point's inputs (as in the offline simulator).
        self.u = np.array(list(op.u[:self.ng]) + list(op.u[self.ng:]), dtype=float)
        self.duration = sc.duration_s
        self.participants = self.cfg.participants
        self.lc_names = {lc_name(g) for g in self.gens}

        # event queue (same keys as the offline simulator)
        self.heap: list = []
        self._seq = 0
        for ev in sc.events:
            self._push(ev.at_s, "plant_event", ev.event)
        for i, ph in enumerate(self.cfg.phases):
            self._push(ph.start_s, "phase", i)
        self._push(self.duration, "end")
        self.schedule = SampleSchedule()

        self.rows = _Rows()
        self._rows_published = 0
        self.samples: list[tuple] = []     # (k, t_k, h, wall time of publication)
        self.applied: list[tuple] = []     # (k, gen index, sampled, scheduled, achieved, configured delay, w, v)
        self.plant_events: list[tuple[float, str]] = []
        self.counters = {"samples": 0, "commands_applied": 0, "stale_commands": 0, "late_setpoints": 0,
                         "clamped_setpoints": 0}
        self.diverged: dict | None = None
        self.status = "running"

        # graph
        self.ready: set[str] = set()
        self.done_by: dict[int, set[str]] = {}
        self.lc_lists: dict[int, list[tuple[int, str]]] = {}  # step -> setpoints the LCs published in it
        self.setpoints_in: dict[tuple[int, str], object] = {}
        self.end_acks: set[str] = set()
        self.last_done: dict[str, int] = {}  # participant -> highest step it answered
        self._next_watch = 0.0
        q = protocol_qos()
        ch = self.channels
        self.pub_sample = ch.publisher(PlantSample, TOPIC_SAMPLE, q)
        self.pub_state = nd.create_publisher(PlantState, TOPIC_STATE, q)
        self.pub_applied = ch.publisher(Setpoint, TOPIC_APPLIED, q)
        self.pub_step = ch.publisher(SyncStep, TOPIC_STEP, q)
        self.pub_clock = nd.create_publisher(Clock, TOPIC_CLOCK, clock_qos())
        ch.subscription(Setpoint, TOPIC_SETPOINT, self._on_setpoint_msg, q, senders=sorted(self.lc_names),
                        check=check_setpoint(self.gens))
        ch.subscription(SyncStep, TOPIC_DONE, self._on_done_msg, q, senders=self.participants,
                        check=check_sync(self.participants, self.gens, (READY, DONE, END)))
        self.wall_epoch_s = NAN
        self.wall_s = 0.0
        self.round_wait_s = 0.0
        self._t_run: float | None = None
        self.round_times: list[tuple[float, float]] = []  # wall s from the step to MGC DONE, to the end

    # --- queue ------------------------------------------------------------------------------------
    def _push(self, t: float, kind: str, payload=None, seq=None) -> None:
        if seq is None:
            seq = (self._seq,)
            self._seq += 1
        heapq.heappush(self.heap, (t, PRIORITY[kind], seq, kind, payload))

    # --- callbacks --------------------------------------------------------------------------------
    def _on_setpoint_msg(self, msg) -> None:
        self._envelope(msg)
        key = (int(msg.sample_index), msg.generator)
        if self.mode == "lockstep":
            self.setpoints_in[key] = msg
            return
        # realtime: schedule it, or apply it now if its time has passed
        if msg.applied_time_s > self.sim.t_s:
            self._push(msg.applied_time_s, "command", msg, seq=(int(msg.sample_index), self.gens.index(msg.generator)))
        else:
            self.counters["late_setpoints"] += 1
            self._on_command(self.sim.t_s, msg)

    def _envelope(self, sp) -> None:
        """The plant's own limits on the references it is given (the LCs clamp first; this holds even
        when an LC misbehaves or authentication is off)."""
        env = self.cfg.scenario.envelope
        for field, (lo, hi) in (("omega_ref_pu", env.omega_ref_pu), ("v_ref_pu", env.v_ref_pu)):
            v = getattr(sp, field)
            if not lo <= v <= hi:
                setattr(sp, field, min(max(v, lo), hi))
                self.counters["clamped_setpoints"] += 1
                self.event(self.pub_events, self.sim.t_s, "envelope", field,
                           f"{sp.generator} sample {sp.sample_index}: {field} {v!r} clamped to [{lo}, {hi}]")

    def _on_done_msg(self, msg) -> None:
        S = self.M["SyncStep"]
        if msg.kind == S.READY:
            self.ready.add(msg.participant)
        elif msg.kind == S.DONE:
            k = int(msg.step_index)
            self.done_by.setdefault(k, set()).add(msg.participant)
            self.last_done[msg.participant] = max(k, self.last_done.get(msg.participant, -1))
            if msg.participant in self.lc_names and msg.command_samples:
                self.lc_lists.setdefault(k, []).extend(
                    zip((int(x) for x in msg.command_samples), msg.command_targets, strict=True))
        elif msg.kind == S.END:
            self.end_acks.add(msg.participant)

    # --- run ----------------------------------------------------------------------------------------
    def run(self) -> int:
        self.wait_ready()
        self.mark_run_start()
        t0 = self._t_run = time.perf_counter()
        try:
            if self.mode == "lockstep":
                self.loop_lockstep()
            else:
                self.loop_realtime()
            self.status = "completed"
        except SimulationDiverged as exc:
            self.diverged = {"t_s": exc.t_s, "variable": exc.variable, "value": exc.value, "message": str(exc)}
            self.status = "diverged"
            self.log.warning(f"plant diverged: {exc}")
            self.event(self.pub_events, exc.t_s, "diverged", exc.variable, str(exc))
        except RoundStalled as exc:
            self.status = f"aborted: {exc}"
            self.log.error(str(exc))
            self.exit_code = 3
        except Exception as exc:  # noqa: BLE001 - whatever stops the plant, it saves what it has
            self.status = f"aborted: {type(exc).__name__}: {exc}"
            self.log.error(f"plant stopped by an error: {self.status}")
            self.exit_code = 1
        self.wall_s = time.perf_counter() - t0
        self.finish()
        return self.exit_code

    def wait_ready(self) -> None:
        timeout = self.cfg.timeout("startup_s")
        t_end = time.monotonic() + timeout
        while not set(self.participants) <= self.ready:
            if time.monotonic() > t_end:
                missing = sorted(set(self.participants) - self.ready)
                raise SystemExit(f"plant: participants not ready after {timeout:.0f} s: {', '.join(missing)}")
            self.spin_once(0.05)
        # Our publishers must see every reader (the recorder's included) before the first sample.
        t_match = time.monotonic() + self.cfg.timeout("match_s")
        while self.unmatched_publishers():
            if time.monotonic() > t_match:
                self.log.warning(f"starting with unmatched readers: {', '.join(self.unmatched_publishers())}")
                break
            self.spin_once(0.02)
        self.freeze_heap()
        if self.mode == "realtime":
            self.wall_epoch_s = time.time() + 0.2
        self.log.info(f"all {len(self.participants)} participants ready; {self.mode} run of "
                      f"{self.duration:g} s starts")

    def loop_lockstep(self) -> None:
        heap = self.heap
        while heap:
            if self.max_rate is not None:
                self._hold_pace(heap[0][0])
            t, _, _, kind, payload = heapq.heappop(heap)
            if t > self.duration:
                break
            if kind in PLANT_TIMES:
                self.sim.advance(self.u, t, self.rows)
            if kind == "end":
                break
            getattr(self, f"_on_{kind}")(t, payload)

    def loop_realtime(self) -> None:
        heap = self.heap
        # The plant integrates up to `lead` ahead of the shared clock, so that each sample is out before
        # its instant (the reporters send it at t_k). A setpoint that arrives after its stamped time is
        # applied where the plant is, at most `lead` ahead of the clock (recorded on /plant/applied).
        lead = realtime_plant_lead_s(self.dt)
        while heap:
            self._watch_external()
            t_e, _, _, kind, _ = heap[0]
            if t_e > self.duration:
                break
            if kind in PLANT_TIMES and t_e - self.sim.t_s > 1e-12:
                span = t_e - self.sim.t_s
                n = max(1, int(np.ceil(span / self.dt - 1e-9)))
                target = t_e if n == 1 else self.sim.t_s + span / n
                wait = self._wall_until(target - lead)
                if wait > 0:
                    self.spin_once(min(wait, 0.02))
                    continue
                self.sim.advance(self.u, target, self.rows)
                self.pub_clock.publish(self.M["Clock"](clock=time_msg(self.sim.t_s)))
                self.spin_once(0.0)
                continue
            # A sample is published as soon as the plant is there (up to `lead` ahead of the clock): the
            # reporters send it at t_k. The end waits for the clock.
            if kind == "end":
                wait = self._wall_until(t_e)
                if wait > 0:
                    self.spin_once(min(wait, 0.005))
                    continue
            t, _, _, kind, payload = heapq.heappop(heap)
            if kind in PLANT_TIMES:
                self.sim.advance(self.u, t, self.rows)
            if kind == "end":
                break
            getattr(self, f"_on_{kind}")(t, payload)

    def _watch_external(self) -> None:
        """Realtime: nothing waits for an answer, so an external participant that has not answered a step
        announced more than round_s wall seconds ago ends the run (RoundStalled naming it and the step)."""
        now = time.time()
        if not self.cfg.external or now < self._next_watch:
            return
        self._next_watch = now + 0.2
        stall = self.cfg.timeout("round_s")
        due = [k for k, _, _, wall in self.samples if wall < now - stall]
        if not due:
            return
        for name in self.cfg.external:
            answered = self.last_done.get(name, -1)
            if answered < due[-1]:
                raise RoundStalled(f"step {answered + 1} stalled for {stall:g} s: no DONE from {[name]} "
                                   f"(realtime: the run went on to step {self.samples[-1][0]})")

    def _hold_pace(self, t_sim: float) -> None:
        """Lockstep with a cap on the pace: the event at t_sim waits until t_sim / max_rate wall seconds
        after the start (handling messages meanwhile). The trajectory is the same; only wall time changes."""
        while (wait := self._t_run + min(t_sim, self.duration) / self.max_rate - time.perf_counter()) > 0:
            self.spin_once(min(wait, 0.05))

    def _wall_until(self, t_sim: float) -> float:
        return self.wall_epoch_s + t_sim / self.rate - time.time()

    # --- handlers (same as the offline simulator's) -------------------------------------------------
    def _on_plant_event(self, t: float, name: str) -> None:
        self.sim.apply_event(name)
        self.plant_events.append((t, name))
        self.event(self.pub_events, t, "plant_event", name)

    def _on_phase(self, t: float, index: int) -> None:
        ph = self.cfg.phases[index]
        self._push(t, "sample", self.schedule.start_phase(ph.start_s, ph.h_s))
        self.event(self.pub_events, t, "phase", f"phase {index}", f"h = {ph.h_s} s")

    def _on_command(self, t: float, sp) -> None:
        """A setpoint takes effect (a stale one only marks the instant: the LC did not apply it)."""
        g = sp.generator
        i = self.gens.index(g)
        if sp.stale:
            self.counters["stale_commands"] += 1
            return
        self.u = self.u.copy()
        self.u[i], self.u[self.ng + i] = sp.omega_ref_pu, sp.v_ref_pu
        self.counters["commands_applied"] += 1
        self.applied.append((int(sp.sample_index), i, sp.sampled_time_s, sp.applied_time_s, t, sp.configured_delay_s,
                             sp.omega_ref_pu, sp.v_ref_pu))
        if self.mode == "lockstep":
            return  # every setpoint takes effect exactly at its applied_time_s: /plant/setpoint says it all
        Setpoint = self.M["Setpoint"]
        self.pub_applied.publish(Setpoint(
            sample_index=sp.sample_index, generator=g, applied_time_s=float(t), sampled_time_s=sp.sampled_time_s,
            scheduled_time_s=sp.applied_time_s, configured_delay_s=sp.configured_delay_s,
            omega_ref_pu=sp.omega_ref_pu, v_ref_pu=sp.v_ref_pu, fallback=sp.fallback))

    def _next_sample(self) -> tuple[float, bool]:
        """Time of the next sample the queue will process, and whether the current one is the last."""
        cands = [e[0] for e in self.heap
                 if (e[3] == "sample" and self.schedule.is_current(e[4])) or e[3] == "phase"]
        nxt = min(cands) if cands else math.inf
        if nxt > self.duration:
            return self.duration, True
        return nxt, False

    def _on_sample(self, t: float, payload) -> None:
        due = self.schedule.take_and_queue_next(payload, self._push)
        if due is None:
            return  # schedule of a phase that has ended
        k, h = due.k, due.h_s
        y = self.sim.outputs()
        ng = self.ng
        st = self.sim.state
        M = self.M
        self.counters["samples"] += 1
        self.pub_sample.publish(M["PlantSample"](
            sample_index=k, time_s=float(t), h_s=float(h), f_pcc_pu=float(y[0]), v_pcc_pu=float(y[1]),
            generators=self.gens, p_pu=[float(v) for v in y[2:2 + ng]], q_pu=[float(v) for v in y[2 + ng:2 + 2 * ng]],
            v_pu=[float(v) for v in self.model.terminal_voltages(st.y)],
            omega_pu=[float(v) for v in st.x[self.model.i_omega]]))
        nxt, final = self._next_sample()
        S = M["SyncStep"]
        self.pub_step.publish(S(step_index=k, time_s=float(t), next_time_s=float(nxt), participant=PLANT, done=False,
                                kind=S.STEP, final=final, h_s=float(h), clock_mode=self.mode, rate=self.rate,
                                wall_epoch_s=self.wall_epoch_s))
        # Off the critical path of the round: the clock and the trajectory rows up to t_k (in batches
        # of about STATE_BATCH_ROWS rows in lockstep: fewer, larger messages for the recorder).
        self.pub_clock.publish(M["Clock"](clock=time_msg(t)))
        if self.mode == "realtime" or len(self.rows.t_s) - self._rows_published >= STATE_BATCH_ROWS:
            self.publish_state()
        self.samples.append((k, t, h, time.time()))
        if self.mode == "lockstep":
            tw = time.perf_counter()
            self.wait_round(k)
            self.round_wait_s += time.perf_counter() - tw

    def wait_round(self, k: int) -> None:
        """Lockstep barrier: every participant DONE for step k, and every setpoint the LCs listed."""
        stall = self.cfg.timeout("round_s")
        t0 = time.monotonic()
        t_end = t0 + stall
        need = self.participants
        t_mgc = None
        while True:
            done = self.done_by.get(k)
            if t_mgc is None and done is not None and MGC in done:
                t_mgc = time.monotonic()
            if done is not None and all(p in done for p in need):
                if all(key in self.setpoints_in for key in self.lc_lists.get(k, ())):
                    t1 = time.monotonic()
                    self.round_times.append((t_mgc - t0, t1 - t0))
                    break
            if time.monotonic() > t_end:
                done = self.done_by.get(k, set())
                missing = [p for p in need if p not in done]
                pend = [f"{g}@{kk}" for kk, g in self.lc_lists.get(k, ()) if (kk, g) not in self.setpoints_in]
                raise RoundStalled(f"step {k} stalled for {stall:g} s: no DONE from {missing or 'nobody'}, "
                                   f"setpoints not received: {pend or 'none'}")
            self.spin_once(0.5)
        del self.done_by[k]
        for kk, g in self.lc_lists.pop(k, []):
            sp = self.setpoints_in.pop((kk, g))
            # never into the past (the LCs stamp the delivery time, which is after the step)
            self._push(max(sp.applied_time_s, self.sim.t_s), "command", sp, seq=(kk, self.gens.index(g)))

    def publish_state(self) -> None:
        a, b = self._rows_published, len(self.rows.t_s)
        if b <= a:
            return
        r = self.rows
        msg = self.M["PlantState"](
            time_s=float(r.t_s[-1]), output_names=self.model.output_names, input_names=self.model.input_names)
        msg.t_s = array.array("d", r.t_s[a:b])
        msg.outputs = array.array("d", np.asarray(r.outputs[a:b], dtype=float).ravel().tobytes())
        msg.inputs = array.array("d", np.asarray(r.inputs[a:b], dtype=float).ravel().tobytes())
        self.pub_state.publish(msg)
        self._rows_published = b

    # --- end --------------------------------------------------------------------------------------
    def finish(self) -> None:
        self.publish_state()
        S = self.M["SyncStep"]
        self.pub_step.publish(S(step_index=self.schedule.next_k, time_s=float(self.sim.t_s), next_time_s=NAN,
                                participant=PLANT, done=False, kind=S.END, clock_mode=self.mode, rate=self.rate,
                                wall_epoch_s=self.wall_epoch_s, status=self.status))
        self.pub_clock.publish(self.M["Clock"](clock=time_msg(self.sim.t_s)))
        self.save()
        rejected = sum(self.channels.rejected.values())
        t_end = time.monotonic() + self.cfg.timeout("end_ack_s")
        while not set(self.participants) <= self.end_acks and time.monotonic() < t_end:
            self.spin_once(0.05)
        linger(self, 0.2)
        if sum(self.channels.rejected.values()) != rejected:
            self.save()  # what arrived after the end (a rogue's last messages) is counted too
        self.log.info(f"{self.status}: {self.sim.t_s:g} s simulated in {self.wall_s:.2f} s wall, "
                      f"{self.counters['samples']} samples, {self.counters['commands_applied']} setpoints applied")

    def on_interrupt(self) -> None:
        if self.status == "running":
            self.status = "aborted: interrupted"
            if self._t_run is not None:
                self.wall_s = time.perf_counter() - self._t_run
        self.save()

    def save(self) -> None:
        if self.output_dir is None:
            return
        r = self.rows
        ny, nu = len(self.model.output_names), len(self.model.input_names)
        n = min(len(r.t_s), len(r.outputs), len(r.inputs))  # a signal may stop a step half recorded
        tmp = self.output_dir / "plant_trajectory.tmp.npz"

        def write(path):
            np.savez(path, t_s=np.asarray(r.t_s[:n], float),
                     outputs=np.asarray(r.outputs[:n], float).reshape(-1, ny),
                     inputs=np.asarray(r.inputs[:n], float).reshape(-1, nu),
                     output_names=np.array(self.model.output_names), input_names=np.array(self.model.input_names),
                     samples=np.asarray(self.samples, float).reshape(-1, 4),
                     applied=np.asarray(self.applied, float).reshape(-1, 8),
                     generators=np.array(self.gens))

        self.write_atomically(tmp, self.output_dir / "plant_trajectory.npz", write)
        st = self.sim.stats
        self.write_summary({
            "status": self.status, "clock": self.mode, "rate": self.rate, "duration_s": self.duration,
            "simulated_s": self.sim.t_s, "wall_s": self.wall_s, "round_wait_s": self.round_wait_s,
            "counters": self.counters, "diverged": self.diverged, "round_latency_s": _round_stats(self.round_times),
            "plant_events": [[t, n] for t, n in self.plant_events], "wall_epoch_s": self.wall_epoch_s,
            "solver": {"steps": st.steps, "newton_iterations": st.newton_iterations, "jacobians": st.jacobians,
                       "step_halvings": st.step_halvings, "events": st.events},
        })


def _round_stats(rows) -> dict:
    if not rows:
        return {}
    a = np.asarray(rows)
    return {name: {"p50": float(np.percentile(a[:, j], 50)), "p90": float(np.percentile(a[:, j], 90)),
                   "max": float(a[:, j].max()), "mean": float(a[:, j].mean())}
            for j, name in enumerate(("to_mgc_done", "to_complete"))}


def main(argv: list[str] | None = None) -> int:
    return main_wrapper(PlantNode, argv)


if __name__ == "__main__":
    sys.exit(main())
