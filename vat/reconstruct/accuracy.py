"""Measuring a cloud against the truth: the distance of points to a container's surface."""
from __future__ import annotations

import numpy as np


def distance_to_box_surface(points, corners) -> np.ndarray:
    """Distance (metres) of (N, 3) points to the surface of a box given by its 8 corners in
    ``vat.geometry.box_corners`` order (truth ``containers.json``): outside the box the
    distance to the box, inside it the distance to the nearest face."""
    C = np.asarray(corners, dtype=float)
    o = C[0]
    axes = np.stack([C[1] - C[0], C[3] - C[0], C[4] - C[0]])
    size = np.linalg.norm(axes, axis=1)
    u = axes / size[:, None]
    q = (np.asarray(points, dtype=float).reshape(-1, 3) - o) @ u.T
    outside = np.maximum(np.maximum(-q, q - size), 0.0)
    d_out = np.linalg.norm(outside, axis=1)
    d_in = np.min(np.concatenate([q, size - q], axis=1), axis=1)
    return np.where(d_out > 0, d_out, np.maximum(d_in, 0.0))
