"""Step 3, triangulation: matches joined into feature tracks (union-find), each
triangulated with ``pycolmap.estimate_triangulation`` under the fixed poses."""
from __future__ import annotations

import math
import time
from collections import defaultdict

import numpy as np

from ..unionfind import UnionFind


def build_feature_tracks(images, matches):
    """Connected components of the match graph: list of arrays of (image list index, feature)."""
    offs = np.cumsum([0] + [len(im.xy) for im in images])
    uf = UnionFind(int(offs[-1]))
    used = set()
    for (a, b), m in matches.items():
        for f1, f2 in m:
            g1, g2 = offs[a] + f1, offs[b] + f2
            uf.union(g1, g2)
            used.add(g1)
            used.add(g2)
    comps = defaultdict(list)
    for g in used:
        comps[uf.find(g)].append(g)
    img_of = np.repeat(np.arange(len(images)), np.diff(offs))
    out = []
    for members in comps.values():
        if len(members) < 2:
            continue
        g = np.array(sorted(members))
        out.append(np.stack([img_of[g], g - offs[img_of[g]]], axis=1))
    return out


def _tri_angle_max(centres, X):
    """Largest angle (radians) between the rays from the camera centres to X."""
    v = centres - X
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    c = np.clip(v @ v.T, -1, 1)
    return float(np.arccos(c.min()))


def triangulate(images, comps, pc_cameras, rigid, centres, cfg, opts, log=print):
    """Triangulate every feature track; returns list of (xyz, obs array (k, 2))."""
    import pycolmap
    o = pycolmap.EstimateTriangulationOptions()
    o.min_tri_angle = math.radians(cfg.min_tri_angle_deg)
    o.residual_type = pycolmap.TriangulationResidualType.REPROJECTION_ERROR
    o.ransac.max_error = float(opts["tri_max_error_px"])
    o.ransac.random_seed = 0
    min_angle = math.radians(cfg.min_tri_angle_deg)
    out = []
    t0 = time.perf_counter()
    for k, obs in enumerate(comps):
        pts = np.array([images[i].xy[f] for i, f in obs]) + 0.5  # COLMAP pixel convention
        res = pycolmap.estimate_triangulation(pts, [rigid[i] for i, _ in obs],
                                              [pc_cameras[images[i].cam] for i, _ in obs], o)
        if (k + 1) % 20000 == 0:
            log(f"reconstruct: triangulated {k + 1}/{len(comps)} feature tracks, {time.perf_counter() - t0:.1f} s")
        if res is None:
            continue
        X = np.asarray(res["xyz"], float).reshape(3)
        inl = np.asarray(res["inliers"], bool)
        obs_in = obs[inl]
        if len(obs_in) < 2:
            continue
        # one observation per image: the closest to the projection of X
        best = {}
        for (i, f), p in zip(obs_in, pts[inl]):
            cam = pc_cameras[images[i].cam]
            uv = cam.img_from_cam(rigid[i] * X)
            e = float(np.linalg.norm(np.asarray(uv).reshape(2) - p))
            if i not in best or e < best[i][1]:
                best[i] = (f, e)
        if len(best) < 2:
            continue
        ids = np.array(sorted(best))
        if _tri_angle_max(centres[ids], X) < min_angle:
            continue
        if np.min(np.linalg.norm(centres[ids] - X, axis=1)) > opts["max_depth_m"]:
            continue
        out.append((X, np.array([(i, best[i][0]) for i in ids])))
    return out
