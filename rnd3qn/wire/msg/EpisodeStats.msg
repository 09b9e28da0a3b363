# One finished episode, from an actor on <ns>/train/episodes/<actor_id>.

string actor_id           # the actor that ran it
uint32 world              # world index inside the actor
uint64 episode            # episode counter of this (actor, world), from 1
int32 stage               # training stage (1-4; 0 for a custom world)
float64 episode_return    # sum of rewards
uint32 steps              # decisions taken
uint32 goals              # goals reached during the episode
string outcome            # "collision", "timeout" or "stopped"
float64 epsilon           # exploration rate in force during the episode
float64 reward_threshold  # reward-based epsilon-greedy threshold after this episode
float64 reward_increment  # threshold increment
uint64 weights_version    # policy version the actor ran at the end
