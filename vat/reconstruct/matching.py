"""Step 2, matching: which views are paired (within a track; across tracks from a first
triangulation) and the matches between two views (ratio test, mutual, epipolar and
cheirality checks under the known poses)."""
from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from ..geometry import PinholeCamera, invert_T
from .features import ImageData


def _skew(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def epipolar_distance_px(im1: ImageData, im2: ImageData, i1, i2, cam1, cam2):
    """Distance (pixels) of matches to their epipolar lines, the larger of both images.

    Pinhole: the exact point-to-line distance in pixels.  Fisheye: the angle between the
    ray and the epipolar plane, times the mean focal length (the distance on the
    undistorted tangent plane, in pixels)."""
    T21 = im2.cfw @ invert_T(im1.cfw)
    R, t = T21[:3, :3], T21[:3, 3]
    if np.linalg.norm(t) < 1e-9:
        return np.full(len(i1), np.inf)
    E = _skew(t / np.linalg.norm(t)) @ R
    if isinstance(cam1, PinholeCamera) and isinstance(cam2, PinholeCamera):
        F = np.linalg.inv(cam2.K).T @ E @ np.linalg.inv(cam1.K)
        x1 = np.c_[im1.xy[i1], np.ones(len(i1))]
        x2 = np.c_[im2.xy[i2], np.ones(len(i2))]
        l2 = x1 @ F.T
        l1 = x2 @ F
        d2 = np.abs(np.sum(l2 * x2, axis=1)) / np.maximum(np.hypot(l2[:, 0], l2[:, 1]), 1e-12)
        d1 = np.abs(np.sum(l1 * x1, axis=1)) / np.maximum(np.hypot(l1[:, 0], l1[:, 1]), 1e-12)
        return np.maximum(d1, d2)
    r1, r2 = im1.rays[i1], im2.rays[i2]
    n2 = r1 @ E.T          # epipolar plane normals in camera 2
    n1 = r2 @ E            # and in camera 1
    s2 = np.abs(np.sum(n2 * r2, axis=1)) / np.maximum(np.linalg.norm(n2, axis=1), 1e-12)
    s1 = np.abs(np.sum(n1 * r1, axis=1)) / np.maximum(np.linalg.norm(n1, axis=1), 1e-12)
    f1 = 0.5 * (cam1.fx + cam1.fy)
    f2 = 0.5 * (cam2.fx + cam2.fy)
    return np.maximum(np.arcsin(np.clip(s1, 0, 1)) * f1, np.arcsin(np.clip(s2, 0, 1)) * f2)


def _cheirality(im1, im2, i1, i2, max_depth):
    """Midpoint triangulation of each match: True where the point lies in front of both
    cameras and within max_depth."""
    C1 = invert_T(im1.cfw)[:3, 3]
    C2 = invert_T(im2.cfw)[:3, 3]
    d1 = im1.rays[i1] @ invert_T(im1.cfw)[:3, :3].T
    d2 = im2.rays[i2] @ invert_T(im2.cfw)[:3, :3].T
    b = C2 - C1
    a11 = np.sum(d1 * d1, 1)
    a12 = -np.sum(d1 * d2, 1)
    a22 = np.sum(d2 * d2, 1)
    r1 = d1 @ b
    r2 = -(d2 @ b)
    det = a11 * a22 - a12 * a12
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    s = (r1 * a22 - a12 * r2) / det
    u = (a11 * r2 - a12 * r1) / det
    return ok & (s > 0) & (u > 0) & (s < max_depth) & (u < max_depth)


def match_pair(im1: ImageData, idx1, im2: ImageData, idx2, survey, cfg, opts, matcher=None):
    """Ratio-test, mutual, epipolar-verified matches between two feature subsets; (M, 2)
    array of feature indices (in im1, in im2).

    Nearest neighbours by L2 distance from one matrix product (squared distance
    ``|a|^2 + |b|^2 - 2 a.b``): each feature's two nearest in the other view for Lowe's
    ratio test, and each column's nearest for the mutual check.  The same decisions as a
    brute-force matcher queried both ways (distances agree within 1e-6), a quarter of the
    time."""
    if len(idx1) < 2 or len(idx2) < 2:
        return np.empty((0, 2), int)
    d1 = np.asarray(im1.desc[idx1], dtype=np.float32)
    d2 = np.asarray(im2.desc[idx2], dtype=np.float32)
    D = np.einsum("ij,ij->i", d1, d1)[:, None] + np.einsum("ij,ij->i", d2, d2)[None, :] - 2.0 * (d1 @ d2.T)
    np.maximum(D, 0.0, out=D)
    rows = np.arange(len(d1))
    best = np.argmin(D, axis=1)
    first = D[rows, best]
    D[rows, best] = np.inf
    second = D.min(axis=1)
    D[rows, best] = first
    back = np.argmin(D, axis=0)  # each feature of view 2's nearest in view 1
    ok = (first < cfg.ratio ** 2 * second) & (back[best] == rows)
    if not ok.any():
        return np.empty((0, 2), int)
    i1, i2 = idx1[rows[ok]], idx2[best[ok]]
    cam1, cam2 = survey.cameras[im1.cam].camera, survey.cameras[im2.cam].camera
    good = epipolar_distance_px(im1, im2, i1, i2, cam1, cam2) <= cfg.epipolar_px
    good &= _cheirality(im1, im2, i1, i2, opts["max_depth_m"])
    return np.stack([i1[good], i2[good]], axis=1)


def intra_track_pairs(images, tracks, cfg, opts):
    """(image_a, image_b, track, track) pairs: each track with its next frame_window-1
    views (the thesis' consecutive triples) and at far_offsets (baseline)."""
    offsets = sorted(set(range(1, max(2, cfg.frame_window))) | set(int(o) for o in opts["far_offsets"]))
    pairs = set()
    for key, ids in tracks.items():
        for a in range(len(ids)):
            for o in offsets:
                if a + o < len(ids):
                    pairs.add((ids[a], ids[a + o], key, key))
    return sorted(pairs)


def _cross_track_pairs(images, tracks, pts, survey, opts):
    """Pairs of views of two different tracks that see the same points: track A's first-pass
    points projected into each view of track B (survey poses) must mostly fall inside B's
    box; each such view of B is paired with the views of A whose direction to those points
    is closest.  Every track's points are projected into a view at once."""
    from ..geometry import transform_points
    from .occluders import holders, memberships
    if not pts:
        return []
    mem = memberships(images)
    flat = np.concatenate([obs for _, obs in pts])
    o, k = holders(flat[:, 0], flat[:, 1], mem)
    nk = max(len(mem.tracks), 1)
    pair = np.unique(np.repeat(np.arange(len(pts)), [len(obs) for _, obs in pts])[o] * nk + k)  # by track, then point
    pair = pair[np.lexsort((pair // nk, pair % nk))]
    X_pts = np.array([X for X, _ in pts]).reshape(-1, 3)
    cuts = np.flatnonzero(np.diff(pair % nk)) + 1
    pts_of = {mem.tracks[int(g[0] % nk)]: X_pts[g // nk] for g in np.split(pair, cuts) if len(g) >= 10}
    if not pts_of:
        return []
    keys = list(pts_of)
    X_all = np.concatenate([pts_of[k] for k in keys])
    starts = np.cumsum([0] + [len(pts_of[k]) for k in keys])[:-1]
    counts = np.array([len(pts_of[k]) for k in keys])
    centre = {k: np.median(pts_of[k], axis=0) for k in keys}
    dirs = {}
    for k in keys:
        d = np.array([centre[k] - invert_T(images[i].cfw)[:3, 3] for i in tracks[k]])
        dirs[k] = d / np.linalg.norm(d, axis=1, keepdims=True)
    pairs = set()
    max_ang = math.cos(math.radians(opts["cross_max_angle_deg"]))
    views_of = defaultdict(list)  # image -> the tracks with views there
    for kb, views_b in tracks.items():
        for j in views_b:
            views_of[j].append(kb)
    for j, kbs in views_of.items():
        im = images[j]
        P = transform_points(im.cfw, X_all)
        uv, ok = survey.cameras[im.cam].camera.project(P)
        ok &= P[:, 2] > 0
        centre_j = invert_T(im.cfw)[:3, 3]
        for kb in kbs:
            b = im.boxes.get(kb)
            if b is None:
                continue
            inside = ok & (uv[:, 0] >= b[0]) & (uv[:, 0] <= b[2]) & (uv[:, 1] >= b[1]) & (uv[:, 1] <= b[3])
            n_in = np.add.reduceat(inside.astype(np.int64), starts)
            for a in np.nonzero(n_in >= 10)[0]:
                ka = keys[a]
                if ka == kb or n_in[a] / counts[a] < opts["cross_min_frac"]:
                    continue
                d = centre[ka] - centre_j
                d /= np.linalg.norm(d)
                cosang = dirs[ka] @ d
                views_a = tracks[ka]
                for o in np.argsort(-cosang)[: int(opts["cross_views"])]:
                    i = views_a[o]
                    if cosang[o] < max_ang or i == j:
                        continue
                    pairs.add((i, j, ka, kb) if i < j else (j, i, kb, ka))
    return sorted(pairs)
