"""Run the real ``lerobot-calibrate`` on the simulated rig, with a scripted hand answering its prompts.

The command is interactive: it asks for the arm in its middle pose and ENTER, then draws a live
table of each motor's lowest and highest reading while the person moves every joint end to end,
until ENTER again. Here a thread gathers the command's output as it comes (a prompt waiting for
ENTER has no newline yet, so reading by lines would wait forever), and the main thread moves the
rig's joints through ``RigClient`` and types ENTER when the prompt asks for it. Nothing of
LeRobot is patched: the same command, prompts and file as on a real arm.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from course_lib.calibration.files import ARM_OF_KIND, Kind, calibrate_command, calibration_path
from course_lib.scheduling import normal_priority
from course_lib.sim.units import JOINT_LIMITS, MOTOR_NAMES

FULL_TURN_MOTOR = "wrist_roll"  # LeRobot records no range for it: it gets the whole turn, 0..4095
MIDDLE_POSE: dict[str, float] = {motor: 0.0 for motor in MOTOR_NAMES} | {"gripper": 50.0}
HAND_SPEED_DEG_S = 180.0  # a brisk hand; the rig's default (90) makes every sweep twice as long
DWELL_S = 0.3  # at each end of a joint's travel, so that the live table (~30 samples/s) sees it

# What lerobot-calibrate prints when it waits for the person at the arm.
USE_FILE_PROMPT = "or type 'c' and press ENTER to run calibration"
MIDDLE_PROMPT = "to the middle of its range of motion and press ENTER"
RANGE_TABLE = "NAME "  # the header of the live min/max table: recording has started
SAVED = re.compile(r"Calibration saved to (\S+\.json)")
CURSOR_UP = re.compile(r"\x1b\[(\d*)A")


def terminal_screen(output: str) -> str:
    """What a terminal shows after printing ``output``.

    The range table redraws itself in place (cursor up, then overwrite) many times a second, so the
    raw output holds it hundreds of times; a terminal, and this function, keep only the last one.
    """
    lines, row = [""], 0
    for piece in re.split(r"(\x1b\[\d*A|\n|\r)", output):
        if piece == "\n":
            row += 1
            lines += [""] * (row + 1 - len(lines))
        elif piece == "\r":
            lines[row] = ""
        elif up := CURSOR_UP.fullmatch(piece):
            row = max(0, row - int(up.group(1) or 1))
        else:
            lines[row] = piece + lines[row][len(piece):]
    return "\n".join(lines).rstrip()


class _Conversation:
    """A running command's output, gathered by a thread, so that waiting for a prompt never blocks."""

    def __init__(self, process: subprocess.Popen, timeout_s: float):
        self.process, self.deadline = process, time.monotonic() + timeout_s
        self.output, self._searched_to = "", 0
        self._lock = threading.Lock()  # the gatherer and answer() both add to the output
        self._gatherer = threading.Thread(target=self._gather, daemon=True)
        self._gatherer.start()

    def _gather(self) -> None:
        while chunk := os.read(self.process.stdout.fileno(), 65536):  # whatever has arrived, newline or not
            with self._lock:
                self.output += chunk.decode(errors="replace")

    def wait_for(self, *texts: str) -> str:
        """Wait until one of ``texts`` appears after the previous match, and return it."""
        while not (found := sorted((at, text) for text in texts
                                   if (at := self.output.find(text, self._searched_to)) >= 0)):
            self.check_running()
            time.sleep(0.02)
        at, text = found[0]
        self._searched_to = at + len(text)
        return text

    def check_running(self) -> None:
        """Raise, with what the command printed last, if it has stopped or run out of time."""
        if self.process.poll() is not None:
            self._gatherer.join(timeout=2)
            raise RuntimeError(f"lerobot-calibrate stopped (exit {self.process.returncode}) before it was done; "
                               f"its last lines:\n{self.tail()}")
        if time.monotonic() > self.deadline:
            self.process.kill()
            raise TimeoutError(f"lerobot-calibrate did not finish in time; its last lines:\n{self.tail()}")

    def answer(self, line: str = "", echo: bool = True) -> None:
        """Type ``line`` and press ENTER; ``echo`` shows it in the output, as a terminal would after a prompt."""
        try:
            self.process.stdin.write(f"{line}\n".encode())
            self.process.stdin.flush()
        except BrokenPipeError:  # it has just exited: say why
            self.process.wait(timeout=5)
            self.check_running()
        if echo:
            with self._lock:
                self.output += f"{line}\n"

    def finish(self) -> None:
        """Wait for the command to exit; raise unless it succeeded."""
        while self.process.poll() is None and time.monotonic() < self.deadline:
            time.sleep(0.05)
        self._gatherer.join(timeout=2)
        if self.process.poll() != 0:
            self.check_running()

    def close(self) -> None:
        """Stop the command if it still runs, and wait until its last output is gathered."""
        if self.process.poll() is None:
            self.process.kill()
        self._gatherer.join(timeout=5)  # the pipe ends when the process does

    def tail(self, lines: int = 20) -> str:
        return "\n".join(terminal_screen(self.output).splitlines()[-lines:])


