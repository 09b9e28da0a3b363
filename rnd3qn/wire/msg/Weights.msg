# Network weights from the learner, on <ns>/train/weights (the learner also answers a get on it
# with the latest version, so a new actor starts at once).

string learner_id   # the learner that produced them
uint64 version      # counts up by 1 per published set
uint64 updates      # gradient steps done when they were taken
string format       # how `blob` is encoded, e.g. "torch-state-dict" or "npz"
uint8[] blob        # the encoded weights
float64 epsilon     # the shared exploration rate actors must use with these weights
float64 reward_threshold  # reward-based epsilon-greedy threshold in force (NaN: classic decay)
float64 reward_increment  # its increment per decay (NaN: classic decay)
uint64 episodes     # finished episodes the learner's epsilon schedule has seen
uint64 updates_due  # gradient updates the learner owes (its backlog): actors pause above a limit
