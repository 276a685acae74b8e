"""Inspect, validate and split a recorded LeRobot v3 dataset before training on it.

A policy can only be as good as its demonstrations, and a broken episode (a frozen camera, a NaN
from a servo read error, an action column shifted by one joint) silently poisons training. This
package gives the inspect notebook four tools, all working on a dataset on local disk:

* :func:`load_local_dataset` (:mod:`.loading`, with the errors of a damaged dataset) and
  :func:`summarize` (:mod:`.episodes`) — what was recorded;
* :func:`episode_frames` (:mod:`.episodes`) — the arrays of one episode, read from the parquet columns (videos are
  only decoded when you ask for camera frames);
* :func:`normalization_stats` (:mod:`.stats`) — the statistics training and deployment must share;
* :func:`validate_episodes` (:mod:`.validation`) and :func:`split_episodes` (:mod:`.split`) — checks
  per episode, then a train/validation split by episode, stratified by task.

Arrays follow LeRobot's conventions: ``observation.state`` and ``action`` are ``(frames, 6)``
float32 in the SO-100 units (body joints in degrees, gripper 0–100); camera frames are returned
as ``(frames, height, width, 3)`` uint8, the layout the cameras record.
"""

from course_lib.datasets.loading import (
    ACTION,
    CAMERA_PREFIX,
    STATE,
    DamagedDatasetError,
    load_local_dataset,
    parquet_problem,
    salvage_hint,
)
from course_lib.datasets.episodes import (
    _frame_range,
    camera_names,
    decode_camera,
    episode_frames,
    episode_lengths,
    episode_tasks,
    print_summary,
    summarize,
)
from course_lib.datasets.stats import (
    STATS_FILENAME,
    STAT_NAMES,
    load_stats,
    normalization_stats,
    save_stats,
    stats_path,
)
from course_lib.datasets.validation import (
    ValidationConfig,
    ValidationReport,
    decoded_frame_times,
    validate_episodes,
)
from course_lib.datasets.split import (
    SPLIT_FILENAME,
    Split,
    load_split,
    save_split,
    split_episodes,
    split_path,
)
