"""A virtual SO-100 rig that LeRobot's own drivers talk to, as to real hardware.

``python -m course_lib.sim.rig`` runs the simulated arm in real time in its own process and
exposes what a real rig has: the follower arm's Feetech servo bus and a leader arm's bus, each on
a pseudo-terminal (``/dev/pts/N``: a serial port, to LeRobot), and cameras filming the scene
(``--robot.cameras='{front: {type: so100_rig}}'``). ``lerobot-calibrate``, ``lerobot-teleoperate``
and ``lerobot-record`` then run unchanged, with ``--robot.type=so100_follower``.

Modules: ``arms`` (the servos' shafts over the simulation), ``expert_leader`` (a scripted person
at the leader arm), ``server`` and ``control`` (the rig process and its control socket),
``protocol`` (the socket's JSON lines), ``settings`` (``data/rig.json``, the state folder),
``client`` (:class:`RigClient`, :func:`start_rig`), ``camera`` (the LeRobot camera plugin),
``lerobot_ports`` (what LeRobot's Feetech driver needs on a rig's ports, installed on import: any
process that imports this package may drive a rig with LeRobot, and LeRobot's commands import it
through the camera plugin).
"""

from course_lib.sim.rig import lerobot_ports
from course_lib.sim.rig.client import RigClient, RigError, RigNotRunning, RigProcess, start_rig

lerobot_ports.install()

__all__ = ["RigCamera", "RigCameraConfig", "RigClient", "RigError", "RigNotRunning", "RigProcess", "start_rig"]


def __getattr__(name: str):
    """``RigCamera`` and its config, imported on first use: they need LeRobot, which the rig itself does not.

    LeRobot looks for ``RigCamera`` here, in the package of ``RigCameraConfig`` (see ``camera.py``).
    """
    if name in ("RigCamera", "RigCameraConfig"):
        from course_lib.sim.rig import camera

        return getattr(camera, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
