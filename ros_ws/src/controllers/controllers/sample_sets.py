"""The MGC's sample sets: reports, deadlines and when each set is computed, without ROS.

One implementation for the offline simulator (``analysis.hybrid``) and the MGC node
(``microgrid_graph.nodes.mgc``): a lockstep run of the graph equals the offline run only if both
apply the same rules in the same order.

* A sample set is computed when its last report is delivered (complete), or at its deadline
  (``deadline_s``, default the sample's h) with the latest values of the missing reporters
  (incomplete); not at all while a reporter has never been heard from.
* A report of a sample at or before the last computed one is stale: counted and not used, but its
  values still become the reporter's latest if they are newer.
* Computing sample k drops the pending reports of older samples.
* A perturbation of the integrators acts before any event at or after its time; the period is that of
  the cyber phase in force at the compute instant.
* Simultaneous events: reports before deadlines (``sim_plant.schedule.PRIORITY``), then by sample,
  then by source, which is the offline simulator's insertion order.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Sequence
from dataclasses import dataclass

from sim_plant.schedule import PRIORITY

from .control_law import Command, ControlParams, MicrogridController

REPORT, DEADLINE = PRIORITY["report"], PRIORITY["deadline"]


@dataclass
class SetComputed:
    """One computed sample set and its commands (one per generator)."""

    t_s: float          # compute instant: the commands' sent time
    scheduled_s: float  # the instant without real latency (realtime graph; otherwise t_s)
    k: int
    sampled_s: float    # t_k, NaN if sample k was never announced
    complete: bool
    commands: list[Command]


class SampleSets:
    """The MGC's event queue (reports and deadlines, keyed (time, priority, sample, source)) and its
    sample-set rules, driving a ``MicrogridController``.

    ``phases``: (start_s, h_s) of each cyber phase, in order; ``perturbations``: (at_s, delta_f_pu,
    delta_v_pu) added to the integrators.
    """

    def __init__(self, params: ControlParams, sources: Sequence[str], phases: Sequence[tuple[float, float]],
                 deadline_s: float | None = None, perturbations: Sequence[tuple[float, float, float]] = (),
                 controller: type[MicrogridController] = MicrogridController, **controller_kw):
        self.sources = list(sources)
        self.gens = list(params.generators)
        self.phases = list(phases)
        self.mgc = controller(params, self.phases[0][1], **controller_kw)
        self.deadline_s = deadline_s
        # stable: same-time perturbations keep their order
        self.perturbations = sorted(perturbations, key=lambda p: p[0])
        self._pert = 0
        self.heap: list = []
        self.sample_time_s: dict[int, float] = {}
        self._pending: dict[int, dict[str, tuple]] = {}
        self._sched: dict[int, float] = {}
        self._latest: dict[str, tuple[int, tuple]] = {}
        self.last_computed = -1
        self.counters = {"stale_reports": 0, "incomplete_samples": 0, "computed_samples": 0, "reports": 0,
                         "lost_reports": 0, "late_events": 0}
        self.computed: list[tuple[int, float, bool]] = []

    # --- input ------------------------------------------------------------------------------------
    def add_sample(self, k: int, t_k: float, h_s: float) -> None:
        """Sample k was taken at t_k: its deadline is queued."""
        self.sample_time_s[k] = t_k
        deadline = self.deadline_s if self.deadline_s is not None else h_s
        heapq.heappush(self.heap, (t_k + deadline, DEADLINE, k, 0, None))

    def add_report(self, k: int, src: str, vals: tuple[float, float], t_delivered_s: float,
                   lateness_s: float = 0.0, sampled_s: float | None = None) -> None:
        """A report of sample k (PCC: f, v; generator: P, Q) delivered at t (emulated); lateness: its
        sent minus sampled time (realtime graph). ``sampled_s``: the sample time the report carries, used
        until the sample itself is announced (in realtime a report can overtake the announcement)."""
        if sampled_s is not None:
            self.sample_time_s.setdefault(k, float(sampled_s))
        self.counters["reports"] += 1
        heapq.heappush(self.heap, (t_delivered_s, REPORT, k, self.sources.index(src), (src, vals, lateness_s)))

    # --- processing -------------------------------------------------------------------------------
    def next_key(self) -> tuple[float, int] | None:
        """(time, priority) of the next queued event."""
        return self.heap[0][:2] if self.heap else None

    def process(self, until_key: tuple | None = None, until_t: float | None = None,
                now: float | None = None) -> list[SetComputed]:
        """Handle queued events with key < until_key (lockstep) or time <= until_t (realtime)."""
        out = []
        while self.heap:
            e = self.heap[0]
            if until_key is not None and e[:3] >= until_key:
                break
            if until_t is not None and e[0] > until_t:
                break
            res = self.process_next(now)
            if res is not None:
                out.append(res)
        return out

    def process_next(self, now: float | None = None) -> SetComputed | None:
        """Handle the next queued event; with ``now`` (realtime) it is handled at max(its time, now)."""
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
            return self._on_report(t_c, k, src, vals, t - lateness)
        return self._on_deadline(t_c, k, t)

    # --- rules ------------------------------------------------------------------------------------
    def _on_report(self, t: float, k: int, src: str, vals, scheduled: float) -> SetComputed | None:
        last = self._latest.get(src)
        if last is None or k > last[0]:
            self._latest[src] = (k, vals)
        if k <= self.last_computed:
            self.counters["stale_reports"] += 1
            return None
        self._pending.setdefault(k, {})[src] = vals
        self._sched[k] = max(self._sched.get(k, -math.inf), scheduled)
        if len(self._pending[k]) == len(self.sources):
            return self._compute(t, k, True, self._sched[k])
        return None

    def _on_deadline(self, t: float, k: int, t_deadline: float) -> SetComputed | None:
        if k > self.last_computed and k in self._pending:
            self.counters["incomplete_samples"] += 1
            return self._compute(t, k, False, t_deadline)
        return None

    def _compute(self, t: float, k: int, complete: bool, scheduled: float) -> SetComputed | None:
        have = self._pending.pop(k, {})
        self._sched.pop(k, None)
        vals = {src: have.get(src, self._latest.get(src, (None, None))[1]) for src in self.sources}
        if any(v is None for v in vals.values()):
            return None  # a reporter has never been heard from: nothing sensible to compute
        for old in [j for j in self._pending if j < k]:
            del self._pending[old]
            self._sched.pop(old, None)
        self.last_computed = k
        self.computed.append((k, t, complete))
        self.counters["computed_samples"] += 1
        self.mgc.set_period(self._h_at(t))
        f, v, *tie = vals["PCC"]  # a networked microgrid's PCC also reports its tie-line power
        p = [vals[g][0] for g in self.gens]
        q = [vals[g][1] for g in self.gens]
        return SetComputed(t, scheduled, k, self.sample_time_s.get(k, math.nan), complete,
                           self.mgc.step(k, f, v, p, q, *tie))

    def _h_at(self, t_s: float) -> float:
        """The reporting period in force at t (the last phase with start_s <= t): offline, a phase starts
        before any report or deadline of its instant."""
        h_s = self.phases[0][1]
        for start_s, h in self.phases:
            if start_s <= t_s:
                h_s = h
        return h_s
