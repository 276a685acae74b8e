"""Salvage what a killed ``lerobot-record`` (or a damaged file) left of a LeRobot v3 dataset.

``python -m course_lib.salvage DATASET_ROOT``

LeRobot's writer keeps two parquet files open for a whole recording session and writes their
footers (the index without which pyarrow reads nothing) only in ``finalize()``. A session that is
killed (SIGKILL, out of memory, a crash, a power cut) therefore leaves, measured with LeRobot 0.6.1:

* ``data/.../file-000.parquet`` with every saved episode as one complete row group, but no footer;
* no ``meta/episodes`` at all (its rows are buffered ten at a time, and even a flushed batch sits
  in a footer-less file);
* ``meta/info.json``, ``meta/stats.json`` and ``meta/tasks.parquet`` complete, up to the last
  saved episode;
* ``videos/.../file-000.mp4`` complete and playable, one frame per saved frame (each episode is
  appended through a temporary file);
* leftovers of the last episode recorded: ``images/`` (PNG frames) or a ``tmp*`` folder (a partial
  video), depending on ``--dataset.streaming_encoding``. It is the episode in progress, or, for a
  kill during a reset period, the whole episode just recorded: ``lerobot-record`` saves an episode
  only after the reset period that follows it.

A kill in the first episode leaves only ``meta/info.json``: nothing was saved, and since
``lerobot-record`` refuses an existing ``--dataset.root``, the folder must go before recording there again.

``lerobot-record --resume=true`` cannot continue such a dataset: without ``meta/episodes`` LeRobot
looks for it on the Hub and fails. But the data is there, so this module rebuilds each lost
footer from the page headers (parquet's pages describe themselves; only the footer is lost),
keeps every episode whose rows and video frames are complete, and writes them with LeRobot's own
writer into a new, finalized dataset at the same root. That writer encodes the videos again: the
salvaged frames are close to the recorded ones, not identical (about 40 dB PSNR, measured on the
course's recordings). The original folder is moved aside to ``<root>.damaged-<time>`` first, never
deleted. A folder that a recorder still has files open in is refused: salvaging it would move it
from under the recorder.

Modules: ``thrift`` (the encoding of parquet footers), ``parquet_footer`` (rebuilding one from
page headers), ``recover`` (what survived, and the new dataset), ``__main__`` (the command).
"""

__all__ = ["AVOID_IT_NEXT_TIME", "NothingToSalvage", "SalvageReport", "StillRecording", "salvage"]


def __getattr__(name: str):
    """Import ``recover`` (and so LeRobot) on first use, so that ``--help`` answers at once."""
    if name in __all__:
        from course_lib.salvage import recover

        return getattr(recover, name)
    raise AttributeError(f"module 'course_lib.salvage' has no attribute {name!r}")
