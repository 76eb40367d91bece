"""How the review draws cube stacking: two boxes at the trial's setup (shapes from the scene)."""

from __future__ import annotations

from typing import Any, Mapping

from pipeline.tasks.views import BodyView, Shape, body_color, number
from pipeline.tasks.cube_stacking import scene

# Where the 3D view's camera starts: (eye position, look target), metres.
EYE = ((0.0, -0.30, 0.20), (0.0, 0.0, 0.05))


def bodies(values: Mapping[str, Any]) -> list[BodyView]:
    """CubeDown on the table and CubeUp at its release (untilted); missing values: centred."""
    h = scene.EDGE / 2
    box = Shape("box", half_size=(h, h, h))
    # dropOff: the gap between CubeUp's bottom face and CubeDown's top face (untilted release).
    up_z = scene.EDGE + (number(values, "dropOff") or 0.0) + h
    up_xy = (number(values, "xOff") or 0.0, number(values, "yOff") or 0.0)
    return [
        BodyView("cube_down", box, body_color(values, "colorDown"), (0.0, 0.0, h)),
        BodyView("cube_up", box, body_color(values, "colorUp"), (*up_xy, up_z)),
    ]
