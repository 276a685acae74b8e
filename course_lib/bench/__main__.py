"""``python -m course_lib.bench <stage> [options]``: measure one stage, print ``name=value`` lines.

Each stage lives in its own module (``course_lib/bench/<stage>.py``) with a ``main(argv)``; this
file only dispatches, so adding a stage's benchmark never touches another's.
"""

from __future__ import annotations

import importlib
import sys

STAGES = {
    "sim": "course_lib.bench.sim",
    "record": "course_lib.bench.record",
    "train": "course_lib.bench.train",
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in STAGES:
        print(f"usage: python -m course_lib.bench {{{'|'.join(STAGES)}}} [options]", file=sys.stderr)
        return 2
    stage = importlib.import_module(STAGES[argv[0]])
    return stage.main(argv[1:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
