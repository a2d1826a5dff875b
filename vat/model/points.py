"""Cleaning a track's cloud: ground and outliers out, only the points inside the track's own
boxes, split into objects (DBSCAN)."""
from __future__ import annotations

import warnings

import numpy as np

from ..geometry import transform_points
from .clouds import TrackCloud


def clean_points(xyz: np.ndarray, ground_z: float, max_height: float = 3.3) -> np.ndarray:
    """Drop ground points, points above any container, and statistical outliers (Open3D)."""
    import open3d as o3d
    keep = (xyz[:, 2] > ground_z + 0.12) & (xyz[:, 2] < ground_z + max_height)
    xyz = xyz[keep]
    if len(xyz) >= 30:
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
        _, idx = pc.remove_statistical_outlier(nb_neighbors=16, std_ratio=2.5)
        xyz = xyz[np.asarray(idx, dtype=int)]
    return xyz


def inside_track_boxes(xyz: np.ndarray, observations: list, min_share: float = 0.5, max_obs: int = 24) -> np.ndarray:
    """Mask of the points that project inside the track's own boxes in at least
    ``min_share`` of the track's frames where they fall in the image.  Features are taken
    from slightly enlarged boxes, so a track's cloud also holds a strip of whatever stands
    next to its container (the neighbour 0.25 m away in a tight row); those points lie
    outside the box in nearly every frame."""
    return _inside_box_masks(xyz, observations, (min_share,), max_obs)[0]


def _inside_box_masks(xyz: np.ndarray, observations: list, shares, max_obs: int = 24) -> list[np.ndarray]:
    """``inside_track_boxes`` for several shares from one projection of the points."""
    if not len(xyz) or not observations:
        return [np.ones(len(xyz), bool) for _ in shares]
    obs = observations[:: max(1, len(observations) // max_obs)]
    inside = np.zeros(len(xyz), int)
    seen = np.zeros(len(xyz), int)
    for ob in obs:
        uv, valid = ob.camera.project(transform_points(ob.cam_from_world, xyz))
        in_img = valid & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < ob.camera.width) & (uv[:, 1] < ob.camera.height)
        x1, y1, x2, y2 = ob.box
        inb = in_img & (uv[:, 0] >= x1) & (uv[:, 0] <= x2) & (uv[:, 1] >= y1) & (uv[:, 1] <= y2)
        seen += in_img
        inside += inb
    return [(seen == 0) | (inside >= share * seen) for share in shares]


def _own_points(t: "TrackCloud", ground_z: float, min_points: int) -> tuple[np.ndarray, list[np.ndarray], bool]:
    """The track's cleaned points that lie inside its own boxes in four of five frames,
    their DBSCAN clusters (``split_objects``, largest first), and whether the clusters
    needed the sparse neighbourhood (``sparse_eps``).  A track whose object (the largest
    cluster) falls short of ``min_points`` at that bar (a far container's sparse face)
    keeps those inside in half of them; if its object still falls short, it is clustered
    at the cloud's own spacing."""
    strict_mask, half_mask = _inside_box_masks(t.xyz, t.observations, (0.8, 0.5))
    strict = clean_points(t.xyz[strict_mask], ground_z)
    parts = split_objects(strict)
    if parts and len(parts[0]) >= min_points:
        return strict, parts, False
    half = clean_points(t.xyz[half_mask], ground_z)
    parts = split_objects(half)
    if (not parts or len(parts[0]) < min_points) and len(half) >= min_points:
        return half, split_objects(half, eps=sparse_eps(half)), True
    return half, parts, False


# DBSCAN's neighbourhood never reaches across more than a container's width (ISO 668: 2.438 m)
MAX_EPS_M = 2.438


def sparse_eps(xyz: np.ndarray, min_points: int = 8, eps: float = 0.6) -> float:
    """DBSCAN's neighbourhood for a sparse cloud: the median distance of a point to its
    ``min_points``-th nearest neighbour (the k-distance of Ester et al., 1996, with k =
    DBSCAN's ``min_points``), at least ``eps`` and at most ``MAX_EPS_M``.  A far face seen
    in a low-resolution camera holds a few points per square metre, farther apart than the
    0.6 m that separates objects in a dense cloud, and would be all noise."""
    from scipy.spatial import cKDTree
    if len(xyz) <= min_points:
        return eps
    d, _ = cKDTree(xyz).query(xyz, k=min_points + 1)  # the point itself first
    return float(np.clip(np.median(d[:, -1]), eps, MAX_EPS_M))


def split_objects(xyz: np.ndarray, eps: float = 0.6, min_points: int = 8) -> list[np.ndarray]:
    """DBSCAN clusters (Open3D) of a cloud that may hold more than one object, largest first."""
    import open3d as o3d
    if len(xyz) < min_points:
        return [xyz] if len(xyz) else []
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    labels = np.asarray(pc.cluster_dbscan(eps=eps, min_points=min_points))
    out = [xyz[labels == k] for k in range(labels.max() + 1)]
    return sorted(out, key=len, reverse=True)


def claim_shared_points(tracks: list[TrackCloud], apart: set) -> list[np.ndarray]:
    """Keep-masks over each track's cloud: a 3D point in the clouds of two tracks that one
    camera saw side by side (``apart``, see ``vat.model.merge.seen_apart``) lies on one of
    the two containers, and stays only with the track in whose boxes it stands nearer the
    centre (median over the frames that show both, of the offset from the box centre as a
    share of the box's half size, the larger of the two axes; a tie keeps it in both).
    Features are taken from enlarged boxes, and in a tight row a box that reaches over the
    0.25 m gap gives a track a strip of its neighbour's face, often in four of five frames:
    the strip lies in the plane of door ends, and widens a door end into a long side."""
    keep = [np.ones(len(t.xyz), bool) for t in tracks]
    for i, j in sorted(apart):
        a, b = tracks[i], tracks[j]
        if len(a.point_ids) != len(a.xyz) or len(b.point_ids) != len(b.xyz):
            continue  # no point IDs to tell shared points by
        common, ia, ib = np.intersect1d(a.point_ids, b.point_ids, return_indices=True)
        if not len(common):
            continue
        frames = set(a.frames) & set(b.frames)
        xyz = a.xyz[ia]
        off = []
        for t in (a, b):
            rows = []
            for f, ob in zip(t.frames, t.observations):
                if f not in frames:
                    continue
                uv, valid = ob.camera.project(transform_points(ob.cam_from_world, xyz))
                x1, y1, x2, y2 = ob.box
                half = np.maximum([(x2 - x1) / 2, (y2 - y1) / 2], 1e-6)
                d = np.abs(uv - [(x1 + x2) / 2, (y1 + y2) / 2]) / half
                rows.append(np.where(valid, d.max(axis=1), np.nan))
            with warnings.catch_warnings():  # a point out of view in every shared frame: NaN, no owner
                warnings.simplefilter("ignore", RuntimeWarning)
                off.append(np.nanmedian(np.array(rows), axis=0) if rows else np.full(len(common), np.nan))
        oa, ob_ = off
        with np.errstate(invalid="ignore"):
            keep[i][ia[oa > ob_]] = False
            keep[j][ib[ob_ > oa]] = False
    return keep
