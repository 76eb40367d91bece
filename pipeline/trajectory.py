"""Trajectories of a trial's moving bodies, the one in-memory form every stage shares."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Trajectory:
    """Poses of `bodies` at times `t`.

    t: (n,) seconds since release; positions: (bodies, n, 3) metres, world frame;
    quaternions: (bodies, n, 4) as x, y, z, w.
    """

    bodies: tuple[str, ...]
    t: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray

    def __post_init__(self):
        n = len(self.t)
        if self.positions.shape != (len(self.bodies), n, 3):
            raise ValueError(f"positions shape {self.positions.shape} != {(len(self.bodies), n, 3)}")
        if self.quaternions.shape != (len(self.bodies), n, 4):
            raise ValueError(f"quaternions shape {self.quaternions.shape} != {(len(self.bodies), n, 4)}")

    def __len__(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0
