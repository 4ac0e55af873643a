# Paper §6.3, Fig. 13: short circuit at 633 at 300 s; the recloser on 632-633 clears it with two fast
# (2-cycle) and two delayed (5-cycle) operations. Reclose intervals of 0.5 s; the fault is temporary
# and is gone before the last reclose, which then holds.
name: fault_recloser
description: Fault at 633 at 300 s, recloser 632-633 with 2 fast + 2 delayed operations, h = 0.43 s, tau ~ N(0.31, 0.031).
duration_s: 400
seed: 5
cyber:
  h_s: 0.43
  down: {delay_kind: normal, delay_s: 0.31, delay_std_s: 0.031}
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
