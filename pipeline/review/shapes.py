"""Shapes the viewer draws: a mesh's vertex normals and wireframe outline, and whether two
bodies are set up alike (a ghost only where the fix moves a body)."""

from __future__ import annotations

import math

import numpy as np

from pipeline.tasks.views import BodyView


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit vertex normals of a triangle mesh: the area-weighted mean of the faces' normals."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, t[:, k], face)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(norm > 0, norm, 1.0)).astype(np.float32)


def mesh_wireframe(vertices: np.ndarray, rings: int = 4, meridians: int = 8) -> list[np.ndarray]:
    """Line strips outlining a surface of revolution about +z: its widest (rim) circle and a few
    lower circles, and `meridians` profile lines from the axis to the rim."""
    v = np.asarray(vertices, dtype=np.float64)
    r = np.hypot(v[:, 0], v[:, 1])
    rim_r = float(r.max())
    strips = []
    theta = np.linspace(0.0, 2 * math.pi, 49)
    # Profile: the highest vertex at each radius (the inner surface), from the axis out.
    radii = np.unique(np.round(r, 6))
    prof = np.array([[x, v[np.isclose(r, x, atol=1e-6), 2].max()] for x in radii])
    for frac in np.linspace(1.0, 0.25, rings):
        rad = frac * rim_r
        z = float(np.interp(rad, prof[:, 0], prof[:, 1]))
        strips.append(np.column_stack([rad * np.cos(theta), rad * np.sin(theta), np.full_like(theta, z)]))
    for a in np.linspace(0.0, 2 * math.pi, meridians, endpoint=False):
        strips.append(np.column_stack([prof[:, 0] * math.cos(a), prof[:, 0] * math.sin(a), prof[:, 1]]))
    return [s.astype(np.float32) for s in strips]


def _same_setup(a: BodyView, b: BodyView) -> bool:
    if tuple(a.color) != tuple(b.color):
        return False
    if not np.allclose(a.position, b.position, atol=1e-6) or a.shape.kind != b.shape.kind:
        return False
    if a.shape.kind == "mesh":
        return a.shape.vertices.shape == b.shape.vertices.shape and np.allclose(a.shape.vertices, b.shape.vertices)
    return np.allclose(a.shape.half_size, b.shape.half_size)
