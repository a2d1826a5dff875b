"""Container models from the per-track point clouds: cleaning, fitting, merging.

in:  ``WORKSPACE/clouds/`` (one PLY per track, from ``reconstruct``), ``WORKSPACE/tracks/``
     (the 2D boxes), the survey (poses), and ``WORKSPACE/tags.json`` / ``codes.json``
     where the identify stage wrote them.
out: ``WORKSPACE/models.json`` (one model per container, with the tracks that made it),
     consumed by :mod:`vat.inventory`.

Two model kinds (``ModelConfig.kind``):

* ``cuboid`` (default): a yaw-oriented box with the ISO 668 size classes as priors
  (20 ft, 40 ft, standard or high cube).  The yaw comes from the directions along which
  the points line up in walls; the size class and position minimise how far the points lie
  from the box's surface *and* how far the box, projected through the exact rig and poses,
  is from the track's 2D boxes in every frame it was seen.  The second term is what pins a
  box whose far side was never seen.
* ``sphere``: the thesis' RANSAC sphere (1.0 m <= r <= 1.8 m, >= 20 inliers), merged
  greedily while the overlap P = V_intersection / min(V1, V2) exceeds 0.20 (eqs. 3.6-3.11).

Merging cuboids: two track models are one container when their footprints overlap
strongly; never when they carry different identities (tag ID or ISO 6346 code), nor when
one camera saw their tracks side by side at the same time.  Neighbours in a tight row do
not overlap, so they stay apart.  (Shared 3D points are no evidence on their own: a
keypoint inside two overlapping track boxes belongs to both.)  Models left standing inside
one another are refitted clear of each other: two containers cannot stand in one place.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import ModelConfig
from .errors import VatError
from .geometry import (FisheyeCamera, box_corners, convex_overlap_area, footprint, invert_T, polygon_area,
                       transform_points)
from .io import write_json

SIZE_CLASSES = {  # (length, width, height) m, ISO 668
    "20ft": (6.058, 2.438, 2.591),
    "40ft": (12.192, 2.438, 2.591),
    "20ft_hc": (6.058, 2.438, 2.896),
    "40ft_hc": (12.192, 2.438, 2.896),
}
SPOT_BODY_HEIGHT = 0.52  # m: Spot's body frame above the ground while walking
SLIDE_STEP_M = 0.25  # m: the slide along a face in fit_cuboid, finer than the refinement grid's span (0.3 m)
# Two containers on the ground cannot stand in one place.  Fitted footprints of neighbours
# in a tight row (0.25 m apart) may overlap by their position noise, a few per cent of the
# smaller one; beyond that, each further share of overlap costs AVOID_WEIGHT (the fit
# cost's scale is about 1, so a model takes a clearly worse fit rather than stand inside
# another).
OVERLAP_TOLERANCE = 0.05
AVOID_WEIGHT = 10.0
MAX_REFIT_RISE = 1.0  # a refit that worsens its own fit by more than the cost's whole scale found no other place
# A container's walls rise to its roof, 2.59 m, and a camera on the ground sees their top
# edge; points that stay below 60 % of that (1.55 m) belong to something lower than any
# container: a car (about 1.5 m), a stack of pallets.
MIN_HEIGHT_SHARE = 0.6
FIRM_READS = 2  # frames a code, tag or size type must be read in to count (a misread is rarely repeated)


@dataclass
class Observation:
    """One 2D track box with the camera that saw it."""
    camera: FisheyeCamera
    cam_from_world: np.ndarray
    box: np.ndarray  # x1, y1, x2, y2 (raw image pixels)
    centre: np.ndarray  # camera centre in vision


@dataclass
class TrackCloud:
    name: str  # "c1:3"
    xyz: np.ndarray
    point_ids: np.ndarray
    observations: list = field(default_factory=list)
    tag_id: int | None = None
    tag_votes: dict = field(default_factory=dict)  # tag ID -> frames it was detected in
    iso_code: str | None = None
    code_votes: dict = field(default_factory=dict)  # ISO 6346 code -> frames that read it
    frames: list = field(default_factory=list)
    size_type: str | None = None  # ISO 6346 size-type code read under the code ("42G1")
    size_type_votes: dict = field(default_factory=dict)  # size-type code -> frames that read it

    @property
    def strong_code(self) -> str | None:
        """A code read in at least two frames: firm enough to keep two tracks apart.  A
        misread that happens to pass the check digit is rarely repeated."""
        if not self.code_votes:
            return None
        code, n = max(self.code_votes.items(), key=lambda kv: (kv[1], kv[0]))
        return code if n >= FIRM_READS else None

    @property
    def firm_tag(self) -> int | None:
        """The tag ID, when detected in at least two frames (as ``strong_code``; without
        vote counts, the tag as given): a box that spans a neighbour for a frame can
        catch the neighbour's tag once."""
        if self.tag_id is None or not self.tag_votes:
            return self.tag_id
        return self.tag_id if self.tag_votes.get(self.tag_id, 0) >= FIRM_READS else None

    @property
    def firm_size_type(self) -> str | None:
        """The size-type code, when read in at least two frames (as ``strong_code``): one
        reading can come from a box that spans a neighbour."""
        return self.size_type if self.size_type_votes.get(self.size_type, 0) >= FIRM_READS else None


