"""The view types a task's review geometry returns (`pipeline/tasks/<task>/geometry.py`):
each body of a scene as the viewer draws it. The viewer (pipeline.review) reads them; tasks
never import the viewer.

Frame: world, metres, +x the robot's right, +y away from the robot, +z up; quaternions xyzw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

# Colours of the bodies (RGB) by the colour variables' states; a body of no known colour: NEUTRAL.
COLORS = {
    "Red": (214, 39, 40),
    "Blue": (31, 119, 180),
    "Green": (44, 160, 44),
    "Orange": (255, 127, 14),
}
NEUTRAL = (170, 170, 170)


@dataclass(frozen=True)
class Shape:
    """A body's shape in its own frame: a box, a sphere or a triangle mesh."""

    kind: str  # "box" | "sphere" | "mesh"
    half_size: tuple[float, float, float] = (0.0, 0.0, 0.0)  # box and sphere, metres
    vertices: np.ndarray | None = None  # mesh: (n, 3) metres
    triangles: np.ndarray | None = None  # mesh: (m, 3) vertex indices


@dataclass(frozen=True)
class BodyView:
    """One body of a scene as the viewer draws it, with its pose at the trial's setup."""

    name: str
    shape: Shape
    color: tuple[int, int, int]
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)



def body_color(values: Mapping[str, Any], var: str) -> tuple[int, int, int]:
    """The RGB colour of the state of colour variable `var` in `values` (NEUTRAL if unknown)."""
    return COLORS.get(str(values.get(var)), NEUTRAL)


def number(values: Mapping[str, Any], var: str) -> float | None:
    """`values[var]` as a float, None when missing, not a number or NaN."""
    try:
        f = float(values.get(var))
    except (TypeError, ValueError):
        return None
    return None if math.isnan(f) else f
