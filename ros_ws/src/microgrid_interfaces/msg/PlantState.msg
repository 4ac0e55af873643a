# Plant outputs and inputs at every internal integration step since the previous PlantState
# (topic /plant/state; one message per lockstep round, or per integration chunk in realtime mode).
# Rows are time points; outputs and inputs are row-major matrices.
# Units as in PlantSample (outputs: f_pcc, v_pcc, p_G*, q_G*; inputs: omega_ref_G*, v_ref_G*).

float64 time_s             # [s, sim clock] time of the last row
string[] output_names      # column names of outputs
string[] input_names       # column names of inputs
float64[] t_s              # [s, sim clock] time of each row (n rows)
float64[] outputs          # n x len(output_names)
float64[] inputs           # n x len(input_names)
