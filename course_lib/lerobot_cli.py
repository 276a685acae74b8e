"""Run LeRobot's command-line tools from Python, the way a learner would type them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def run_lerobot_cli(command: list[str], **environment: str) -> str:
    """Run a LeRobot command from Python with this environment's scripts; raise with its last lines."""
    executable = Path(sys.executable).with_name(command[0])
    run = subprocess.run([str(executable), *command[1:]], capture_output=True, text=True,
                         env={**os.environ, **environment})
    if run.returncode != 0:
        tail = "\n".join((run.stdout + run.stderr).strip().splitlines()[-15:])
        raise RuntimeError(f"{command[0]} failed (exit {run.returncode}):\n{tail}")
    return run.stdout + run.stderr
