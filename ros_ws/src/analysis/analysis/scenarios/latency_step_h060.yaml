# Paper §5.4, Fig. 7: as latency_step_h040 with h = 0.6 s (unstable in the paper).
name: latency_step_h060
description: Fast control until 50 s, then h = 0.6 s, tau = 0 (paper Fig. 7, unstable case).
duration_s: 200
seed: 1
cyber:
  - {start_s: 0, h_s: 0.02}
  - {start_s: 50, h_s: 0.6}
perturbations:
  - {at_s: 50, kind: integrator_kick, delta_f_pu: 0.001, delta_v_pu: 0.001}
