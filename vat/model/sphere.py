"""The thesis' sphere model: RANSAC spheres (1.0 m <= r <= 1.8 m, >= 20 inliers), merged
greedily while their overlap P = V_intersection / min(V1, V2) exceeds the threshold
(eqs. 3.6-3.11)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import ModelConfig


@dataclass
class Sphere:
    centre: np.ndarray
    radius: float
    inliers: int


def fit_sphere_ransac(xyz, r_min=1.0, r_max=1.8, min_inliers=20, threshold=0.10, iterations=400, seed=0):
    """The thesis' RANSAC sphere: 4-point hypotheses, radius constrained, most inliers wins,
    then a least-squares refit on the inliers."""
    rng = np.random.default_rng(seed)
    n = len(xyz)
    if n < max(4, min_inliers):
        return None
    best = None
    for _ in range(iterations):
        sample = xyz[rng.choice(n, 4, replace=False)]
        sol = _sphere_from_points(sample)
        if sol is None:
            continue
        c, r = sol
        if not (r_min <= r <= r_max):
            continue
        inl = np.abs(np.linalg.norm(xyz - c, axis=1) - r) < threshold
        if best is None or inl.sum() > best[2].sum():
            best = (c, r, inl)
    if best is None or best[2].sum() < min_inliers:
        return None
    sol = _sphere_from_points(xyz[best[2]])
    c, r = sol if sol is not None and r_min <= sol[1] <= r_max else best[:2]
    return Sphere(np.asarray(c), float(r), int(best[2].sum()))


def _sphere_from_points(P):
    """Least-squares sphere |x - c|^2 = r^2 through points (algebraic fit)."""
    A = np.c_[2 * P, np.ones(len(P))]
    b = (P ** 2).sum(axis=1)
    try:
        sol, *_ = np.linalg.lstsq(A, b, rcond=None)
    except np.linalg.LinAlgError:
        return None
    c = sol[:3]
    r2 = sol[3] + c @ c
    if not np.isfinite(r2) or r2 <= 0:
        return None
    return c, float(np.sqrt(r2))


def sphere_overlap(a: Sphere, b: Sphere) -> float:
    """P = V_intersection / min(V1, V2) (thesis eq. 3.6): the two spherical caps of the lens."""
    d = float(np.linalg.norm(a.centre - b.centre))
    r1, r2 = a.radius, b.radius
    vmin = 4 / 3 * math.pi * min(r1, r2) ** 3
    if d >= r1 + r2:
        return 0.0
    if d <= abs(r1 - r2):
        return 1.0
    # lens volume = sum of two caps
    v = math.pi * (r1 + r2 - d) ** 2 * (d * d + 2 * d * r2 - 3 * r2 * r2 + 2 * d * r1 + 6 * r1 * r2 - 3 * r1 * r1) / (12 * d)
    return v / vmin


def merge_spheres(clouds: list[np.ndarray], cfg: ModelConfig) -> list[tuple[Sphere, list[int]]]:
    """The thesis' greedy merge: repeatedly merge the pair with the largest overlap P while
    P > cfg.merge_overlap, refitting by RANSAC on the union of their points."""
    models = []
    for i, xyz in enumerate(clouds):
        s = fit_sphere_ransac(xyz, cfg.sphere_r_min, cfg.sphere_r_max, cfg.sphere_min_inliers)
        if s is not None:
            models.append((s, [i], xyz))
    while len(models) > 1:
        best, pair = 0.0, None
        for i in range(len(models)):
            for j in range(i + 1, len(models)):
                p = sphere_overlap(models[i][0], models[j][0])
                if p > best:
                    best, pair = p, (i, j)
        if pair is None or best <= cfg.merge_overlap:
            break
        i, j = pair
        xyz = np.concatenate([models[i][2], models[j][2]])
        s = fit_sphere_ransac(xyz, cfg.sphere_r_min, cfg.sphere_r_max, cfg.sphere_min_inliers)
        merged = (s or models[i][0], models[i][1] + models[j][1], xyz)
        models = [m for k, m in enumerate(models) if k not in pair] + [merged]
    return [(s, idx) for s, idx, _ in models]
