# One-step transitions from an actor to the learner, on <ns>/train/transitions/<actor_id>.
# Each transition belongs to a stream (actor_id, world); within a stream `step` counts up by 1
# per decision, so the learner assembles n-step returns from consecutive steps and never across
# an episode end or a gap (a lost batch). Per-transition arrays have `count` entries; obs and
# next_obs are count x obs_dim, row-major.

string actor_id          # the actor that sent it
uint64 seq               # batch counter of this actor, from 1 (a gap = a lost batch)
uint64 weights_version   # Weights.version of the policy that chose the actions
uint32 count             # number of transitions in this batch
uint32 obs_dim           # length of one observation (28 for the paper's state)

uint32[] world           # world index inside the actor (the stream id)
uint64[] step            # decision counter of the stream
float32[] obs            # observation the action was chosen from
int32[] action           # discrete action index
float32[] reward         # reward received for the action
float32[] next_obs       # observation after the action (at an episode end: the last one before respawn)
bool[] terminated        # the episode ended in a true terminal state (no bootstrap)
bool[] truncated         # the episode was cut (timeout): bootstrap from next_obs
