"""The rigid transform from the canonical frame (z up) to the scene's world frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass
class WorldTransform:
    """p_world = rotation @ p_canonical + translation. rotation [3, 3], translation [3]."""

    rotation: np.ndarray
    translation: np.ndarray

    @staticmethod
    def identity() -> "WorldTransform":
        return WorldTransform(np.eye(3), np.zeros(3))

    @staticmethod
    def from_euler_deg(angles_xyz: tuple[float, float, float], translation=(0.0, 0.0, 0.0)) -> "WorldTransform":
        return WorldTransform(Rotation.from_euler("xyz", angles_xyz, degrees=True).as_matrix(), np.asarray(translation, float))

    @staticmethod
    def random(rng: np.random.Generator) -> "WorldTransform":
        """A random rotation whose up vector is far from every axis (|up_k| < 0.9), and a random shift."""
        while True:
            rot = Rotation.from_quat(rng.normal(size=4)).as_matrix()
            if np.abs(rot[:, 2]).max() < 0.9:
                return WorldTransform(rot, rng.uniform(-2.0, 2.0, 3))

    @property
    def up(self) -> np.ndarray:
        """Canonical +z in the world frame [3]: the paper's n_g (floor towards the cameras)."""
        return self.rotation[:, 2].copy()

    @property
    def matrix(self) -> np.ndarray:
        """[4, 4] world_from_canonical."""
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.rotation, self.translation
        return m

    def apply(self, points: np.ndarray) -> np.ndarray:
        """[N, 3] canonical -> [N, 3] world."""
        return points @ self.rotation.T + self.translation

    def invert(self, points: np.ndarray) -> np.ndarray:
        """[N, 3] world -> [N, 3] canonical."""
        return (points - self.translation) @ self.rotation

    def euler_deg(self) -> list[float]:
        return [float(a) for a in Rotation.from_matrix(self.rotation).as_euler("xyz", degrees=True)]
