"""How the review draws sphere dropping: the ball at release and the container as simulated."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from pipeline.tasks.views import BodyView, Shape, body_color, number
from pipeline.tasks.sphere_dropping import scene

# Where the 3D view's camera starts: (eye position, look target), metres.
EYE = ((0.0, -0.85, 0.65), (0.0, 0.0, 0.15))


def bodies(values: Mapping[str, Any]) -> list[BodyView]:
    """The sphere at its release point and the container mesh of the trial's type and scale."""
    cont_type = str(values.get("contType"))
    if cont_type not in scene.BASE_DIMENSIONS:
        cont_type = "Bowl"  # not recorded: drawn as a bowl of the recorded size
    scale = number(values, "scalingFactor")
    if scale is None and number(values, "contSize") is not None:
        scale = scene.scaling_for_size(cont_type, number(values, "contSize"))
    if scale is None and number(values, "contHeight") is not None:
        scale = scene.scaling_for_height(cont_type, number(values, "contHeight"))
    verts, tris = scene.container_mesh(cont_type, scale if scale is not None else 1.0)
    r = scene.RADIUS
    # DROP_HEIGHT is the sphere's lowest point above the table at release.
    centre = (number(values, "xOff") or 0.0, number(values, "yOff") or 0.0, scene.DROP_HEIGHT + r)
    return [
        BodyView("sphere", Shape("sphere", half_size=(r, r, r)), (200, 210, 60), centre),
        BodyView(
            "container",
            Shape("mesh", vertices=np.asarray(verts, dtype=np.float32), triangles=np.asarray(tris, dtype=np.uint32)),
            body_color(values, "contColor"),
            (0.0, 0.0, 0.0),
        ),
    ]
