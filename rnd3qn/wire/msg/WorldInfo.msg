# What a sim simulates: the reply on <ns>/sim/<id>/info.

string sim_id          # the sim's id (the <id> in its keys)
uint32 num_worlds      # N worlds stepped together
uint32 num_beams       # B lidar beams per world in StepReply.ranges
uint32 num_movers      # M moving obstacles per world in StepReply.mover_xy
float64 control_period # simulated seconds one lockstep step advances
string info_json       # JSON object: geometry (walls, obstacles, goals), robot, stage, lidar layout, seed
