"""``render_mode="rgb_array"`` pictures of the chemical and physical environments, drawn with numpy.

* Chemical: one tile per object, filled with the object's colour, with a strip under it in the
  goal colour (a tile whose colour equals its goal gets a white frame).
* Physical: the grid; each controllable object a filled cell in its own hue, heavier objects
  darker; random objects grey; the goal cells of the controllable objects outlined in their hue.

Frames are uint8 ``[H, W, 3]``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["chemical_frame", "physical_frame"]

PALETTE = np.array(
    [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ],
    dtype=np.uint8,
)
"""Matplotlib's ``tab10`` colours; more classes than ten cycle through it."""

BACKGROUND = np.array((245, 245, 245), dtype=np.uint8)
WHITE = np.array((255, 255, 255), dtype=np.uint8)


def _colour(index: int) -> npt.NDArray[np.uint8]:
    return PALETTE[index % len(PALETTE)]


def chemical_frame(
    colours: npt.ArrayLike, goals: npt.ArrayLike, tile: int = 32
) -> npt.NDArray[np.uint8]:
    """The picture of one chemical state: ``colours [N]`` and ``goals [N]`` (class indices)."""
    c = np.asarray(colours, dtype=np.int64)
    g = np.asarray(goals, dtype=np.int64)
    n, gap, strip = len(c), tile // 8, tile // 4
    frame = np.empty((gap * 3 + tile + strip, gap + n * (tile + gap), 3), dtype=np.uint8)
    frame[:] = BACKGROUND
    for j in range(n):
        x0, y0 = gap + j * (tile + gap), gap
        frame[y0 : y0 + tile, x0 : x0 + tile] = _colour(int(c[j]))
        if c[j] == g[j]:
            frame[y0 : y0 + 2, x0 : x0 + tile] = WHITE
            frame[y0 + tile - 2 : y0 + tile, x0 : x0 + tile] = WHITE
            frame[y0 : y0 + tile, x0 : x0 + 2] = WHITE
            frame[y0 : y0 + tile, x0 + tile - 2 : x0 + tile] = WHITE
        top = y0 + tile + gap
        frame[top : top + strip, x0 : x0 + tile] = _colour(int(g[j]))
    return frame


def physical_frame(
    cells: npt.ArrayLike,
    goals: npt.ArrayLike,
    width: int,
    height: int,
    num_objects: int,
    weights: tuple[int, ...],
    cell: int = 24,
) -> npt.NDArray[np.uint8]:
    """The picture of one physical state: ``cells [2K]`` (``x, y`` of each of the ``K`` objects,
    controllable first), ``goals [2N]`` (goal cells of the ``N`` controllable objects)."""
    xy = np.asarray(cells, dtype=np.int64).reshape(-1, 2)
    goal = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
    frame = np.empty((height * cell + 1, width * cell + 1, 3), dtype=np.uint8)
    frame[:] = BACKGROUND
    frame[::cell, :] = 200
    frame[:, ::cell] = 200
    heaviest = max(weights) if weights else 1
    for k, (x, y) in enumerate(xy):
        y0, x0 = int(y) * cell + 3, int(x) * cell + 3
        if k < num_objects:
            shade = 1.0 - 0.5 * weights[k] / max(heaviest, 1)
            colour = (_colour(k) * shade).astype(np.uint8)
        else:
            colour = np.array((90, 90, 90), dtype=np.uint8)
        frame[y0 : y0 + cell - 5, x0 : x0 + cell - 5] = colour
    for k, (x, y) in enumerate(goal):
        y0, x0, size = int(y) * cell + 1, int(x) * cell + 1, cell - 1
        colour = _colour(k)
        frame[y0 : y0 + 2, x0 : x0 + size] = colour
        frame[y0 + size - 2 : y0 + size, x0 : x0 + size] = colour
        frame[y0 : y0 + size, x0 : x0 + 2] = colour
        frame[y0 : y0 + size, x0 + size - 2 : x0 + size] = colour
    return frame
