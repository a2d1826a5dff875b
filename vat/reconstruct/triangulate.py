"""Step 3, triangulation: matches joined into feature tracks (the match graph's connected
components), each triangulated with ``pycolmap.estimate_triangulation`` under the fixed
poses."""
from __future__ import annotations

import math
import time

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
    img_of = np.repeat(np.arange(len(images)), np.diff(offs))
    out = []
    for s, k in zip(bounds, sizes):
        if k < 2:
            continue
        g = by_label[s:s + k]
        out.append(np.stack([img_of[g], g - offs[img_of[g]]], axis=1))
    return out


def triangulate(images, comps, pc_cameras, rigid, centres, cfg, opts, log=print):
    """Triangulate every feature track; returns list of (xyz, obs array (k, 2)).

    Each track's point and inliers come from ``pycolmap.estimate_triangulation`` (RANSAC
    under the fixed poses); what follows is done on every track's inliers at once: one
    observation per image (the closest to the projection of the point), at least two
    images, a largest angle between their rays of ``cfg.min_tri_angle_deg`` or more, and
    the nearest camera within ``opts["max_depth_m"]``."""
    import pycolmap
    o = pycolmap.EstimateTriangulationOptions()
    o.min_tri_angle = math.radians(cfg.min_tri_angle_deg)
    o.residual_type = pycolmap.TriangulationResidualType.REPROJECTION_ERROR
    o.ransac.max_error = float(opts["tri_max_error_px"])
    o.ransac.random_seed = 0
    min_angle = math.radians(cfg.min_tri_angle_deg)
    if not comps:
        return []
    offs = np.cumsum([0] + [len(im.xy) for im in images])
    xy = np.concatenate([im.xy for im in images]) + 0.5  # COLMAP pixel convention
    cams = [pc_cameras[im.cam] for im in images]
    Xs, kept = [], []
    t0 = time.perf_counter()
    for k, obs in enumerate(comps):
        ii = obs[:, 0]
        res = pycolmap.estimate_triangulation(xy[offs[ii] + obs[:, 1]], [rigid[i] for i in ii], [cams[i] for i in ii], o)
        if (k + 1) % 20000 == 0:
            log(f"reconstruct: triangulated {k + 1}/{len(comps)} feature tracks, {time.perf_counter() - t0:.1f} s")
        if res is None:
            continue
        inl = np.asarray(res["inliers"], bool)
        if inl.sum() < 2:
            continue
        Xs.append(np.asarray(res["xyz"], float).reshape(3))
        kept.append(obs[inl])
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
