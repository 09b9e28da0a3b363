"""The wire contract every process shares: Zenoh keys, message types, CDR codec, session setup.

- `wire.keys`: every key expression, namespace first, and the key -> message type table.
- `wire.types`: the rosbags typestore (ROS 2 Jazzy plus the project's `wire/msg/*.msg`).
- `wire.codec`: `encode`/`decode` (CDR with the encapsulation header), input validation, drop
  counters.
- `wire.robot`: robot-plane builders/parsers (LaserScan, Odometry, TwistStamped, PoseStamped).
- `wire.train`: numpy views of the batch messages (lockstep steps, transitions).
- `wire.session`: Zenoh config layering, connecting with retry, liveliness, `run_node`.
- `wire.router`: `rnd3qn router`, the embedded Zenoh router.
"""
