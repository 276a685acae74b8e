"""``python -m course_lib.salvage DATASET_ROOT``: exit 0 when the dataset loads (as it was, or
salvaged), 1 when nothing could be kept, 2 for a wrong argument."""

from __future__ import annotations

import sys
from pathlib import Path

from course_lib import cli


def main(argv: list[str]) -> int:
    parser = cli.parser("Rebuild a finalized LeRobot dataset from what a killed lerobot-record left. "
                        "The original folder is kept aside as <root>.damaged-<time>.",
                        prog="python -m course_lib.salvage")
    parser.add_argument("root", type=Path, help="the dataset's folder (--dataset.root of lerobot-record)")
    args = parser.parse_args(argv)
    from course_lib.salvage.recover import AVOID_IT_NEXT_TIME, NothingToSalvage, salvage  # LeRobot: slow import

    try:
        report = salvage(args.root)
    except NothingToSalvage as error:
        print(f"{error.report}\nNothing can be salvaged: {error}. The folder was left as it was.\n"
              f"{error.how_to_start_over()}\n{AVOID_IT_NEXT_TIME}")
        return 1
    print(report)
    if report.salvaged:
        print(AVOID_IT_NEXT_TIME)
    return 0


if __name__ == "__main__":
    sys.exit(cli.run(main))
