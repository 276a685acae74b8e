"""Self-checks for the notebooks' exercises.

Each checker takes the learner's answer and prints one line: ``✓`` right, ``✗`` wrong (with a
hint), or ``…`` not attempted yet (the answer is still ``None``). It returns whether the answer is
right, and never raises, so a notebook always runs top to bottom — a workshop can start anywhere.
"""

from __future__ import annotations

import numpy as np


def _report(ok: bool | None, success: str, hint: str) -> bool:
    if ok is None:
        print(f"… not attempted yet. Hint: {hint}")
        return False
    print(f"✓ {success}" if ok else f"✗ not yet. Hint: {hint}")
    return ok


def check_wrist_frame(frame: np.ndarray | None, height: int, width: int) -> bool:
    """00_setup, exercise 1: a wrist-camera frame at the scale's size."""
    hint = 'render with sim.render("wrist", height, width); the result is an (H, W, 3) uint8 array'
    if frame is None:
        return _report(None, "", hint)
    frame = np.asarray(frame)
    shape_ok = frame.shape == (height, width, 3) and frame.dtype == np.uint8
    return _report(shape_ok and frame.std() > 0, f"a {height}×{width} colour image from the wrist camera", hint)


def check_pan_angle(measured_pan_deg: float | None, commanded_deg: float = 45.0) -> bool:
    """00_setup, exercise 2: the shoulder reached the commanded pan angle (in degrees)."""
    hint = (f"step the env with an action whose first value (shoulder_pan, degrees) is {commanded_deg:g} "
            "for about a second, then read obs['agent_pos'][0]")
    if measured_pan_deg is None:
        return _report(None, "", hint)
    error = abs(float(measured_pan_deg) - commanded_deg)
    return _report(error < 2.0, f"the shoulder is at {float(measured_pan_deg):.1f}° (within 2° of the target)", hint)
