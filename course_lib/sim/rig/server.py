"""The running rig: one simulation in real time, two servo buses on pseudo-terminals, a control socket.

Threads and what they share (everything under ``Rig.lock``, each holder keeping it briefly):

- the main thread runs :meth:`Rig.run`: it advances the physics by the wall time elapsed and
  lets the expert leader hand out its commands;
- each arm's ``PtyPort`` thread answers LeRobot's bus packets through the arms' shafts;
- the control socket serves each connection on its own thread (``control.py``);
- one render thread owns the OpenGL context and draws frames from a copy of the state, so a
  frame that takes milliseconds to draw never delays a bus reply.
"""

from __future__ import annotations

import fcntl
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import IO, Any

import mujoco
import numpy as np

from course_lib.sim.feetech import PtyPort, SimBus, SimServo
from course_lib.sim.rendering import RendererCache
from course_lib.sim.rig.arms import Arm, FollowerArm, LeaderArm, mount_offsets
from course_lib.sim.rig.control import ControlServer
from course_lib.sim.rig.expert_leader import ExpertLeader, RigScene
from course_lib.sim.rig.settings import ARMS, LEADER_MODES, RigSettings, StateFolder
from course_lib.sim.scene import CAMERAS, SO100Sim
from course_lib.sim.units import MOTOR_NAMES


class RigAlreadyRunning(ValueError):
    """Another rig owns the state folder: two rigs would fight over the same motors' memory.

    A ``ValueError``, so the command line reports it in one line, as a wrong argument."""


class SnapshotRenderer:
    """Draws the running scene from a copy of its state, always on the one thread that owns the GL context.

    The lock is held only to copy the joint positions; the drawing, which takes milliseconds,
    runs outside it. OpenGL contexts belong to the thread that made them, hence a one-thread pool.
    """

    def __init__(self, sim: SO100Sim, lock: threading.Lock):
        self._sim = sim
        self._lock = lock
        self._copy = mujoco.MjData(sim.model)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="rig-render")
        self._renderers: RendererCache | None = None

    def render(self, camera: str, height: int, width: int) -> np.ndarray:
        """An ``(height, width, 3)`` uint8 frame of ``camera`` as the scene is now."""
        if camera not in CAMERAS:
            raise ValueError(f"unknown camera {camera!r}; the rig's cameras: {', '.join(CAMERAS)}")
        if not (isinstance(height, int) and isinstance(width, int) and height > 0 and width > 0):
            raise ValueError(f"width and height must be positive whole numbers, got {width}x{height}")
        return self._pool.submit(self._draw, camera, height, width).result()

    def _draw(self, camera: str, height: int, width: int) -> np.ndarray:
        with self._lock:
            self._copy.qpos[:] = self._sim.data.qpos
        mujoco.mj_forward(self._sim.model, self._copy)
        if self._renderers is None:
            self._renderers = RendererCache(self._sim.model)
        return self._renderers.render(self._copy, camera, height, width)

    def close(self) -> None:
        if self._renderers is not None:
            self._pool.submit(self._renderers.close).result()
        self._pool.shutdown()


