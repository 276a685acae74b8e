"""The rig's scene and the scripted demonstrator that can move its leader arm (``--leader=expert``).

With a person at the rig, the person moves the leader and lays out the cubes again between
recordings. ``ExpertLeader`` plays that person. It follows lerobot-record's announcements, which
the rig's camera plugin forwards as *cues*: ``reset`` lays out a new scene and brings the leader
home, ``episode`` plans one pick-and-place from the scene as it is and plays it on the leader,
command by command at the control rate of simulated time. ``lerobot-teleoperate`` announces
nothing; until a first cue arrives the expert loops by itself: demo, short pause, new scene, demo.
A new scene puts the follower home, so the loop waits before laying one out while a hand holds the
follower (``lerobot-calibrate`` with the scripted hand): it goes on once the follower's motors
drive it again, i.e. when a teleoperation connects.

The follower copies the leader only through LeRobot (teleoperate or record), exactly as on
hardware: the expert never touches the follower's motors.
"""

from __future__ import annotations

import threading

import mujoco
import numpy as np

from course_lib.sim.expert import ScriptedExpert
from course_lib.sim.rig.arms import FollowerArm, LeaderArm
from course_lib.sim.scene import HOME_POSE, SO100Sim, check_color
from course_lib.sim.units import MOTOR_NAMES

CUES: tuple[str, ...] = ("episode", "reset")


class RigScene:
    """The follower's scene; scene ``k`` is laid out with ``seed + k``, like ``SimSession.new_scene``."""

    def __init__(self, follower: FollowerArm, seed: int, cube_color: str):
        check_color(cube_color)
        self.follower = follower
        self.sim = follower.sim
        self.seed = seed
        self.cube_color = cube_color
        self.scenes = 0

    def new_scene(self, seed: int | None = None, cube_color: str | None = None) -> None:
        """Lay out the next scene; a ``seed`` restarts the sequence there, a colour changes the task."""
        if cube_color is not None:
            check_color(cube_color)
            self.cube_color = cube_color
        if seed is not None:
            self.seed, self.scenes = int(seed), 0
        self.sim.reset(seed=self.seed + self.scenes, cube_color=self.cube_color)
        self.scenes += 1
        self.follower.after_scene_reset()


class ExpertLeader:
    """Moves the leader like a demonstrator: one pick-and-place per ``episode`` cue."""

    def __init__(self, scene: RigScene, leader: LeaderArm, pause_s: float):
        self.scene = scene
        self.leader = leader
        self.pause_s = pause_s
        self.active = False
        self._planner = SO100Sim()  # a copy of the scene to plan on without holding the rig's lock
        self._arm_qpos = np.array([scene.sim.model.joint(m).qposadr[0] for m in MOTOR_NAMES])
        self._pending: list[str] = []  # cues not acted on yet, oldest first
        self._cued = False
        self._demo_scene = -1  # the scene the last demo was planned in: its cube may be in the bin
        self._plan: ScriptedExpert | None = None
        self._next_command_s = 0.0
        self._plan_end_s = 0.0

    def set_active(self, active: bool) -> None:
        """Take the leader (``True``) or leave it to the hand where it is; either way, start afresh."""
        self.active, self._pending, self._cued, self._plan = active, [], False, None

    def cue(self, kind: str) -> None:
        """lerobot-record announced an episode or a reset: acted on in order, one per tick.

        Ignored while the hand moves the leader: the person at the rig hears the announcements.
        """
        if kind not in CUES:
            raise ValueError(f"unknown cue {kind!r}; cues: {', '.join(CUES)}")
        if self.active:
            self._pending.append(kind)
            self._cued = True

    def tick(self, lock: threading.Lock) -> None:
        """Act on cues and hand the leader the commands due; planning runs outside ``lock``."""
        with lock:
            if not self.active:
                return
            cues = self._cues_due()
            if "reset" in cues:
                self.scene.new_scene()
                self.leader.place(HOME_POSE)
                self._plan = None
            if "episode" in cues:
                self._copy_scene_to_planner()
        plan = ScriptedExpert(self._planner, self.scene.cube_color) if "episode" in cues else None
        with lock:
            if plan is not None:
                self._start(plan)
            self._hand_out_commands()

    def _cues_due(self) -> list[str]:
        """The oldest pending cue, or, before any cue ever came, the next step of the self-running loop.

        An episode in a scene a demo already used starts with a new scene: its cube may be in the bin.
        The loop lays out no new scene under a hand at the follower: it would pull the arm out of it.
        """
        if self._pending:
            cue = self._pending.pop(0)
            scene_used = self._demo_scene == self.scene.scenes
            return ["reset", cue] if cue == "episode" and scene_used else [cue]
        if self._cued:
            return []
        if self._plan is None:
            return ["episode"]
        if self._now_s() >= self._plan_end_s + self.pause_s and not self.scene.follower.in_hand:
            return ["reset", "episode"]
        return []

    def _copy_scene_to_planner(self) -> None:
        """The follower's scene with the arm where the leader is: the plan starts from the leader's pose."""
        self._planner.data.qpos[:] = self.scene.sim.data.qpos
        self._planner.data.qpos[self._arm_qpos] = np.deg2rad(self.leader.angles_deg())
        mujoco.mj_forward(self._planner.model, self._planner.data)

    def _start(self, plan: ScriptedExpert) -> None:
        self._plan, self._demo_scene = plan, self.scene.scenes
        self._next_command_s = self._now_s()
        self._plan_end_s = self._next_command_s + plan.n_planned_steps * self.scene.sim.control_dt

    def _now_s(self) -> float:
        return self.scene.follower.elapsed_s

    def _hand_out_commands(self) -> None:
        """Every command whose time has come; after a stall only the latest one shows."""
        while self._plan is not None and not self._plan.done and self._now_s() >= self._next_command_s:
            self.leader.place(self._plan.act())
            self._next_command_s += self.scene.sim.control_dt