# ------------------------------------------------------------------- point cleaning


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


def _own_points(t: "TrackCloud", ground_z: float, min_points: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """The track's cleaned points that lie inside its own boxes in four of five frames, and
    their DBSCAN clusters (``split_objects``, largest first); a track whose object (the
    largest cluster) falls short of ``min_points`` at that bar (a far container's sparse
    face) keeps those inside in half of them."""
    strict_mask, half_mask = _inside_box_masks(t.xyz, t.observations, (0.8, 0.5))
    strict = clean_points(t.xyz[strict_mask], ground_z)
    parts = split_objects(strict)
    if parts and len(parts[0]) >= min_points:
        return strict, parts
    half = clean_points(t.xyz[half_mask], ground_z)
    return half, split_objects(half)


def split_objects(xyz: np.ndarray, eps: float = 0.6, min_points: int = 8) -> list[np.ndarray]:
    """DBSCAN clusters (Open3D) of a cloud that may hold more than one object, largest first."""
    import open3d as o3d
    if len(xyz) < min_points:
        return [xyz] if len(xyz) else []
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    labels = np.asarray(pc.cluster_dbscan(eps=eps, min_points=min_points))
    out = [xyz[labels == k] for k in range(labels.max() + 1)]
    return sorted(out, key=len, reverse=True)


# ------------------------------------------------------------------- cuboid fitting


def estimate_yaw(xy: np.ndarray, bin_m: float = 0.05) -> float:
    """The yaw (radians, modulo 90 degrees) that lines the points up into walls: the angle
    whose rotated coordinates have the most concentrated histograms."""
    best, best_s = 0.0, -1.0
    for deg in np.arange(0.0, 90.0, 0.5):
        a = np.radians(deg)
        c, s = np.cos(a), np.sin(a)
        u = c * xy[:, 0] + s * xy[:, 1]
        v = -s * xy[:, 0] + c * xy[:, 1]
        score = 0.0
        for w in (u, v):
            h = np.bincount(((w - w.min()) / bin_m).astype(int))
            score += float((h.astype(float) ** 2).sum())
        if score > best_s:
            best, best_s = a, score
    # refine around the best half degree
    for deg in np.arange(np.degrees(best) - 0.5, np.degrees(best) + 0.5, 0.1):
        a = np.radians(deg)
        c, s = np.cos(a), np.sin(a)
        u = c * xy[:, 0] + s * xy[:, 1]
        v = -s * xy[:, 0] + c * xy[:, 1]
        score = sum(float((np.bincount(((w - w.min()) / bin_m).astype(int)).astype(float) ** 2).sum()) for w in (u, v))
        if score > best_s:
            best, best_s = a, score
    return float(best)


def _surface_distance(xyz, centre_xy, yaw, L, W, H, ground_z):
    """Distance of points to the surface of the box (walls and roof), m."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = xyz[:, :2] - centre_xy
    u = c * d[:, 0] + s * d[:, 1]
    v = -s * d[:, 0] + c * d[:, 1]
    z = xyz[:, 2] - ground_z
    du, dv = np.abs(u) - L / 2, np.abs(v) - W / 2
    outside = np.hypot(np.maximum(du, 0), np.maximum(dv, 0))
    inside_wall = np.minimum(np.maximum(du, dv), 0)  # negative inside the footprint
    wall = np.where((du > 0) | (dv > 0), outside, -inside_wall)
    roof = np.abs(z - H)
    in_fp = (du <= 0) & (dv <= 0)
    dist = np.where(in_fp, np.minimum(wall, roof), wall)
    above = np.maximum(z - H, 0)
    return np.sqrt(dist ** 2 + np.where(in_fp, 0, above ** 2))


def _seen_through(xyz, eye_xy, centre_xy, yaw, size) -> np.ndarray:
    """Points on a wall of the box that faces away from every camera (``eye_xy``, (K, 2):
    where the track was seen from): the box would hide them.  This is what tells a box
    standing behind a seen face from one standing in front of it, on the cameras' side."""
    L, W, _ = size
    c, s = np.cos(yaw), np.sin(yaw)
    d = xyz[:, :2] - centre_xy
    u = c * d[:, 0] + s * d[:, 1]
    v = -s * d[:, 0] + c * d[:, 1]
    e = np.atleast_2d(np.asarray(eye_xy, float)) - centre_xy
    eu, ev = c * e[:, 0] + s * e[:, 1], -s * e[:, 0] + c * e[:, 1]
    on_u = (np.abs(u) - L / 2) > (np.abs(v) - W / 2)  # nearest wall: an end (+-u) or a side (+-v)
    nu, nv = np.where(on_u, np.sign(u), 0.0), np.where(on_u, 0.0, np.sign(v))
    to_eye = nu[:, None] * (eu[None] - u[:, None]) + nv[:, None] * (ev[None] - v[:, None])
    return np.all(to_eye < 0, axis=1)


def _edge_weights(n=7):
    """(12 n, 8) weights turning a box's 8 corners into n points along each of its 12 edges."""
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    s = np.linspace(0, 1, n)
    W = np.zeros((12 * n, 8))
    for k, (a, b) in enumerate(edges):
        W[k * n:(k + 1) * n, a] = 1 - s
        W[k * n:(k + 1) * n, b] = s
    return W


_EDGE_WEIGHTS = _edge_weights()


def _projected_box(ob: Observation, corners):
    """Bounding box (x1, y1, x2, y2) of the box's image, clipped to the image; None if unseen."""
    Pc = transform_points(ob.cam_from_world, _EDGE_WEIGHTS @ corners)
    uv, valid = ob.camera.project(Pc)
    if not valid.all():
        return None
    x1, y1 = np.clip(uv.min(axis=0), 0, [ob.camera.width, ob.camera.height])
    x2, y2 = np.clip(uv.max(axis=0), 0, [ob.camera.width, ob.camera.height])
    if x2 - x1 < 1 or y2 - y1 < 1:
        return None
    return np.array([x1, y1, x2, y2])


class _BoxViews:
    """The track boxes a model must explain, stacked per camera so that a candidate box is
    projected into all of them at once (``_projected_box`` per view, vectorised)."""

    def __init__(self, observations: list):
        by_cam: dict[int, list] = {}
        for ob in observations:
            by_cam.setdefault(id(ob.camera), []).append(ob)
        self.n = len(observations)
        self.groups = [(obs[0].camera, np.array([o.cam_from_world[:3, :3] for o in obs]),
                        np.array([o.cam_from_world[:3, 3] for o in obs]), np.array([o.box for o in obs], float))
                       for obs in by_cam.values()]

    def cost(self, corners: np.ndarray) -> float:
        """Mean over the views of 1 - IoU between the box's image (the bounding box of its
        projected edges, clipped to the image) and the track box; 1 where it is unseen."""
        if not self.n:
            return 0.0
        pts = _EDGE_WEIGHTS @ corners
        total = 0.0
        for cam, R, t, boxes in self.groups:
            k = len(boxes)
            P = np.einsum("kij,nj->kni", R, pts) + t[:, None, :]
            uv, valid = cam.project(P.reshape(-1, 3))
            uv, valid = uv.reshape(k, -1, 2), valid.reshape(k, -1).all(axis=1)
            uv = np.where(np.isfinite(uv), uv, 0.0)
            size = np.array([cam.width, cam.height], float)
            lo, hi = np.clip(uv.min(axis=1), 0, size), np.clip(uv.max(axis=1), 0, size)
            ok = valid & ((hi - lo) >= 1).all(axis=1)
            ix = np.maximum(0.0, np.minimum(hi[:, 0], boxes[:, 2]) - np.maximum(lo[:, 0], boxes[:, 0]))
            iy = np.maximum(0.0, np.minimum(hi[:, 1], boxes[:, 3]) - np.maximum(lo[:, 1], boxes[:, 1]))
            inter = ix * iy
            union = np.prod(hi - lo, axis=1) + np.prod(boxes[:, 2:] - boxes[:, :2], axis=1) - inter
            total += float(np.where(ok, 1.0 - inter / np.maximum(union, 1e-9), 1.0).sum())
        return total / self.n


@dataclass
class Cuboid:
    centre: np.ndarray  # (x, y, z) centre of the box, vision frame
    yaw: float  # radians, direction of the long axis
    size_class: str
    size: tuple
    ground_z: float
    cost: float
    residual_m: float
    uncertainty_m: float
    n_points: int

    @property
    def reported_uncertainty_m(self) -> float:
        """What the inventory reports: the position's spread, at least the fit's residual."""
        return max(self.uncertainty_m, self.residual_m)

    def footprint(self) -> np.ndarray:
        return footprint(self.centre[:2], self.size[0], self.size[1], self.yaw)

    def corners(self) -> np.ndarray:
        return box_corners([self.centre[0], self.centre[1], self.ground_z], self.size, self.yaw)

    def contains_xy(self, xy, margin=0.0) -> np.ndarray:
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        d = np.atleast_2d(xy) - self.centre[:2]
        u = c * d[:, 0] + s * d[:, 1]
        v = -s * d[:, 0] + c * d[:, 1]
        return (np.abs(u) <= self.size[0] / 2 + margin) & (np.abs(v) <= self.size[1] / 2 + margin)


def interpenetration(fp: np.ndarray, others: list) -> float:
    """How far a footprint stands inside others: the sum over ``others`` of the overlap's
    share of the smaller footprint, less ``OVERLAP_TOLERANCE``, where positive."""
    a = polygon_area(fp)
    out = 0.0
    for o in others:
        if np.linalg.norm(fp.mean(axis=0) - o.mean(axis=0)) > 13.0:
            continue  # farther apart than two 40 ft containers' half lengths
        share = convex_overlap_area(fp, o) / max(min(a, polygon_area(o)), 1e-9)
        out += max(0.0, share - OVERLAP_TOLERANCE)
    return out


def fit_cuboid(xyz: np.ndarray, observations: list, ground_z: float, box_weight: float = 1.0,
               size_class: str | None = None, avoid: list | None = None) -> Cuboid | None:
    """Fit a yaw-oriented ISO container box to wall/roof points and the track's 2D boxes.

    Candidates (size class x the two axis assignments x face positions) are ranked by the
    points' distance to the surface alone; the best few of each size class are then scored
    with the 2D-box term too, and the winner is refined on a coarse-to-fine grid.
    ``size_class`` (from the size-type code painted on the container) fixes the class: a
    door end seen head-on shows nothing of the container's length.  ``avoid``: footprints of
    other containers; standing inside one costs ``AVOID_WEIGHT`` per share of overlap
    (``interpenetration``).  ``Cuboid.cost`` is the fit's cost without that term."""
    if len(xyz) < 6:
        return None
    yaw0 = estimate_yaw(xyz[:, :2])
    # every track box has a say: a dozen of them, as this took once for speed, left a
    # container whose points lie on part of one face (R1 behind the car) up to 0.7 m off,
    # depending on which dozen
    views = _BoxViews(observations)

    # where the track was seen from: a point can only lie on a wall that faces a camera
    eye = (np.array([o.centre[:2] for o in observations[:: max(1, len(observations) // 24)]])
           if observations else None)

    def point_cost(centre, yaw, size):
        d = np.minimum(_surface_distance(xyz, centre, yaw, *size, ground_z), 0.5)
        if eye is not None:
            d = np.where(_seen_through(xyz, eye, centre, yaw, size), 0.5, d)
        return float(np.mean(d)) / 0.1

    mid = xyz[:, :2].mean(axis=0)
    avoid = [a for a in (avoid or []) if np.linalg.norm(a.mean(axis=0) - mid) < 20.0]

    def penalty(centre, yaw, size):
        if not avoid:
            return 0.0
        return AVOID_WEIGHT * interpenetration(footprint(centre, size[0], size[1], yaw), avoid)

    def total(centre, yaw, size):
        corners = box_corners([centre[0], centre[1], ground_z], size, yaw)
        return point_cost(centre, yaw, size) + box_weight * views.cost(corners) + penalty(centre, yaw, size)

    shortlist = []
    classes = {size_class: SIZE_CLASSES[size_class]} if size_class in SIZE_CLASSES else SIZE_CLASSES
    for size_class, size in classes.items():
        L, W, H = size
        ranked = []
        for yaw in (yaw0, yaw0 + np.pi / 2):
            c, s = np.cos(yaw), np.sin(yaw)
            u = c * xyz[:, 0] + s * xyz[:, 1]
            v = -s * xyz[:, 0] + c * xyz[:, 1]
            for cu in _axis_candidates(u, L):
                for cv in _axis_candidates(v, W):
                    centre = np.array([c * cu - s * cv, s * cu + c * cv])
                    ranked.append((point_cost(centre, yaw, size) + penalty(centre, yaw, size), centre, yaw))
        ranked.sort(key=lambda t: t[0])
        picked = ranked[:4]
        # one visible face fits the points as well as a long side as it does as an end (a
        # door end seen head-on): the other axis assignment's best always gets a say, and
        # the projection against the track boxes tells them apart
        if len({round(float(y), 6) for _, _, y in picked}) == 1:
            picked += [next(r for r in ranked if abs(r[2] - picked[0][2]) > 1e-6)]
        shortlist += [(total(ctr, yaw, size), ctr, yaw, size_class) for _, ctr, yaw in picked]
    _, centre, yaw, size_class = min(shortlist, key=lambda t: t[0])
    size = SIZE_CLASSES[size_class]
    c, s = np.cos(yaw), np.sin(yaw)
    k_best, ctr_best = total(centre, yaw, size), centre
    costs = [(k_best, ctr_best)]
    # Points on part of one face leave the box free to slide along that face: every
    # candidate above was ranked by the points alone, so slide the winner along each axis
    # by up to half its extent and let the 2D boxes decide too.
    for axis, extent in ((np.array([c, s]), size[0]), (np.array([-s, c]), size[1])):
        base = ctr_best
        for d in np.arange(-extent / 2, extent / 2 + 1e-9, SLIDE_STEP_M):
            ctr = base + d * axis
            k = total(ctr, yaw, size)
            costs.append((k, ctr))
            if k < k_best:
                k_best, ctr_best = k, ctr
    for step in (0.1, 0.03):
        base = ctr_best
        for du in np.arange(-3, 4) * step:
            for dv in np.arange(-3, 4) * step:
                ctr = base + np.array([c * du - s * dv, s * du + c * dv])
                k = total(ctr, yaw, size)
                costs.append((k, ctr))
                if k < k_best:
                    k_best, ctr_best = k, ctr
    near = np.array([ctr for k, ctr in costs if k <= k_best * 1.05 + 1e-6])
    unc = float(np.max(np.linalg.norm(near - ctr_best, axis=1))) + 0.03
    L, W, H = size
    d = _surface_distance(xyz, ctr_best, yaw, L, W, H, ground_z)
    k_fit = k_best - penalty(ctr_best, yaw, size)
    yaw = float((yaw + np.pi) % (2 * np.pi) - np.pi)
    return Cuboid(np.array([ctr_best[0], ctr_best[1], ground_z + H / 2]), yaw, size_class, size, ground_z, k_fit,
                  float(np.median(d)), unc, len(xyz))


def _axis_candidates(w: np.ndarray, extent: float) -> list[float]:
    """Box centres along one axis: faces on the densest planes of points, or the box
    spanning the points' extent from either end."""
    lo, hi = np.percentile(w, 2), np.percentile(w, 98)
    cands = [lo + extent / 2, hi - extent / 2, (lo + hi) / 2]
    h, edges = np.histogram(w, bins=max(4, int((w.max() - w.min()) / 0.05) + 1))
    for i in np.argsort(h)[::-1][:3]:
        if h[i] >= max(4, 0.08 * len(w)):
            p = 0.5 * (edges[i] + edges[i + 1])
            cands += [p - extent / 2, p + extent / 2]
    return cands


# ------------------------------------------------------------------- sphere (thesis)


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


# ------------------------------------------------------------------- merging cuboids


def _footprint_iou(a: Cuboid, b: Cuboid, of_smaller: bool = False) -> float:
    """IoU of two footprints; with ``of_smaller`` the intersection over the smaller
    footprint instead."""
    inter = convex_overlap_area(a.footprint(), b.footprint())
    area_a, area_b = a.size[0] * a.size[1], b.size[0] * b.size[1]
    den = min(area_a, area_b) if of_smaller else area_a + area_b - inter
    return inter / den if den > 0 else 0.0


def _identity_conflict(ta, tb) -> bool:
    return any(x is not None and y is not None and x != y for x, y in zip(ta, tb))


def seen_apart(tracks: list[TrackCloud], min_frames: int = 2, max_share: float = 0.1) -> set[tuple[int, int]]:
    """Pairs of tracks (i < j) that show two objects: the same camera saw both at once, in
    at least ``min_frames`` frames, side by side (in the median frame less than
    ``max_share`` of the smaller box overlaps the other).  The detector and tracker kept
    them apart, so no chain of overlapping 3D fits may join them: in a row standing end to
    end, a box that spans two neighbours overlaps the fits of both.  A box inside another
    (a part and the whole) is not apart.  Measured with the shipped detector: neighbours
    standing end to end 0.3 m apart (``yard_rows`` row B) overlap by 0 to 2 % of the smaller
    box; two tracks on parts of one container (``thesis_sunny``) by 12 to 35 %."""
    by_cam: dict[str, list[int]] = {}
    for i, t in enumerate(tracks):
        by_cam.setdefault(t.name.split(":")[0], []).append(i)
    boxes = [{f: o.box for f, o in zip(t.frames, t.observations)} for t in tracks]
    out = set()
    for idx in by_cam.values():
        for a, i in enumerate(idx):
            for j in idx[a + 1:]:
                common = boxes[i].keys() & boxes[j].keys()
                if len(common) < min_frames:
                    continue
                shares = [_overlap_of_smaller(boxes[i][f], boxes[j][f]) for f in common]
                if float(np.median(shares)) < max_share:
                    out.add((min(i, j), max(i, j)))
    return out


def _overlap_of_smaller(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    small = min((a[2] - a[0]) * (a[3] - a[1]), (b[2] - b[0]) * (b[3] - b[1]))
    return ix * iy / max(small, 1e-9)


def _groups_apart(apart: set, ga, gb) -> bool:
    return any((min(i, j), max(i, j)) in apart for i in ga for j in gb)


def group_tracks(tracks: list[TrackCloud], fits: list[Cuboid | None], clouds: list[np.ndarray] | None = None,
                 overlap: float = 0.30, support: float = 0.5, apart: set | None = None) -> list[list[int]]:
    """Which tracks show the same container (union-find).

    Two fitted tracks are one container when their footprints overlap (IoU > ``overlap``):
    neighbours in a tight row do not overlap at all.  Shared 3D points alone are not
    enough, because a keypoint inside two overlapping track boxes belongs to both tracks
    whichever container it lies on.  A track too small to fit joins the container whose
    footprint holds at least ``support`` of its points.  Tracks with different identities
    (tag ID, ISO code) are never joined, nor two groups holding tracks ``seen_apart``."""
    n = len(tracks)
    parent = list(range(n))
    ident = [[t.firm_tag, t.strong_code] for t in tracks]
    members = {i: [i] for i in range(n)}
    apart = apart or set()

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    def union(a, b):
        ra, rb = find(a), find(b)
        if ra == rb or _identity_conflict(ident[ra], ident[rb]) or _groups_apart(apart, members[ra], members[rb]):
            return
        parent[rb] = ra
        ident[ra] = [x if x is not None else y for x, y in zip(ident[ra], ident[rb])]
        members[ra] += members.pop(rb)

    fitted = [i for i in range(n) if fits[i] is not None]
    pairs = []
    for a, i in enumerate(fitted):
        for j in fitted[a + 1:]:
            if np.linalg.norm(fits[i].centre[:2] - fits[j].centre[:2]) > 15:
                continue
            iou = _footprint_iou(fits[i], fits[j])
            if iou > overlap:
                pairs.append((iou, i, j))
    for _, i, j in sorted(pairs, reverse=True):
        union(i, j)
    if clouds is not None:
        for i in range(n):
            if fits[i] is not None or not len(clouds[i]):
                continue
            share = [(float(fits[j].contains_xy(clouds[i][:, :2], margin=0.3).mean()), j) for j in fitted]
            if share:
                best, j = max(share)
                if best >= support:
                    union(j, i)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return list(groups.values())


# ------------------------------------------------------------------- the stage


def _ground_z(survey) -> float:
    z = np.median([f.T_vision_body[2, 3] for f in survey.frames])
    return float(z - SPOT_BODY_HEIGHT)


def load_track_clouds(workspace, survey, tracks_dir=None) -> list[TrackCloud]:
    """Track clouds from ``clouds/`` with their observations from the tracks and survey."""
    from .mot import read_mot
    from .reconstruct import read_cloud_ply
    ws = Path(workspace)
    index_path = ws / "clouds" / "index.json"
    if not index_path.is_file():
        raise VatError(index_path, "not found: run `vat reconstruct` first")
    index = json.loads(index_path.read_text())["tracks"]
    tdir = Path(tracks_dir) if tracks_dir else ws / "tracks"
    rows = {}
    for cam in survey.cameras:
        p = tdir / f"{cam}.txt"
        if p.is_file():
            rows[cam] = read_mot(p)
    frames = {f.index: f for f in survey.frames}
    out = []
    for name, meta in sorted(index.items()):
        cl = read_cloud_ply(ws / "clouds" / meta["file"])
        cam, tid = meta["camera"], int(meta["track_id"])
        obs, fr = [], []
        r = rows.get(cam)
        if r is not None:
            for row in r[r[:, 1] == tid]:
                f = frames.get(int(row[0]) - 1)
                if f is None or cam not in f.images:
                    continue
                cfw = survey.cam_from_world(f, cam)
                obs.append(Observation(survey.cameras[cam].camera, cfw,
                                       np.array([row[2], row[3], row[2] + row[4], row[3] + row[5]]),
                                       invert_T(cfw)[:3, 3]))
                fr.append(f.index)
        out.append(TrackCloud(name, cl["xyz"], cl["point3D_id"], obs, frames=fr))
    return out


def attach_identities(workspace, tracks: list[TrackCloud]) -> None:
    """Per-track tag IDs and ISO codes from the identify stage's ``tags.json``/``codes.json``."""
    ws = Path(workspace)
    by_name = {t.name: t for t in tracks}
    for fname, key, attr in (("tags.json", "tag_id", "tag_id"), ("codes.json", "code", "iso_code")):
        p = ws / fname
        if not p.is_file():
            continue
        doc = json.loads(p.read_text())
        for tr in doc.get("tracks", []):
            t = by_name.get(tr.get("track"))
            if t is None:
                continue
            if tr.get(key) is not None:
                setattr(t, attr, tr[key])
            if attr == "tag_id":
                t.tag_votes = {int(k): int(v) for k, v in (tr.get("votes") or {}).items()}
            if attr == "iso_code":
                t.code_votes = dict(tr.get("votes") or ({tr[key]: 1} if tr.get(key) else {}))
                t.size_type = tr.get("size_type")
                t.size_type_votes = dict(tr.get("size_type_votes") or {})


def build_models(tracks: list[TrackCloud], ground_z: float, cfg: ModelConfig, log=print) -> list[dict]:
    """Models (dicts, the inventory's rows before formatting) from the track clouds."""
    own = [_own_points(t, ground_z, cfg.cuboid_min_points) for t in tracks]
    cleaned = [xyz for xyz, _ in own]
    if cfg.kind == "sphere":
        clouds = []
        for x, parts in own:
            clouds.append(parts[0] if parts else x[:0])
        out = []
        for s, idx in merge_spheres(clouds, cfg):
            out.append(_model_dict([tracks[i] for i in idx], s.centre, None, None, None, s.inliers, radius=s.radius))
        log(f"model: {len(tracks)} track clouds -> {len(out)} sphere models (thesis method)")
        return out
    if cfg.kind != "cuboid":
        raise VatError("model.kind", f"{cfg.kind!r} is not 'cuboid' or 'sphere'")
    fits, mains = [], []
    for t, (xyz, parts) in zip(tracks, own):
        mains.append(parts[0] if parts else xyz[:0])  # the track's object (DBSCAN's largest)
        ok = parts and len(parts[0]) >= cfg.cuboid_min_points
        fits.append(fit_cuboid(parts[0], t.observations, ground_z, size_class=_size_hint([t])) if ok else None)
    apart = seen_apart(tracks)
    groups = group_tracks(tracks, fits, cleaned, apart=apart)

    def fit_group(g, avoid=None):
        # the tracks' objects together; not split again, since a container's face seen
        # from afar is sparse and DBSCAN would cut it into pieces
        xyz = np.concatenate([mains[i] for i in g])
        if len(xyz) < cfg.cuboid_min_points:
            return None, None  # a few stray points that no container explains
        fit = fit_cuboid(xyz, [o for i in g for o in tracks[i].observations], ground_z,
                         size_class=_size_hint([tracks[i] for i in g]), avoid=avoid)
        if fit is None or fit.residual_m > cfg.cuboid_max_residual:
            return None, None
        return fit, xyz
    fitted = [(g, *fit_group(g)) for g in groups]
    fitted = [f for f in fitted if f[1] is not None]
    fitted = _absorb_supported(fitted, tracks, fit_group, apart)
    fitted = _separate(_drop_non_containers(fitted, tracks, ground_z), fit_group)
    models = []
    for g, fit, _ in fitted:
        models.append(_model_dict([tracks[i] for i in g], fit.centre, fit, fit.yaw, fit.size_class, fit.n_points))
    log(f"model: {len(tracks)} track clouds -> {len(models)} container models ({cfg.kind})")
    return models


def _drop_non_containers(fitted, tracks, ground_z):
    """Models that are no container, or add nothing: one whose points stay below
    ``MIN_HEIGHT_SHARE`` of its height (lower than any container), and one left unplaced
    (its cost flat over more than half a container's width) whose identity, if any, a
    placed model already carries: nothing fixes where it stands, and nothing new says
    which container it is."""
    fitted = [f for f in fitted if np.percentile(f[2][:, 2] - ground_z, 98) >= MIN_HEIGHT_SHARE * f[1].size[2]]

    def identity(g):
        return {(k, v) for k, v in zip(("tag", "code"), _group_identity(tracks, g)) if v is not None}
    placed = [fit.reported_uncertainty_m <= fit.size[1] / 2 for _, fit, _ in fitted]
    known = set().union(*(identity(g) for (g, _, _), p in zip(fitted, placed) if p))
    return [f for f, p in zip(fitted, placed) if p or identity(f[0]) - known]


def _size_hint(tracks) -> str | None:
    """The size class that more than half of the tracks' size-type codes give (None when
    none was read or no class holds a majority).  One track whose box spans a neighbour
    can read the neighbour's code; it must not unfix the class the others agree on."""
    from collections import Counter
    from .codes import size_class_of  # lazily: vat.codes loads OpenCV
    votes = Counter(c for c in (size_class_of(t.firm_size_type) for t in tracks if t.firm_size_type) if c is not None)
    if not votes:
        return None
    cls, n = votes.most_common(1)[0]
    return cls if 2 * n > sum(votes.values()) else None


def _group_identity(tracks, g) -> list:
    """[tag ID, firm ISO code] of a group of tracks (the first found of each, or None)."""
    tag = next((tracks[i].firm_tag for i in g if tracks[i].firm_tag is not None), None)
    code = next((tracks[i].strong_code for i in g if tracks[i].strong_code is not None), None)
    return [tag, code]


def _absorb_supported(fitted, tracks, fit_group, apart=frozenset(), margin=0.10, support=0.5, interpenetrate=0.3):
    """A smaller model most of whose points lie on a bigger model (inside its footprint
    grown by ``margin``, less than a tight row's gap) is part of that container: a small
    track's partial view fitted on its own lands beside the container it shows.  So is one
    whose footprint overlaps the bigger one's by more than ``interpenetrate`` of its own
    area: two containers on the ground cannot stand in one place (tight rows do not
    overlap at all).  Not across different identities, nor between tracks ``seen_apart``."""
    changed = True
    while changed:
        changed = False
        fitted.sort(key=lambda f: f[1].n_points, reverse=True)
        for a in range(len(fitted) - 1, 0, -1):
            g_small, fit_small, pts = fitted[a]
            for b in range(a):
                g_big, fit_big, _ = fitted[b]
                if (fit_big.contains_xy(pts[:, :2], margin).mean() < support
                        and _footprint_iou(fit_big, fit_small, of_smaller=True) <= interpenetrate):
                    continue
                if (_identity_conflict(_group_identity(tracks, g_small), _group_identity(tracks, g_big))
                        or _groups_apart(apart, g_small, g_big)):
                    continue
                g = g_big + g_small
                fit, p = fit_group(g)
                if fit is None:
                    continue
                fitted[b] = (g, fit, p)
                del fitted[a]
                changed = True
                break
            if changed:
                break
    return fitted


def _separate(fitted, fit_group):
    """Models left standing inside one another (their tracks may not be merged: different
    identities, or seen apart) are refitted with the others' footprints to avoid.  Each
    round refits every such model and moves the one whose fit cost rises least (among the
    refits that lower fit cost plus overlap penalty): of two overlapping models, the one
    whose evidence pins it less gives way.  This is what turns a door end fitted as a long
    side, lying across its neighbours in a tight row, back to stand between them.  A
    model's refit is kept from round to round unless a model moved within 26 m of it: the
    overlap test ignores footprints whose centres are 13 m apart (two 40 ft half lengths),
    and a refit's candidates stay within about as much of where the model stood."""
    cache: dict[int, tuple | None] = {}  # model index -> (rise, refit) or None (no move)

    def candidate(k):
        g, fit, _ = fitted[k]
        others = [f[1].footprint() for m, f in enumerate(fitted) if m != k]
        now = interpenetration(fit.footprint(), others)
        if now <= 0:
            return None
        new, pts = fit_group(g, avoid=others)
        if new is None:
            return None
        after = interpenetration(new.footprint(), others)
        rise = new.cost - fit.cost
        if new.cost + AVOID_WEIGHT * after >= fit.cost + AVOID_WEIGHT * now - 1e-6 or rise > MAX_REFIT_RISE:
            return None
        return rise, (g, new, pts)

    for _ in range(2 * len(fitted)):
        for k in range(len(fitted)):
            if k not in cache:
                cache[k] = candidate(k)
        moves = [(c[0], k) for k, c in cache.items() if c is not None]
        if not moves:
            break
        _, k = min(moves)
        old = fitted[k][1].centre[:2]
        fitted[k] = cache[k][1]
        moved = (old, fitted[k][1].centre[:2])
        for m in list(cache):
            if m == k or min(np.linalg.norm(fitted[m][1].centre[:2] - c) for c in moved) < 26.0:
                del cache[m]
    return fitted


def _summed_votes(per_track) -> dict:
    """Frames per value over tracks, from (votes, value) pairs; a track without vote counts
    gives its value one vote."""
    out: dict = {}
    for votes, value in per_track:
        for k, n in (votes or ({value: 1} if value is not None else {})).items():
            out[k] = out.get(k, 0) + n
    return out


def _model_dict(tracks, centre, fit, yaw, size_class, n_points, radius=None) -> dict:
    tags = _summed_votes((t.tag_votes, t.tag_id) for t in tracks)
    tag = max(tags, key=lambda k: (tags[k], -k)) if tags else None
    votes = _summed_votes((t.code_votes, t.iso_code) for t in tracks)
    code = max(votes, key=lambda c: (votes[c], c)) if votes else None
    code_votes = votes.get(code, 0) if code else 0
    frames = sorted({f for t in tracks for f in t.frames})
    d = {"center": [round(float(v), 4) for v in centre], "tag_id": tag, "iso_code": code, "iso_code_votes": code_votes,
         "size_class": size_class, "heading_deg": None if yaw is None else round(float(np.degrees(yaw)), 3),
         "footprint": None, "n_points": int(n_points), "tracks": sorted(t.name for t in tracks),
         "cameras": sorted({t.name.split(":")[0] for t in tracks}),
         "first_frame": frames[0] if frames else None, "last_frame": frames[-1] if frames else None,
         "uncertainty_m": None, "radius": None if radius is None else round(float(radius), 4)}
    if fit is not None:
        d["footprint"] = fit.footprint().round(4).tolist()
        d["size"] = [float(v) for v in fit.size]
        d["uncertainty_m"] = round(fit.reported_uncertainty_m, 3)
    return d


def model_workspace(workspace, cfg: ModelConfig | None = None, log=print, tracks_dir=None) -> list[dict]:
    """The model stage: ``clouds/`` (+ tracks, survey, identities) -> ``models.json``."""
    from .survey import load_survey
    cfg = cfg or ModelConfig()
    ws = Path(workspace)
    survey = load_survey(ws, check_images=False)
    tracks = load_track_clouds(ws, survey, tracks_dir)
    attach_identities(ws, tracks)
    models = build_models(tracks, _ground_z(survey), cfg, log=log)
    for i, m in enumerate(models):
        m["id"] = f"V{i + 1:03d}"
    write_json(ws / "models.json", {"kind": cfg.kind, "containers": models})
    return models
