"""The table frame that cube positions are given in (``--positions FILE``), drawn from the simulator itself.

``python -m course_lib.evaluate.table_frame docs/table_frame.png`` redraws the README's figure.
Everything on it is read from the scene (the bin, the front camera) or from the constants that
``course_lib.sim.scene.check_cube_xy`` checks, so the figure cannot drift from what the simulator accepts.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np


def reachable_outline(points: int = 60) -> np.ndarray:
    """The boundary ``(N, 2)`` of the sector a top-down grasp reaches (before the bin is cut out)."""
    from course_lib.sim.scene import CUBE_AZIMUTH_RANGE, CUBE_RADIUS_RANGE

    angles = np.linspace(*CUBE_AZIMUTH_RANGE, points)
    outer = CUBE_RADIUS_RANGE[1] * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    inner = CUBE_RADIUS_RANGE[0] * np.stack([np.cos(angles[::-1]), np.sin(angles[::-1])], axis=1)
    return np.concatenate([outer, inner, outer[:1]])


def plot_table_frame(positions: list[tuple[float, float]] | None = None):
    """Top view of the table: the frame's axes, where cubes may lie, the bin, the camera, and ``positions``.

    ``positions`` default to the ``spatial`` suite's own (``course_lib.scenes.EDGE_POSITIONS``).
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from course_lib.scenes import EDGE_POSITIONS
    from course_lib.sim import SO100Sim
    from course_lib.sim.scene import BIN_CLEARANCE

    sim = SO100Sim()
    bin_xy = sim.bin_center()[:2]
    bin_half = float(sim.model.geom("bin_floor").size[0])
    camera_xy = sim.model.camera("front").pos[:2]
    positions = list(positions or EDGE_POSITIONS)

    fig, ax = plt.subplots(figsize=(6.5, 6.5))
    outline = reachable_outline()
    ax.fill(outline[:, 0], outline[:, 1], color="tab:green", alpha=0.15, label="cubes may lie here")
    ax.add_patch(Rectangle(bin_xy - BIN_CLEARANCE, 2 * BIN_CLEARANCE, 2 * BIN_CLEARANCE, color="white", zorder=1))
    ax.add_patch(Rectangle(bin_xy - BIN_CLEARANCE, 2 * BIN_CLEARANCE, 2 * BIN_CLEARANCE, fill=False, ls=":",
                           color="tab:gray", zorder=2, label=f"too close to the bin (< {BIN_CLEARANCE:g} m in x and y)"))
    ax.add_patch(Rectangle(bin_xy - bin_half, 2 * bin_half, 2 * bin_half, color="tab:brown", alpha=0.6, zorder=2,
                           label="bin"))
    ax.plot(*np.array(positions).T, "x", color="tab:red", ms=9, mew=2, zorder=3, label="cube positions")
    ax.plot(0, 0, "ko", ms=8, zorder=3, label="shoulder-pan axis: (0, 0)")
    ax.plot(*camera_xy, "s", color="tab:blue", ms=8, zorder=3, label="front camera")
    ax.annotate("", xy=(0.08, 0), xytext=(0, 0), arrowprops={"arrowstyle": "->", "lw": 2})
    ax.annotate("", xy=(0, 0.08), xytext=(0, 0), arrowprops={"arrowstyle": "->", "lw": 2})
    ax.text(0.082, -0.012, "x (forward)")
    ax.text(0.005, 0.085, "y (left)")
    ax.set(xlabel="x (m)", ylabel="y (m)", aspect="equal",
           title="The table frame of --positions: metres, seen from above")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    return fig


def main(argv: list[str] | None = None) -> int:
    """Save the figure to the path given (default ``docs/table_frame.png``)."""
    argv = sys.argv[1:] if argv is None else argv
    target = Path(argv[0] if argv else "docs/table_frame.png")
    target.parent.mkdir(parents=True, exist_ok=True)
    plot_table_frame().savefig(target, dpi=110, bbox_inches="tight")
    print(target)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
