# Paper §5.4, Fig. 7: start with fast, delay-free control; the networked control (h = 0.4 s) takes
# over at 50 s. A small kick of the MGC integrators at 50 s excites the loop.
name: latency_step_h040
description: Fast control until 50 s, then h = 0.4 s, tau = 0 (paper Fig. 7, stable case).
duration_s: 200
seed: 1
cyber:
  - {start_s: 0, h_s: 0.02}
  - {start_s: 50, h_s: 0.4}
perturbations:
  - {at_s: 50, kind: integrator_kick, delta_f_pu: 0.001, delta_v_pu: 0.001}
