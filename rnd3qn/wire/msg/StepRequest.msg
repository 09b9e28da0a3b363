# One lockstep step for every world of a sim: the query payload on <ns>/sim/<id>/step.
# Per-world arrays all have num_worlds entries (world i is index i).

uint64 seq           # request counter of the caller, echoed in StepReply.seq
uint32 num_worlds    # N: the sim's world count (from WorldInfo); a mismatch is an error reply

float32[] v          # linear speed command, m/s
float32[] omega      # angular speed command, rad/s (positive = left)
bool[] reset         # respawn the world (goal kept); its reply row is the first observation, no step
bool[] new_goal      # draw a new goal for the world before stepping (after reaching the last one)
uint8[] action       # discrete action index per world, recorded for logging only (N or empty)
