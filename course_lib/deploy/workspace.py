"""The arm's surroundings as the safety filter sees them: keep-out boxes, the grasp point's position, contact force.

Why a module of its own: this is the geometry and physics (MuJoCo) behind two of the safety filter's
rules, apart from the rules themselves (:mod:`course_lib.deploy.safety`), which are plain numpy:

* :class:`KeepOutBox`: an axis-aligned box the grasp point must stay out of (the bin's walls and floor,
  read from the course's scene by :func:`scene_keep_out_boxes`), and whether a straight move touches it;
* :class:`ForwardKinematics`: where a joint vector puts the grasp point, on a private copy of the model, so
  asking never disturbs the simulation being run;
* :func:`arm_contact_force`: how hard the simulated arm presses on the table or the bin (the contact e-stop).

Units are LeRobot's (see ``course_lib.sim.units``): degrees for the five body joints, 0-100 for the
gripper, in the order of ``MOTOR_NAMES``; positions are metres in the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import mujoco
import numpy as np

from course_lib.sim.scene import MODEL_PATH, SO100Sim
from course_lib.sim.units import MOTOR_NAMES, lerobot_to_sim

N_JOINTS = len(MOTOR_NAMES)


@dataclass(frozen=True)
class KeepOutBox:
    """An axis-aligned box (world frame, metres) that the grasp point must stay out of."""

    name: str
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]

    def contains(self, point: np.ndarray, margin: float) -> bool:
        """Whether ``point`` lies inside the box grown by ``margin`` on every side."""
        lower, upper = np.array(self.lower) - margin, np.array(self.upper) + margin
        return bool(np.all(point >= lower) and np.all(point <= upper))

    def segment_touches(self, start: np.ndarray, end: np.ndarray, margin: float) -> bool:
        """Whether the straight line from ``start`` to ``end`` touches the box grown by ``margin``.

        The slab test: along each axis the line is inside the box's slab for one interval of the
        line parameter t in [0, 1]; the line touches the box when the three intervals overlap.
        """
        lower, upper = np.array(self.lower) - margin, np.array(self.upper) + margin
        t_enter, t_exit = 0.0, 1.0
        for axis in range(3):
            delta = end[axis] - start[axis]
            if delta == 0.0:
                if not lower[axis] <= start[axis] <= upper[axis]:
                    return False  # parallel to this slab and outside it
                continue
            t_a, t_b = (lower[axis] - start[axis]) / delta, (upper[axis] - start[axis]) / delta
            t_enter, t_exit = max(t_enter, min(t_a, t_b)), min(t_exit, max(t_a, t_b))
            if t_enter > t_exit:
                return False
        return True


@cache
def scene_model() -> mujoco.MjModel:
    """The course's SO-100 scene, loaded once and shared read-only by every ``ForwardKinematics``."""
    return mujoco.MjModel.from_xml_path(str(MODEL_PATH))


def bin_keep_out_boxes(model: mujoco.MjModel) -> tuple[KeepOutBox, ...]:
    """Every box of the model's ``bin`` body (four walls and the floor) as a keep-out box.

    The bin's inside is not among them: reaching down into it is the task. Only its walls and
    floor are, so the grasp point may enter through the open top but not through a wall.
    """
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    bin_body = model.body("bin")
    boxes = []
    for geom in np.flatnonzero(model.geom_bodyid == bin_body.id):
        if not np.allclose(data.geom_xmat[geom], np.eye(3).ravel()):
            raise ValueError(
                f"bin geom {geom} is rotated, but keep-out boxes are axis-aligned; "
                f"describe it with an axis-aligned KeepOutBox in SafetyConfig(keep_out_boxes=...)"
            )
        center, half_size = data.geom_xpos[geom], model.geom_size[geom]
        name = model.geom(geom).name or _wall_name(center - data.xpos[bin_body.id])
        lower, upper = tuple((center - half_size).tolist()), tuple((center + half_size).tolist())
        boxes.append(KeepOutBox(name, lower, upper))
    return tuple(boxes)


def _wall_name(offset: np.ndarray) -> str:
    """Name a bin wall after the side it stands on, e.g. "bin +x wall", from its offset to the centre."""
    axis = int(np.argmax(np.abs(offset[:2])))
    return f"bin {'+' if offset[axis] > 0 else '-'}{'xy'[axis]} wall"


def scene_keep_out_boxes() -> tuple[KeepOutBox, ...]:
    """The keep-out boxes of the course's scene (the default of ``SafetyConfig.keep_out_boxes``)."""
    return bin_keep_out_boxes(scene_model())


class ForwardKinematics:
    """Where the grasp point is for a joint vector, without touching the simulation being run.

    It owns a private ``MjData``, so asking "where would this action put the jaws?" never disturbs
    the physics state, and it calls ``mj_kinematics`` only (positions of all bodies from the joint
    angles, no dynamics, no physics step): a few microseconds.
    """

    def __init__(self, model: mujoco.MjModel | None = None) -> None:
        self._model = scene_model() if model is None else model
        self._data = mujoco.MjData(self._model)
        self._arm_qpos = np.array([self._model.joint(name).qposadr[0] for name in MOTOR_NAMES])
        self._grasp_site = self._model.site("grasp").id

    def grasp_position(self, joints: np.ndarray) -> np.ndarray:
        """World position (metres) of the grasp point for ``joints`` in LeRobot units."""
        self._data.qpos[self._arm_qpos] = lerobot_to_sim(as_joint_vector(joints, "joints"))
        mujoco.mj_kinematics(self._model, self._data)
        return self._data.site_xpos[self._grasp_site].copy()


def arm_contact_force(sim: SO100Sim) -> float:
    """The largest normal force (N) the arm exerts on the table or the bin right now.

    Only contacts between an arm geom and the table or a bin geom count. Contacts with the cubes
    are left out: squeezing a cube between the jaws (or nudging one) is the task, not a crash.
    The normal component is the first of the six numbers ``mj_contactForce`` returns (in the
    contact's own frame); the largest one over all contacts is what a crash shows first.
    """
    model, data = sim.model, sim.data
    arm_root = model.body("base").id
    is_arm = model.body_rootid[model.geom_bodyid] == arm_root
    is_table = np.arange(model.ngeom) == model.geom("table").id
    is_obstacle = is_table | (model.geom_bodyid == model.body("bin").id)
    force = np.zeros(6)
    largest = 0.0
    for index, contact in enumerate(data.contact[: data.ncon]):
        pair = (contact.geom1, contact.geom2)
        if (is_arm[pair[0]] and is_obstacle[pair[1]]) or (is_arm[pair[1]] and is_obstacle[pair[0]]):
            mujoco.mj_contactForce(model, data, index, force)
            largest = max(largest, float(force[0]))
    return largest


def as_joint_vector(values: np.ndarray, name: str) -> np.ndarray:
    """``values`` as a float array of shape (6,), or a ValueError naming the expected shape."""
    vector = np.asarray(values, dtype=np.float64)
    if vector.shape != (N_JOINTS,):
        raise ValueError(
            f"{name} must have shape ({N_JOINTS},), one value per joint {list(MOTOR_NAMES)} in LeRobot "
            f"units, got shape {vector.shape}; pass one action at a time (chunk[i], not the whole chunk)"
        )
    return vector
