# Paper §6.1, Figs. 10-11: restoration under the critical cyber values h = 0.43 s, tau ~ N(310 ms, 31 ms).
# The loop delay is put on the downlink (commands take effect tau after sampling); the uplink is ideal.
name: restoration
description: Loads at 671 and 675 picked up at 300 s and 600 s under h = 0.43 s, tau ~ N(0.31 s, 0.031 s).
case: ieee13_microgrid
duration_s: 900
seed: 7
cyber:
  h_s: 0.43
  up: {delay_s: 0.0}
  down: {delay_kind: normal, delay_s: 0.31, delay_std_s: 0.031}
  reorder: drop_stale
events:
  - {at_s: 300, event: restore_671}
  - {at_s: 600, event: restore_675}
