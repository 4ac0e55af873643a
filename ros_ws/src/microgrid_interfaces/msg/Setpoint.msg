# Governor and AVR references sent by a local controller (LC) to the plant for its generator
# (droop conversion of the last command, or the local fallback values).
#
# Units: per unit on the case-file bases; times in seconds on the SIMULATION clock.

uint64 sample_index        # k of the command these references come from (last one received)
string generator           # "G1", "G2", "G3"
float64 applied_time_s     # [s, sim clock] time the references take effect in the plant

float64 omega_ref_pu       # speed / frequency reference      [pu on nominal angular frequency]
float64 v_ref_pu           # terminal voltage reference       [pu on V_base of the generator bus]

bool fallback              # true: commands timed out, the LC is in its safe local mode
