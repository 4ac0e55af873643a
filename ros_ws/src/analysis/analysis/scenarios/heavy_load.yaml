# Paper §6.2, Fig. 12: 3000 kVA at 0.9 lagging picked up at 671 at 300 s under the critical cyber values.
name: heavy_load
description: Heavy load (45 % of capacity) picked up at 300 s, h = 0.43 s, tau ~ N(0.31 s, 0.031 s).
duration_s: 400
seed: 3
cyber:
  h_s: 0.43
  down: {delay_kind: normal, delay_s: 0.31, delay_std_s: 0.031}
events:
  - {at_s: 300, event: heavy_load_on}