@dataclass
class CalibrationRun:
    """A finished ``lerobot-calibrate``: the file it saved, what a terminal showed, how long it took."""

    path: Path
    transcript: str
    seconds: float


def calibrate_with_scripted_hand(kind: Kind, port: str, arm_id: str, rig_client, calibration_dir: Path | str,
                                 recalibrate: bool = True, timeout_s: float = 120.0) -> CalibrationRun:
    """Run ``lerobot-calibrate`` on a rig's arm (``kind`` robot: the follower; teleop: the leader).

    When a calibration file exists LeRobot first asks whether to use it: ``recalibrate`` answers
    ``c`` (measure again); otherwise ENTER, and LeRobot writes the file's values into the motors.
    """
    arm, start = ARM_OF_KIND[kind], time.perf_counter()
    command = calibrate_command(kind, port, arm_id)
    environment = {**os.environ, "HF_LEROBOT_CALIBRATION": str(calibration_dir), "HF_HUB_OFFLINE": "1",
                   "PYTHONUNBUFFERED": "1"}  # the live table must arrive as it is drawn, not in blocks
    print(f"[{arm}] $ {' '.join(command)}")
    normal_priority()  # a real-time lerobot-calibrate would starve the rig it busy-waits on
    with subprocess.Popen([str(Path(sys.executable).with_name(command[0])), *command[1:]], env=environment,
                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT) as process:
        talk = _Conversation(process, timeout_s)
        try:
            _answer_prompts(talk, rig_client, arm, recalibrate)
        finally:
            talk.close()
    saved = SAVED.findall(talk.output)
    path = Path(saved[-1]) if saved else calibration_path(calibration_dir, kind, arm_id)
    seconds = time.perf_counter() - start
    print(f"[{arm}] done in {seconds:.0f} s: {path}")
    return CalibrationRun(path, terminal_screen(talk.output), seconds)


def _answer_prompts(talk: _Conversation, rig_client, arm: str, recalibrate: bool) -> None:
    """Answer whatever lerobot-calibrate asks, until it has exited."""
    if talk.wait_for(USE_FILE_PROMPT, MIDDLE_PROMPT) == USE_FILE_PROMPT:
        print(f"[{arm}] a calibration file exists: "
              + ("measuring again ('c')" if recalibrate else "writing it into the motors (ENTER)"))
        talk.answer("c" if recalibrate else "")
        if not recalibrate:
            talk.finish()
            return
        talk.wait_for(MIDDLE_PROMPT)
    _move_as_asked(talk, rig_client, arm)
    talk.finish()


def _move_as_asked(talk: _Conversation, rig_client, arm: str) -> None:
    """The middle pose, ENTER; then every joint but the wrist roll from end to end and back, ENTER."""
    print(f"[{arm}] step 1/2: all joints to the middle of their range (0°, gripper 50), ENTER")
    rig_client.move_by_hand(arm, MIDDLE_POSE, speed_deg_s=HAND_SPEED_DEG_S)
    talk.answer()
    talk.wait_for(RANGE_TABLE)
    for motor in (motor for motor in MOTOR_NAMES if motor != FULL_TURN_MOTOR):
        low, high = JOINT_LIMITS[motor]
        print(f"[{arm}] step 2/2: {motor} {low:g} → {high:g} → {MIDDLE_POSE[motor]:g}")
        for target in (low, high, MIDDLE_POSE[motor]):
            rig_client.move_by_hand(arm, {motor: target}, speed_deg_s=HAND_SPEED_DEG_S)
            time.sleep(DWELL_S)
            talk.check_running()
    talk.answer(echo=False)  # the live table redraws over wherever a terminal would echo it
