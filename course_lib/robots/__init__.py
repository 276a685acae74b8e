"""LeRobot ``Robot`` classes of the course. LeRobot finds a robot class next to its config class."""

from course_lib.robots.so100_sim import (
    SimCamera,
    SimCameraConfig,
    SimSession,
    SO100SimRobot,
    SO100SimRobotConfig,
    running_session,
)

__all__ = ["SimCamera", "SimCameraConfig", "SimSession", "SO100SimRobot", "SO100SimRobotConfig", "running_session"]
