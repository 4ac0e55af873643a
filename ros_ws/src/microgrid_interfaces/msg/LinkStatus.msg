# Periodic status of one direction ("leg") of the cyber link between field and MGC.
# Counters are cumulative since the start of the run. Times in seconds on the SIMULATION clock.

string leg                 # "up" (field -> MGC, measurements) or "down" (MGC -> field, commands)
float64 time_s             # [s, sim clock] time of this status report

uint64 delivered           # messages delivered so far
uint64 lost                # messages dropped so far (random loss, blackout, overflow; never silent)
uint64 in_flight           # messages accepted but not yet delivered

float64 delay_mean_s       # [s] mean one-way delay of the delivered messages (NaN if none yet)
float64 delay_p99_s        # [s] 99th percentile of that delay (NaN if none yet)

float64 extra_delay_s      # [s] extra delay currently injected (DoS window or `mgncs inject`)
float64 loss_probability   # [0..1] current loss probability per message
bool blackout              # true while a total-loss window is active
