# Paper §6.3, Fig. 13, reference run with fast delay-free control: short circuit at 633 at 300 s; the recloser on 632-633 clears it with two fast
# (2-cycle) and two delayed (5-cycle) operations. Reclose intervals of 0.5 s; the fault is temporary
# and is gone before the last reclose, which then holds.
name: fault_recloser_no_latency
description: Fault at 633 at 300 s cleared by the recloser (2 fast + 2 delayed operations), fast delay-free control (h = 0.02 s).
duration_s: 400
cyber: {h_s: 0.02}
events:
  - {at_s: 300.0, event: fault_633}
  - {at_s: 300.0333, event: open_632_633}     # fast trip: 2 cycles
  - {at_s: 300.5333, event: close_632_633}
  - {at_s: 300.5667, event: open_632_633}     # fast trip: 2 cycles
  - {at_s: 301.0667, event: close_632_633}
  - {at_s: 301.15, event: open_632_633}       # delayed trip: 5 cycles
  - {at_s: 301.65, event: close_632_633}
  - {at_s: 301.7333, event: open_632_633}     # delayed trip: 5 cycles
  - {at_s: 301.9, event: fault_633_clear}     # temporary fault extinguished while open
  - {at_s: 302.2333, event: close_632_633}
