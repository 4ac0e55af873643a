# Islanded microgrid on the modified IEEE 13-node feeder (paper §5.1, Fig. 4).
# Balanced positive-sequence model of the three-phase primary feeder, substation breaker open,
# substation regulator out. Every impedance and load below is derived from
# sim_plant/data/IEEE13Nodeckt.dss (OpenDSS) by sim_plant/feeder_dss.py; the test
# tests/unit/test_case_traceability.py recomputes each one. Units are carried by the field names
# (r_ohm, p_kw, t_s ...). A value may also be written as a string with its unit ("2.2 MVA").
# Dynamic parameters: typical values, sources given beside each block (docs/plant_model.md); the
# genset time constants were calibrated within published ranges against the paper's region
# features (docs/calibration.md).
name: ieee13_microgrid
description: >-
  Modified IEEE 13-node feeder, islanded: three synchronous generators (G_a 2200 kVA at 684,
  G_b 3000 kVA at 680, G_c 1500 kVA at 675) with AVR and governor; PCC at bus 650.
base:
  s_kva: 1000.0          # system power base: 1 MVA
  f_hz: 60.0
pcc_bus: "650"
buses:
  - {name: "650", v_kv: 4.16}
  - {name: "632", v_kv: 4.16}
  - {name: "670", v_kv: 4.16}   # concentrated point of the distributed load on 632-671 (1/3 from 632)
  - {name: "671", v_kv: 4.16}
  - {name: "680", v_kv: 4.16}
  - {name: "684", v_kv: 4.16}
  - {name: "692", v_kv: 4.16}
  - {name: "675", v_kv: 4.16}
  - {name: "633", v_kv: 4.16}
  - {name: "634", v_kv: 0.48}
lines:   # Z1 = mean(self) - mean(mutual) of the DSS code's matrix, times length
  - {name: "650-632", from: "650", to: "632", r_ohm: 0.070442, x_ohm: 0.226048, b_us: 0.0, code: mtx601, length_ft: 2000}
  - {name: "632-670", from: "632", to: "670", r_ohm: 0.023492, x_ohm: 0.075387, b_us: 0.0, code: mtx601, length_ft: 667}
  - {name: "670-671", from: "670", to: "671", r_ohm: 0.046950, x_ohm: 0.150661, b_us: 0.0, code: mtx601, length_ft: 1333}
  - {name: "671-680", from: "671", to: "680", r_ohm: 0.035221, x_ohm: 0.113024, b_us: 0.0, code: mtx601, length_ft: 1000}
  - {name: "632-633", from: "632", to: "633", r_ohm: 0.056067, x_ohm: 0.071992, b_us: 0.0, code: mtx602, length_ft: 500}
  # made three-phase so that G_a can sit at 684: the 2-phase code's positive-sequence impedance
  - {name: "671-684", from: "671", to: "684", r_ohm: 0.063636, x_ohm: 0.050733, b_us: 0.0, code: mtx604, length_ft: 300}
  - {name: "692-675", from: "692", to: "675", r_ohm: 0.045603, x_ohm: 0.039029, b_us: 13.7069, code: mtx606, length_ft: 500}
  # the closed switch 671-692 (DSS: r1 = 1e-4 ohm, x1 = 0)
  - {name: "671-692", from: "671", to: "692", r_ohm: 0.0001, x_ohm: 0.0, b_us: 0.0, code: switch, length_ft: 0}
transformers:
  - {name: XFM-1, from: "633", to: "634", s_kva: 500, r_pct: 1.1, x_pct: 2.0}
# model: 1 constant PQ, 2 constant Z, 5 constant current magnitude (OpenDSS codes).
# Single- and two-phase laterals are lumped as balanced loads at the primary bus they branch from.
loads:
  - {name: "671", bus: "671", p_kw: 1155, q_kvar: 660, model: 1, switchable: true, initially_on: false}
  - {name: "675", bus: "675", p_kw: 843, q_kvar: 462, model: 1, switchable: true, initially_on: false}  # 675a+b+c
  - {name: "634", bus: "634", p_kw: 400, q_kvar: 290, model: 1}   # 634a+b+c
  - {name: "645", bus: "632", p_kw: 170, q_kvar: 125, model: 1}   # lateral 632-645
  - {name: "646", bus: "632", p_kw: 230, q_kvar: 132, model: 2}   # lateral 645-646
  - {name: "692", bus: "692", p_kw: 170, q_kvar: 151, model: 5}
  - {name: "611", bus: "684", p_kw: 170, q_kvar: 80, model: 5}    # lateral 684-611
  - {name: "652", bus: "684", p_kw: 128, q_kvar: 86, model: 2}    # lateral 684-652
  - {name: "670", bus: "670", p_kw: 200, q_kvar: 116, model: 1}   # 670a+b+c (distributed load)
  # heavy-load scenario (paper §6.2): 3000 kVA at 0.9 lagging at 671, 45 % of generation capacity
  - {name: heavy_671, bus: "671", p_kw: 2700, q_kvar: 1307.67, model: 1, switchable: true, initially_on: false}
