# Lockstep synchronisation of the simulation clock.
# The plant (time master) announces a step: "advance to time_s, the next step ends at next_time_s"
# (done = false). Each participant answers with the same step_index, its own name and done = true
# once it has finished all work for time_s. The master advances only when every participant has
# answered. Times in seconds on the SIMULATION clock.

uint64 step_index          # n: index of the step (monotonic, starts at 0)
float64 time_s             # [s, sim clock] current simulation time of this step
float64 next_time_s        # [s, sim clock] time the clock advances to after this step
string participant         # sender: "plant" for the announcement, else the node name
bool done                  # false: announcement by the master; true: participant finished the step
