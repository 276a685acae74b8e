"""LeRobot ``Teleoperator`` classes of the course. LeRobot finds each class next to its config."""

from course_lib.teleoperators.sim_leaders import (
    SO100ExpertLeader,
    SO100ExpertLeaderConfig,
    SO100SliderLeader,
    SO100SliderLeaderConfig,
)

__all__ = ["SO100ExpertLeader", "SO100ExpertLeaderConfig", "SO100SliderLeader", "SO100SliderLeaderConfig"]
