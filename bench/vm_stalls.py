"""How long this machine makes a thread wait that only sleeps: the floor under any realtime latency.

    python bench/vm_stalls.py [SECONDS]

A thread sleeps 1 ms in a loop (SCHED_FIFO priority 30 if permitted, so that no other process of the
machine can delay it) and records how much later than asked it woke. Wake-ups late by several
milliseconds at that priority mean the (virtual) CPUs themselves were not running: nothing inside the
machine can make a realtime graph faster than that. Prints the count and size of the stalls.
"""

from __future__ import annotations

import os
import sys
import time


def main(argv: list[str]) -> int:
    duration_s = float(argv[1]) if len(argv) > 1 else 10.0
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(30))
        policy = "SCHED_FIFO 30"
    except OSError as exc:
        policy = f"SCHED_OTHER (SCHED_FIFO refused: {exc})"
    period_s = 0.001
    late_s = []
    t_end = time.monotonic() + duration_s
    while time.monotonic() < t_end:
        t0 = time.monotonic()
        time.sleep(period_s)
        late_s.append(time.monotonic() - t0 - period_s)
    late_s.sort()
    n = len(late_s)

    def q(p):
        return late_s[min(n - 1, int(p * n))] * 1e3

    over = {ms: sum(x > ms / 1e3 for x in late_s) for ms in (1, 3, 10, 30)}
    print(f"{n} sleeps of {period_s * 1e3:g} ms in {duration_s:g} s, {policy}; load {os.getloadavg()[0]:.2f}")
    print(f"late wake-up: p50 {q(0.5):.3f} ms, p99 {q(0.99):.3f} ms, p99.9 {q(0.999):.3f} ms, "
          f"max {late_s[-1] * 1e3:.1f} ms")
    print("stalls: " + ", ".join(f"> {ms} ms: {c} ({c / duration_s:.2f}/s)" for ms, c in over.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