class Rig:
    """The virtual SO-100 rig: build it, :meth:`start` it, :meth:`run` it, :meth:`close` it."""

    def __init__(self, state: StateFolder, settings: RigSettings, leader: str = "hand",
                 seed: int | None = None, cube_color: str | None = None):
        self.state = state
        self.settings = settings
        self.lock = threading.Lock()
        self.stopping = threading.Event()
        self.sim = SO100Sim()
        self.follower = FollowerArm(self.sim, self.lock, settings.hand_speed_deg_s)
        self.leader = LeaderArm(self.lock, settings.hand_speed_deg_s)
        self.arms: dict[str, Arm] = {"follower": self.follower, "leader": self.leader}
        self.scene = RigScene(self.follower, settings.scene_seed if seed is None else seed,
                              cube_color or settings.cube_color)
        self.scene.new_scene()
        self.expert = ExpertLeader(self.scene, self.leader, settings.expert_pause_s)
        self.set_leader_mode(leader)
        self.renderer = SnapshotRenderer(self.sim, self.lock)
        self.servos: dict[str, list[SimServo]] = {}
        self.buses: dict[str, SimBus] = {}
        self.ports: dict[str, PtyPort] = {}
        self._lock_file: IO[str] | None = None
        self._unsaved: set[str] = set()  # arms whose motors' memory changed since it was last saved
        self._control: ControlServer | None = None

    # ----- life cycle ------------------------------------------------------------------------
    def start(self, forget_motors: bool = False) -> None:
        """Claim the state folder, power the motors (with their memory), open the ports and the socket."""
        self.state.path.mkdir(parents=True, exist_ok=True)
        self._claim_state_folder()
        for arm in ARMS:
            if forget_motors:
                self.state.motors(arm).unlink(missing_ok=True)
            self._power_motors(arm)
            self.ports[arm] = PtyPort(self.buses[arm], link=self.state.port_link(arm))
            self.ports[arm].start()
        self._control = ControlServer(self.state.socket, self)
        self._control.start()

    def _claim_state_folder(self) -> None:
        """Lock ``rig.pid`` for as long as this process lives (the lock dies with it, even on a crash)."""
        lock_file = open(self.state.lock, "a+")
        try:
            fcntl.flock(lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock_file.close()
            owner = self.state.running_pid()
            raise RigAlreadyRunning(
                f"a rig (pid {owner}) already runs on {self.state.path}: use it, or stop it first "
                f"(kill {owner}, or the 'shutdown' command)"
            ) from None
        lock_file.truncate(0)
        lock_file.write(f"{os.getpid()}\n")
        lock_file.flush()
        self._lock_file = lock_file

    def _power_motors(self, arm: str) -> None:
        """Six servos on the arm's shafts; their memory comes back from the last run, if any."""
        offsets = mount_offsets(self.settings.mount_seed, arm)
        self.servos[arm] = [
            SimServo(motor_id, shaft, offset)
            for motor_id, shaft, offset in zip(range(1, len(MOTOR_NAMES) + 1), self.arms[arm].shafts, offsets)
        ]
        memory = self.state.motors(arm)
        # Saved after every EEPROM write (a calibration, an ID), so a restarted rig is the same arm; by
        # the main loop, not in the bus thread, where a slow disk would delay the reply past the driver's timeout.
        self.buses[arm] = SimBus(self.servos[arm], on_persist=lambda bus: self._unsaved.add(arm))
        if memory.exists():
            self.buses[arm].load_state(memory)
        else:
            self.buses[arm].save_state(memory)

    def run(self) -> None:
        """Advance the world with the wall clock until :attr:`stopping` is set."""
        step_s = self.sim.model.opt.timestep
        owed_s, last = 0.0, time.perf_counter()
        while not self.stopping.wait(self.settings.physics_tick_s):
            now = time.perf_counter()
            # After a stall the world slows down rather than jumping (as so100_sim's MAX_CATCH_UP_S).
            owed_s = min(owed_s + now - last, self.settings.max_catch_up_s)
            last = now
            n_steps = int(owed_s / step_s)
            owed_s -= n_steps * step_s
            with self.lock:
                self.follower.advance(n_steps)
                self.leader.advance(n_steps * step_s)
            self.expert.tick(self.lock)
            self._save_changed_memories()

    def _save_changed_memories(self) -> None:
        while self._unsaved:
            arm = self._unsaved.pop()
            self.buses[arm].save_state(self.state.motors(arm))

    def close(self) -> None:
        """Stop serving, save the motors' memory, free the ports, the socket and the state folder."""
        self.stopping.set()
        if self._control is not None:
            self._control.stop()
        for port in self.ports.values():
            port.stop()  # also removes its link
        for arm, bus in self.buses.items():
            bus.save_state(self.state.motors(arm))
        self.renderer.close()
        self.sim.close()
        if self._lock_file is not None:
            self._lock_file.close()

    # ----- what the control socket asks for ----------------------------------------------------
    def set_leader_mode(self, mode: str) -> None:
        if mode not in LEADER_MODES:
            raise ValueError(f"unknown leader mode {mode!r}; modes: {', '.join(LEADER_MODES)}")
        with self.lock:
            self.expert.set_active(mode == "expert")

    def status(self) -> dict[str, Any]:
        """What a client needs to find its way: pid, ports, the leader's mode, the scene, the motors."""
        with self.lock:
            return {
                "pid": os.getpid(),
                "ports": {arm: str(port.path) for arm, port in self.ports.items()},
                "links": {arm: str(self.state.port_link(arm)) for arm in self.ports},
                "leader": "expert" if self.expert.active else "hand",
                "sim_time_s": self.follower.elapsed_s,
                "scene": {"seed": self.scene.seed, "scenes": self.scene.scenes, "cube_color": self.scene.cube_color,
                          "task_done": self.sim.is_success(self.scene.cube_color)},
                "torque_on": {name: dict(zip(MOTOR_NAMES, arm.torque_on.tolist())) for name, arm in self.arms.items()},
                "unplugged": {arm: [m for m, s in zip(MOTOR_NAMES, servos) if s.unplugged]
                              for arm, servos in self.servos.items()},
                "cameras": list(CAMERAS),
                "fps": self.settings.fps,
            }
