"""Step 3, triangulation: matches joined into feature tracks (the match graph's connected
components), each triangulated with ``pycolmap.estimate_triangulation`` under the fixed
poses."""
from __future__ import annotations

import math

import numpy as np


def build_feature_tracks(images, matches):
    """Connected components of the match graph: list of arrays of (image list index,
    feature), each sorted by image then feature, in the order a union-find over the
    matches, read back through the set of matched features, gives them (kept so that the
    points come out in the same order as they always have)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    offs = np.cumsum([0] + [len(im.xy) for im in images])
    if not matches:
        return []
    ends = np.concatenate([np.stack([offs[a] + m[:, 0], offs[b] + m[:, 1]], axis=1)
                           for (a, b), m in matches.items() if len(m)]).astype(np.int64)
    n = int(offs[-1])
    graph = coo_matrix((np.ones(len(ends), np.int8), (ends[:, 0], ends[:, 1])), shape=(n, n))
    _, label = connected_components(graph, directed=False)
    used = np.fromiter(set(ends.ravel().tolist()), np.int64)  # a set's order, as the matched features were added
    _, first = np.unique(label[used], return_index=True)
    order = label[used[np.sort(first)]]  # components by first appearance in that order
    members = np.unique(ends)  # every matched feature, sorted
    by_label = members[np.argsort(label[members], kind="stable")]
    bounds = np.searchsorted(label[by_label], order)
    sizes = np.bincount(label[members], minlength=label.max() + 1)[order]
    img_of = np.repeat(np.arange(len(images)), np.diff(offs))[by_label]
    rows = np.stack([img_of, by_label - offs[img_of]], axis=1)
    return [rows[s:s + k] for s, k in zip(bounds.tolist(), sizes.tolist()) if k >= 2]


OBSERVATIONS_PER_TASK = 20000
"""Observations per triangulation task: tracks are cut into runs of about this many (a
short track takes about 0.1 ms, so a run of them a few hundred ms), and a longer track
is a task of its own: the RANSAC of one chaining thousands of features over hundreds of
images (``yard_rows``: 15 806 observations, 7 s) must not hold back the tracks after it."""


def _runs(lengths: list[int], budget: int) -> list[range]:
    """Consecutive runs of the tracks (their observation counts ``lengths``) of at most
    ``budget`` observations each, or of one track where that alone is more."""
    runs, start, total = [], 0, 0
    for k, n in enumerate(lengths):
        if k > start and total + n > budget:
            runs.append(range(start, k))
            start, total = k, 0
        total += n
    if start < len(lengths):
        runs.append(range(start, len(lengths)))
    return runs


def triangulate_chunk(xy: np.ndarray, image: np.ndarray, lengths: np.ndarray, rigid, cams,
                      min_tri_angle_deg: float, max_error_px: float) -> tuple[np.ndarray, np.ndarray]:
    """One task: ``pycolmap.estimate_triangulation`` of each of a run of feature tracks,
    their observations one after another (keypoints ``xy`` (M, 2) in COLMAP's pixel
    convention, the image list index of each, ``image`` (M,); ``lengths``: observations per
    track; flat arrays, since thousands of small ones cost more to send than to
    triangulate), under the fixed poses ``rigid`` and cameras ``cams`` (per image); per
    track its point, NaN where it gives none ((n, 3)), and the inlier mask of every
    observation ((M,), flat again).  Each track's RANSAC is seeded alike, so its answer
    does not depend on the task it is in."""
    import pycolmap
    o = pycolmap.EstimateTriangulationOptions()
    o.min_tri_angle = math.radians(min_tri_angle_deg)
    o.residual_type = pycolmap.TriangulationResidualType.REPROJECTION_ERROR
    o.ransac.max_error = float(max_error_px)
    o.ransac.random_seed = 0
    X = np.full((len(lengths), 3), np.nan)
    inliers = np.zeros(len(image), bool)
    for k, (s, n) in enumerate(zip(np.r_[0, np.cumsum(lengths)[:-1]].tolist(), lengths.tolist())):
        ii = image[s:s + n].tolist()
        res = pycolmap.estimate_triangulation(xy[s:s + n], [rigid[i] for i in ii], [cams[i] for i in ii], o)
        if res is not None:
            X[k] = np.asarray(res["xyz"], float).reshape(3)
            inliers[s:s + n] = np.asarray(res["inliers"], bool)
    return X, inliers


def triangulate(images, comps, pc_cameras, rigid, centres, cfg, opts, log=print, workers=None):
    """Triangulate every feature track; returns list of (xyz, obs array (k, 2)).

    Each track's point and inliers come from ``pycolmap.estimate_triangulation`` (RANSAC
    under the fixed poses); what follows is done on every track's inliers at once: one
    observation per image (the closest to the projection of the point), at least two
    images, a largest angle between their rays of ``cfg.min_tri_angle_deg`` or more, and
    the nearest camera within ``opts["max_depth_m"]``.  The tracks are triangulated in
    runs on ``workers`` (:mod:`vat.parallel`; default here, in order)."""
    min_angle = math.radians(cfg.min_tri_angle_deg)
    if not comps:
        return []
    from ..parallel import Workers
    workers = workers or Workers.here(log)
    offs = np.cumsum([0] + [len(im.xy) for im in images])
    xy = np.concatenate([im.xy for im in images]) + 0.5  # COLMAP pixel convention
    cams = [pc_cameras[im.cam] for im in images]
    shared = workers.share(rigid), workers.share(cams)
    lengths = np.array([len(c) for c in comps])
    parts = _runs(lengths.tolist(), OBSERVATIONS_PER_TASK)
    tasks = []
    for part in parts:
        obs = np.concatenate([comps[k] for k in part])
        tasks.append((xy[offs[obs[:, 0]] + obs[:, 1]], obs[:, 0].copy(), lengths[part.start:part.stop],
                      *shared, float(cfg.min_tri_angle_deg), float(opts["tri_max_error_px"])))
    Xs, kept = [], []
    for part, (X_part, inl_part) in zip(parts, workers.map(triangulate_chunk, tasks, "reconstruct: triangulation",
                                                           sizes=[len(p) for p in parts], unit="feature tracks")):
        s = 0
        for k, X in zip(part, X_part):
            inl = inl_part[s:s + lengths[k]]
            s += lengths[k]
            if np.isnan(X[0]) or inl.sum() < 2:
                continue
            Xs.append(X)
            kept.append(comps[k][inl])
    if not Xs:
        return []
    X = np.array(Xs)
    obs = np.concatenate(kept)
    point = np.repeat(np.arange(len(kept)), [len(k) for k in kept])
    img = obs[:, 0]
    # Each inlier's reprojection error: the points moved into their cameras image by image,
    # projected camera model by camera model.
    err = np.full(len(obs), np.inf)
    by_img = np.argsort(img, kind="stable")
    bounds = np.flatnonzero(np.diff(img[by_img])) + 1
    P = np.empty((len(obs), 3))
    for rows in np.split(by_img, bounds):
        P[rows] = rigid[img[rows[0]]] * X[point[rows]]
    cam_of = np.array([images[i].cam for i in img])
    for c in np.unique(cam_of):
        rows = np.flatnonzero(cam_of == c)
        uv = np.asarray(pc_cameras[c].img_from_cam(P[rows]), float).reshape(-1, 2)
        err[rows] = np.linalg.norm(uv - xy[offs[img[rows]] + obs[rows, 1]], axis=1)
    err[~np.isfinite(err)] = np.inf
    # One observation per (point, image): the smallest error, the first of equals.
    order = np.lexsort((np.arange(len(obs)), err, img, point))
    first = np.ones(len(order), bool)
    first[1:] = (point[order][1:] != point[order][:-1]) | (img[order][1:] != img[order][:-1])
    sel = order[first]  # by point, then image
    starts = np.flatnonzero(np.r_[True, point[sel][1:] != point[sel][:-1]])
    counts = np.diff(np.r_[starts, len(sel)])
    rays = centres[img[sel]] - X[point[sel]]
    dist = np.linalg.norm(rays, axis=1)
    rays /= dist[:, None]
    near = np.minimum.reduceat(dist, starts)
    out = []
    for s, n, d in zip(starts, counts, near):
        if n < 2:
            continue
        v = rays[s:s + n]
        if float(np.arccos(np.clip(v @ v.T, -1, 1).min())) < min_angle or d > opts["max_depth_m"]:
            continue
        rows = sel[s:s + n]
        out.append((X[point[rows[0]]], obs[rows]))
    return out
