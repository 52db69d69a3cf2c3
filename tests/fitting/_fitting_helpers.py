"""Poses, expressions and pose comparison shared by the fitting tests.

The synthetic face model and the scans made from it live in ``tests/_synthetic.py``.
"""

from __future__ import annotations

import numpy as np

from facefit.geometry.transforms import Similarity

POSES = [
    Similarity.from_rotvec(1.0, [0.05, 0.35, -0.1], [120.0, -40.0, 300.0]),
    Similarity.from_rotvec(1.0, [-0.2, -0.3, 0.15], [-200.0, 60.0, -150.0]),
    Similarity.from_rotvec(1.0, [0.1, 0.0, 0.25], [30.0, 250.0, 80.0]),
]
EXPRESSIONS = np.array([[0.0, 0.0, 0.0, 0.0], [0.7, 0.0, 0.3, 0.0], [0.0, 0.8, 0.0, 0.5]])


def rotation_angle_deg(a: Similarity, b: Similarity) -> float:
    """Angle (degrees) of the rotation between two similarities."""
    cos = (np.trace(a.rotation.T @ b.rotation) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
