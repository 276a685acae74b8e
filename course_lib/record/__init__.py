"""Record demonstrations of the simulated SO-100 into a LeRobotDataset v3.

Two ways, both taught in ``02_record``:

(a) LeRobot's own ``lerobot-record`` with the simulator plugins (:func:`lerobot_record_command`, :mod:`.command`):
    exactly the hardware workflow, paced by the wall clock at the dataset's fps.
(b) :func:`record_demonstrations` (:mod:`.loop`), the *fast* recorder: the same robot class, the same dataset
    features and frames, but not paced, so the simulator runs as fast as the CPU allows. It also
    does what a careful person does at a real arm: it checks each episode and throws away the
    failures (re-recording with a fresh scene), and it saves after every episode so that an
    interruption costs at most the episode in progress.

A small rate of the expert's episodes is deliberately spoiled (the cube is nudged after the
expert has planned its grasp, or the gripper opens in mid-air), so the failure filter has real
work to do, as it would with human demonstrations.

``RecordConfig(randomize=Randomization())`` records each episode under its own light, camera pose and
paint (domain randomization, :mod:`course_lib.sim.randomize`); off by default.

The package, one module per idea: :mod:`.config` (what to record, the course's datasets),
:mod:`.writer` (frames into the dataset, as ``lerobot-record`` builds them), :mod:`.saving`
(kill-safe saving: snapshot and repair), :mod:`.randomized` (a randomized dataset's note of its
ranges), :mod:`.loop` (the fast recorder), :mod:`.command` (the ``lerobot-record`` command) and
:mod:`.teleop` (a leader arm driven from a notebook).
"""

from course_lib.record.config import RecordConfig, RecordReport, course_record_config
from course_lib.record.writer import add_frame, dataset_features, make_robot, open_dataset, wait_for_encoder
from course_lib.record.randomized import RANDOMIZATION_FILE, recorded_randomization
from course_lib.record.saving import SNAPSHOT, begin_save, repair_interrupted_save, save_episode_safely
from course_lib.record.loop import ensure_demonstrations, ensure_recorded, record_demonstrations
from course_lib.record.command import lerobot_record_command
from course_lib.record.teleop import TeleopRecorder
