name: networked_60s
description: two networked microgrids (tie at the PCCs), load 671 of mg2 picked up at 10 s, restoration cyber values
duration_s: 60
seed: 7
microgrids: 2
cyber:
  h_s: 0.43
  up: {delay_s: 0.0}
  down: {delay_kind: normal, delay_s: 0.31, delay_std_s: 0.031}
events:
  - {at_s: 10, event: mg2/restore_671}
