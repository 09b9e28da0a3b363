"""The TurtleBot3 core: what the simulator, the learner, the robot and the viewer must agree on.

- `robots`: Burger and Waffle Pi specs and the OpenCR firmware's clamp of a twist.
- `task`: state, reward, termination, scan resampling and range handling (docs/spec/task.md §5-6).
- `odometry`: wheel odometry as turtlebot3_node computes it (the sim and the serial bridge).
- `stop_box`: the corridor ahead in which a lidar return stops forward motion.

Pure numpy: it imports nothing else of rnd3qn, so every other package can build on it
(tests/core/test_layers.py holds it to that).
"""
