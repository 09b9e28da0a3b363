# Learner progress, published periodically on <ns>/train/learner_stats.

string learner_id           # the learner that sends it
uint64 updates              # gradient steps so far
uint64 weights_version      # last published Weights.version
uint64 replay_size          # transitions in the replay memory
uint64 transitions_received # transitions ingested so far
uint64 transitions_dropped  # transitions rejected (malformed, gaps, stale)
float64 loss                # mean loss since the last report
float64 q_mean              # mean Q of the sampled batch since the last report
float64 learning_rate       # current learning rate
float64 updates_per_s       # gradient steps per wall second since the last report
float64 transitions_per_s   # transitions ingested per wall second since the last report
