"""Pictures of a table-top state: a top view and a side view, drawn with matplotlib.

Used by ``TableTopEnv(render_mode="rgb_array")`` and by ``docs/tabletop.md``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["draw_state", "scene_frame"]

_CUBES = (("mov", 5, "#d62728"), ("unm", 8, "#2ca02c"), ("rand", 11, "#1f77b4"))
_MARKERS = (("mkr1", 14, "#e6c619"), ("mkr2", 17, "#ff7f0e"), ("mkr3", 20, "#9467bd"))
CUBE = 0.02
# The gripper's geometry (crates/cdl-tabletop/src/layout.rs).
FINGER_GAP0, FINGER_HALF = 0.016, (0.01, 0.005, 0.015)
PALM_HALF, PALM_OFFSET = (0.012, 0.045, 0.01), 0.025


def draw_state(state: npt.ArrayLike, top: Any, side: Any) -> None:
    """Draw the 23-variable ``state`` on two matplotlib axes: ``top`` (x right, y up) and
    ``side`` (y right, z up), both in the table frame."""
    from matplotlib.patches import Circle, Rectangle

    s = np.asarray(state, dtype=np.float64)
    if s.shape != (23,):
        raise ValueError(f"state must have 23 values, got shape {s.shape}")
    top.add_patch(Rectangle((-0.4, -0.6), 0.8, 1.2, color="#d8c8a8", zorder=0))
    top.add_patch(Rectangle((-0.3, -0.4), 0.6, 0.8, fill=False, ls="--", lw=0.8, color="grey"))
    side.add_patch(Rectangle((-0.6, -0.05), 1.2, 0.05, color="#d8c8a8", zorder=0))
    for name, at, colour in _MARKERS:
        top.add_patch(Circle((s[at], s[at + 1]), 0.025, color=colour, alpha=0.8))
        top.annotate(name, (s[at], s[at + 1] - 0.05), ha="center", fontsize=7)
    for name, at, colour in _CUBES:
        x, y, z = s[at : at + 3]
        top.add_patch(Rectangle((x - CUBE, y - CUBE), 2 * CUBE, 2 * CUBE, color=colour))
        top.annotate(name, (x, y + 0.035), ha="center", fontsize=7)
        side.add_patch(Rectangle((y - CUBE, z - CUBE), 2 * CUBE, 2 * CUBE, color=colour))
    ex, ey, ez = s[0:3]
    gap = FINGER_GAP0 + 0.5 * (s[3] - s[4])
    fx, fy, fz = FINGER_HALF
    for sign in (1.0, -1.0):
        cy = ey + sign * (gap + fy)
        top.add_patch(Rectangle((ex - fx, cy - fy), 2 * fx, 2 * fy, color="k"))
        side.add_patch(Rectangle((cy - fy, ez - fz), 2 * fy, 2 * fz, color="k"))
    px, py, pz = PALM_HALF
    top.add_patch(Rectangle((ex - px, ey - py), 2 * px, 2 * py, fill=False, color="k", lw=1))
    side.add_patch(Rectangle((ey - py, ez + PALM_OFFSET - pz), 2 * py, 2 * pz, color="0.3"))
    top.set(xlim=(-0.45, 0.45), ylim=(-0.65, 0.65), aspect="equal", title="top (x, y)")
    side.set(xlim=(-0.65, 0.65), ylim=(-0.06, 0.3), aspect="equal", title="side (y, z)")


def scene_frame(state: npt.ArrayLike, width: int = 640) -> npt.NDArray[np.uint8]:
    """The two views of ``state`` side by side as a uint8 ``[H, W, 3]`` image."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width / 100, width / 200), dpi=100)
    canvas = FigureCanvasAgg(fig)
    top, side = fig.subplots(1, 2, gridspec_kw={"width_ratios": (1, 1.4)})
    draw_state(state, top, side)
    fig.tight_layout()
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()
