"""rnd3qn: RND3QN mapless navigation for TurtleBot3, from MuJoCo simulation to the real robot."""

__version__ = "0.1.0"
