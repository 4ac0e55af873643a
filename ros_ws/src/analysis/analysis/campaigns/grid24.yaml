# 24 cells (4 reporting periods x 3 loop delays x 2 uplink loss rates) around the restoration scenario's initial
# operating point, through the ROS 2 graph in lockstep, each run recorded: `mgncs campaign grid24 --out DIR`.
name: grid24
description: Our MGC and LCs at 4 values of h, 3 constant loop delays and 0 or 10 % Bernoulli loss on the uplink,
  60 s after a kick of the MGC integrators; predicted by the exact (constant delay) and mean-square (loss)
  analysers.
scenarios: [restoration]
duration_s: 60
kick_pu: 1.0e-3
runner: ros
matrix:
  h_s: [0.2, 0.3, 0.45, 0.6]
  delay_s: [0.1, 0.3, 0.5]
  loss: [0.0, 0.1]
  loss_leg: up
