# Reply on <ns>/sim/<id>/reset: the seed in force and the first observation of every world.

int64 seed                        # the seed the sim now runs with
rnd3qn_msgs/StepReply observation # the state right after the reset (seq 0)
string error                      # empty on success
