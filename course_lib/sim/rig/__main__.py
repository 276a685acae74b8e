"""``python -m course_lib.sim.rig``: run the virtual SO-100 rig until Ctrl-C, SIGTERM or ``shutdown``."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

from course_lib import cli
from course_lib.config import load_config
from course_lib.scheduling import normal_priority
from course_lib.sim.rig.settings import LEADER_MODES, StateFolder, load_settings
from course_lib.sim.scene import CUBE_COLORS


def main(argv: list[str]) -> int:
    parser = cli.parser(
        "Run a simulated SO-100 rig that LeRobot's real drivers talk to: the follower's and the leader's "
        "servo buses on pseudo-terminals, and cameras (type so100_rig) filming the scene.",
        prog="python -m course_lib.sim.rig",
    )
    parser.add_argument("--state-dir", type=Path, default=None,
                        help="where the motors' memory, the ports' links and the control socket live "
                             "(default: <COURSE_WORKSPACE>/rig)")
    parser.add_argument("--leader", choices=LEADER_MODES, default="hand",
                        help="who moves the leader arm: the hand (RigClient.hand) or a scripted expert "
                             "that demonstrates the task (default: hand)")
    parser.add_argument("--seed", type=int, default=None,
                        help="scene k is laid out with seed + k (default: scene_seed in data/rig.json)")
    parser.add_argument("--cube-color", choices=CUBE_COLORS, default=None,
                        help="the cube the expert picks (default: cube_color in data/rig.json)")
    parser.add_argument("--reset", action="store_true",
                        help="forget the motors' memory: factory-fresh motors, to be calibrated again")
    args = parser.parse_args(argv)
    from course_lib.sim.rig.server import Rig  # the simulation and the servo bus: slower imports

    normal_priority()  # a rig started by a real-time process would outrun the driver it must answer
    rig = Rig(StateFolder.resolve(args.state_dir), load_settings(), args.leader, args.seed, args.cube_color)
    for stop_signal in (signal.SIGINT, signal.SIGTERM):  # Ctrl-C, kill: finish the loop, then close cleanly
        signal.signal(stop_signal, lambda *_: rig.stopping.set())
    try:
        rig.start(forget_motors=args.reset)
        print(welcome(rig.status(), rig.state), flush=True)
        rig.run()
    finally:
        rig.close()
    print(f"rig stopped; the motors' memory is saved in {rig.state.path}", flush=True)
    return 0


def welcome(status: dict, state: StateFolder) -> str:
    """What to paste where: the ports, the course's environment variables, LeRobot commands to try."""
    follower, leader = status["links"]["follower"], status["links"]["leader"]
    rig_option = "" if state == StateFolder.resolve() else f", rig: {state.path}"
    camera = f"--robot.cameras='{{front: {{type: so100_rig, width: 128, height: 96{rig_option}}}}}'"
    robot = f"--robot.type=so100_follower --robot.port={follower} --robot.id=follower"
    teleop = f"--teleop.type=so100_leader --teleop.port={leader} --teleop.id=leader"
    return "\n".join([
        f"SO-100 rig running (pid {status['pid']}), state in {state.path}",
        f"  follower arm: {status['ports']['follower']}  (stable link: {follower})",
        f"  leader arm:   {status['ports']['leader']}  (stable link: {leader}), moved by: {status['leader']}",
        f"  cameras:      {', '.join(status['cameras'])} (type so100_rig)",
        "Keep the simulated arms' calibration files apart from a real arm's (LeRobot's default folder):",
        f"  export HF_LEROBOT_CALIBRATION={load_config().workspace / 'calibration'}",
        "For the course's notebooks:",
        f"  export COURSE_HARDWARE=1 COURSE_ROBOT_PORT={follower} COURSE_LEADER_PORT={leader} COURSE_CAMERA_TYPE=so100_rig",
        "Try:",
        f"  lerobot-calibrate {robot}",
        f"  lerobot-calibrate {teleop}",
        f"  lerobot-teleoperate {robot} {teleop} {camera}",
        "Stop with Ctrl-C.",
    ])


if __name__ == "__main__":
    sys.exit(cli.run(main))
