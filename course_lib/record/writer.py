"""Writing frames into a LeRobotDataset as ``lerobot-record`` does: the robot, the features, the frames.

Both recorders (the fast loop and the teleoperation recorder) open the dataset here, refusing to
append frames of another shape, and add each frame with back-pressure on the streaming video
encoder, so that a busy CPU slows the simulator down instead of losing frames.
"""

from __future__ import annotations

import os
import time

import av
from lerobot.datasets import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_STR
from lerobot.utils.feature_utils import build_dataset_frame, hw_to_dataset_features

from course_lib.config import check_writable
from course_lib.record.config import (
    ENVIRONMENT_STATE,
    ENVIRONMENT_STATE_NAMES,
    RecordConfig,
    encoding_options,
)
from course_lib.record.randomized import check_randomization, note_randomization
from course_lib.record.saving import repair_interrupted_save
from course_lib.robots import SimCameraConfig, SO100SimRobot, SO100SimRobotConfig


# The video encoders print their whole configuration for every video unless told to log errors
# only: SVT-AV1 reads SVT_LOG; x264 logs through FFmpeg, whose default logger LeRobot restores.
os.environ.setdefault("SVT_LOG", "1")
av.logging.set_libav_level(av.logging.ERROR)
ENCODER_POLL_S = 0.002  # how often a recorder waiting for the encoder looks again


def make_robot(config: RecordConfig) -> SO100SimRobot:
    """The simulated arm stepped one frame per call: this recorder runs faster than real time."""
    cameras = {name: SimCameraConfig(width=config.image_width, height=config.image_height, fps=config.fps)
               for name in config.cameras}
    return SO100SimRobot(SO100SimRobotConfig(cameras=cameras, fps=config.fps, seed=config.seed, real_time=False))


def dataset_features(robot: SO100SimRobot, privileged_state: bool) -> dict[str, dict]:
    """The features ``lerobot-record`` would create for this robot, plus the optional cube poses."""
    features = {
        **hw_to_dataset_features(robot.action_features, ACTION),
        **hw_to_dataset_features(robot.observation_features, OBS_STR),
    }
    if privileged_state:
        features[ENVIRONMENT_STATE] = {"dtype": "float32", "shape": (len(ENVIRONMENT_STATE_NAMES),),
                                       "names": ENVIRONMENT_STATE_NAMES}
    return features


def open_dataset(config: RecordConfig, features: dict[str, dict]) -> LeRobotDataset:
    """Create the dataset, or resume it; refuse to touch an existing one without ``resume``, or to append
    episodes randomized unlike its own (:func:`~course_lib.record.randomized.check_randomization`)."""
    exists = (config.root / "meta" / "info.json").is_file()
    if exists and not config.resume:
        raise FileExistsError(
            f"a dataset already exists at {config.root}. Pass resume=True to append to it, or choose a new "
            f"root; nothing was changed."
        )
    if exists and repair_interrupted_save(config.root):
        print(f"rolled back an interrupted save in {config.root}; the episodes saved before it are intact")
    if not exists:
        if config.root.exists() and any(config.root.iterdir()):
            raise FileExistsError(f"{config.root} exists but is not a LeRobot dataset; choose an empty folder.")
        check_writable(config.root.parent)
        dataset = LeRobotDataset.create(config.repo_id, config.fps, features=features, root=config.root,
                                        robot_type=SO100SimRobot.name, use_videos=True, **encoding_options(config))
        note_randomization(config)
        return dataset
    check_randomization(config)
    dataset = LeRobotDataset.resume(config.repo_id, root=config.root, **encoding_options(config))
    check_same_features(dataset, features)
    return dataset


def check_same_features(dataset: LeRobotDataset, features: dict[str, dict]) -> None:
    """Appending frames of another shape would corrupt the dataset: compare before recording."""
    recorded = {key: (tuple(ft["shape"]), ft["dtype"]) for key, ft in dataset.meta.features.items() if key in features}
    wanted = {key: (tuple(ft["shape"]), ft["dtype"]) for key, ft in features.items()}
    if recorded != wanted:
        differing = sorted(k for k in set(recorded) | set(wanted) if recorded.get(k) != wanted.get(k))
        raise ValueError(
            f"the dataset at {dataset.root} was recorded with other features ({differing} differ: "
            f"dataset {[recorded.get(k) for k in differing]} vs now {[wanted.get(k) for k in differing]}). "
            f"Record with the same cameras and image size, or into a new root."
        )


def wait_for_encoder(dataset: LeRobotDataset) -> None:
    """Back-pressure: wait until every camera's encoder queue has room for one more frame.

    LeRobot's streaming encoder drops a frame when its queue stays full for 0.1 s, as it must at a
    real arm, which cannot wait. The simulator can: on a busy CPU the recorder slows down instead
    of losing frames. Only this thread puts frames in the queues, so a queue with room keeps it
    until the next frame arrives. LeRobot offers no public way to ask, hence the private names; a
    dead encoder thread ends the wait, and LeRobot then raises its own error.
    """
    encoder = dataset.writer._streaming_encoder
    if encoder is None:
        return
    for camera, frame_queue in encoder._frame_queues.items():
        while frame_queue.full() and encoder._threads[camera].is_alive():
            time.sleep(ENCODER_POLL_S)


def add_frame(dataset: LeRobotDataset, observation: dict, action: dict, task: str) -> None:
    """One dataset frame from the robot's observation and the leader's action, as ``lerobot-record`` builds it."""
    wait_for_encoder(dataset)
    dataset.add_frame({**build_dataset_frame(dataset.features, observation, OBS_STR),
                       **build_dataset_frame(dataset.features, action, ACTION), "task": task})
