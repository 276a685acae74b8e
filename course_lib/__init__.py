"""The so100-course library. Importing it stays light (LeRobot's CLIs import it through the plugin):
each module imports LeRobot, torch and MuJoCo where it uses them."""

from course_lib.cli import quiet_unactionable_warnings
from course_lib.config import default_hub_offline

default_hub_offline()  # before any course module imports huggingface_hub, which reads it once
quiet_unactionable_warnings()