capacitors:
  - {name: cap1, bus: "675", q_kvar: 600}
  - {name: cap2, bus: "684", q_kvar: 100}   # 611, lumped at 684
# Machine, AVR and governor parameters on each machine's own rating (per unit).
# Machine: two-axis (4th order) model, typical values for MW-class salient/round-rotor gensets
# (PSAT order-IV model; Kundur, Power System Stability and Control, Table 4.2 ranges).
# AVR: IEEE DC1A-type exciter (IEEE Std 421.5 structure) with measurement lag and reactive droop
# compensation: 4 states (vm, vr, rf, efd). Governor: PSAT turbine governor type I, 3 states.
machine_defaults: &machine
  model: two_axis
  h_s: 3.8             # inertia constant (Kundur: thermal/gas-turbine units 2.5-6 s)
  d_pu: 1.0            # damping (pu torque / pu speed)
  ra_pu: 0.005
  xd_pu: 1.8
  xq_pu: 1.7
  xd1_pu: 0.30
  xq1_pu: 0.55
  td01_s: 9.0          # Kundur Table 4.2: 3-10 s (round rotor)
  tq01_s: 0.6
avr_defaults: &avr
  tr_s: 0.02
  ka: 50.0
  ta_s: 0.05
  kf: 0.12             # IEEE Std 421.5 DC1A sample data 0.1; 0.12 keeps the voltage loop from binding under heavy load (docs/calibration.md)
  tf_s: 1.0
  ke: 1.0
  te_s: 0.4
  ae: 0.0006           # exciter saturation Se = ae * exp(be * efd)
  be: 0.9
  vr_min_pu: -5.0
  vr_max_pu: 5.0
  kv_droop_pu: 0.05    # reactive droop K_V (paper Eq. 1): vm measures V + K_V * Q
governor_defaults: &gov
  r_pu: 0.06           # speed droop K_f (paper Eq. 1), pu speed per pu power (6 %; typical 3-6 %)
  ts_s: 0.05           # servo/actuator lag (published 0.05-0.4 s)
  tc_s: 0.06
  t3_s: 0.15           # > tc: transient lead of an electronic governor (docs/calibration.md)
  t4_s: 0.1            # = t5: no reheater in a gas-turbine or engine genset
  t5_s: 0.1
  p_min_pu: 0.0
  p_max_pu: 1.1
generators:
  - {name: G1, label: G_a, bus: "684", s_kva: 2200, machine: *machine, avr: *avr, governor: *gov}
  - {name: G2, label: G_b, bus: "680", s_kva: 3000, machine: *machine, avr: *avr, governor: *gov}
  - {name: G3, label: G_c, bus: "675", s_kva: 1500, machine: *machine, avr: *avr, governor: *gov}
# PCC frequency measurement (PSAT/ANDES bus-frequency block: washout of the bus angle + lag).
pcc_frequency: {tf_s: 0.015, tw_s: 0.02}   # washout 15 ms, lag 20 ms (ANDES BusFreq: lag 0.02 s, washout 0.1 s); docs/calibration.md
# Low-voltage behaviour of constant-power and constant-current loads (as PSAT/ANDES do): below
# this voltage they turn into constant impedance so that faults stay solvable.
load_low_voltage_pu: 0.7
# MGC (paper Table A.1) and dispatch. PI on the PCC errors; dispatch by rating.
controller:
  frequency: {kp: 2.0, ki: 0.22}
  voltage: {kp: 2.0, ki: 0.5}
events:
  restore_671: {kind: load_on, load: "671"}
  restore_675: {kind: load_on, load: "675"}
  drop_671: {kind: load_off, load: "671"}
  drop_675: {kind: load_off, load: "675"}
  heavy_load_on: {kind: load_on, load: heavy_671}
  fault_633: {kind: fault_on, bus: "633", r_ohm: 0.05, x_ohm: 0.0}
  fault_633_clear: {kind: fault_off, bus: "633"}
  open_632_633: {kind: line_open, line: "632-633"}
  close_632_633: {kind: line_close, line: "632-633"}
