# Paper §6.2, Fig. 12, reference run: the same pick-up with fast, delay-free control.
name: heavy_load_no_latency
description: Heavy load picked up at 300 s with fast, delay-free control (h = 0.02 s).
duration_s: 400
cyber: {h_s: 0.02}
events:
  - {at_s: 300, event: heavy_load_on}
