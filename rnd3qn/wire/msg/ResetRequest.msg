# Reset every world of a sim: the query payload on <ns>/sim/<id>/reset.

int64 seed           # reseed the sim's random streams with this seed; -1 keeps the current streams
bool place           # real-time sim: start an evaluation episode at the pose and goal below
float64 start_x      # with place: start pose in the world frame (odometry starts here too), m
float64 start_y
float64 start_yaw    # rad
float64 goal_x       # with place: the episode's goal in the world frame, m
float64 goal_y
int64 episode_seed   # with place: seed of the episode's own random streams (lidar noise)
