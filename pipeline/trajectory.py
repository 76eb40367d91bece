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


@dataclass(frozen=True)
class PoseSamples:
    """Poses as the simulator samples them, before they are packed into a Trajectory.

    steps: the physics step of each sample (its time is steps[i] * dt, in seconds since
    release); samples: one flat tuple per sample, 7 numbers per body in `bodies` order
    (x, y, z, qx, qy, qz, qw). The writer reads this form directly (no array round trip);
    `to_trajectory()` gives the same numbers as a Trajectory.
    """

    bodies: tuple[str, ...]
    steps: list[int]
    dt: float
    samples: list[tuple]

    def __len__(self) -> int:
        return len(self.steps)

    @property
    def duration(self) -> float:
        return self.steps[-1] * self.dt if self.steps else 0.0

    def to_trajectory(self) -> Trajectory:
        n, m = len(self.samples), len(self.bodies)
        arr = np.array(self.samples, dtype=np.float64).reshape(n, m, 7).transpose(1, 0, 2)
        return Trajectory(
            bodies=tuple(self.bodies),
            t=np.asarray(self.steps, dtype=np.float64) * self.dt,
            positions=np.ascontiguousarray(arr[:, :, :3]),
            quaternions=np.ascontiguousarray(arr[:, :, 3:]),
        )
