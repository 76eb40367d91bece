"""How the review draws the tower: the base cube and the three cubes at their planned places."""

from __future__ import annotations

from typing import Any, Mapping

from pipeline.tasks.views import NEUTRAL, BodyView, Shape, number
from pipeline.tasks.cube_tower.scene import ACTIONS, EDGE

# Where the 3D view's camera starts: (eye position, look target), metres.
EYE = ((0.25, -0.38, 0.25), (0.0, 0.0, 0.1))
# Base cube grey, then one colour per action (first, second, third cube).
_COLORS = (NEUTRAL, (31, 119, 180), (44, 160, 44), (214, 39, 40))


def bodies(values: Mapping[str, Any]) -> list[BodyView]:
    """The base cube and each cube where its action puts it on an upright tower (offsets
    summed, untilted, resting on the cube below); an action without values: centred."""
    h = EDGE / 2
    box = Shape("box", half_size=(h, h, h))
    out = [BodyView("cube_base", box, _COLORS[0], (0.0, 0.0, h))]
    x = y = 0.0
    for i in range(1, ACTIONS + 1):
        x += number(values, f"xOff_{i}") or 0.0
        y += number(values, f"yOff_{i}") or 0.0
        out.append(BodyView(f"cube_{i}", box, _COLORS[i], (x, y, h + i * EDGE)))
    return out

# The body each action releases, in action order (the review's per-action markers and the ghost
# of a corrected action use it).
ACTION_BODIES = tuple(f"cube_{i}" for i in range(1, ACTIONS + 1))
