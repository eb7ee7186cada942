"""Robot descriptions, DH/MDH kinematics, error models and the Drake plant of robot and cell.

The bottom layer: it imports nothing from trajectories, analysis or compensation.
"""
from robots.description import DescriptionError, Robot, bundled_names, load_robot, parse_robot, save_robot

__all__ = ["DescriptionError", "Robot", "bundled_names", "load_robot", "parse_robot", "save_robot"]
