# Raw sensor data of N worlds after one lockstep step (reply on <ns>/sim/<id>/step, also the
# observation inside ResetReply). Arrays are flat, row-major by world: element (i, j) of an
# N x K field is at index i * K + j. The sim computes no reward: the task module does.

uint64 seq           # StepRequest.seq this answers (0 in a ResetReply)
string sim_id        # the sim that produced it
uint32 num_worlds    # N
uint32 num_beams     # B: lidar beams per world
uint32 num_movers    # M: moving obstacles per world (0 when none)

float32[] ranges     # N x B lidar ranges, m, beam 0 forward then counter-clockwise
float64[] odom_pose  # N x 3 (x, y, yaw) in the odometry frame, m and rad
float64[] odom_twist # N x 2 (v, omega) measured by odometry, m/s and rad/s
float64[] true_pose  # N x 3 (x, y, yaw) ground truth in the world frame
float64[] goal       # N x 2 (x, y) of the current goal in the odometry frame, m
bool[] contact       # N: the robot body touches a wall or obstacle
bool[] physics_reset # N: MuJoCo found the physics unstable and reset the world mid-step
float64[] sim_time   # N: simulated seconds since the world's last reset
float64[] mover_xy   # N x M x 2 moving obstacle centres in the world frame, m

string error         # empty on success; otherwise why the step was refused (arrays then empty)
