# Something that happened in the run (topic /run/events): a scenario plant event applied by the
# plant, a change of cyber phase, a run-time injection into the cyber link, an LC entering or
# leaving its fallback mode, a divergence of the plant. Times in seconds on the SIMULATION clock.

float64 time_s             # [s, sim clock]
string source              # node that reports it: "plant", "cyber_link", "lc_G1", ...
string kind                # "plant_event", "phase", "injection", "fallback", "diverged", ...
string name                # e.g. the case event name ("restore_671") or the parameter set
string detail              # free text (values, reasons)
