"""Base control: the real robot's waypoint follower (emits a Twist) and the simulated plant."""

from traj_vln_mj.control.follower import FollowerConfig, Twist, WaypointFollower, turn_twist

__all__ = ["FollowerConfig", "Twist", "WaypointFollower", "turn_twist"]
