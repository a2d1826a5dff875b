"""The cuboid model: a yaw-oriented ISO 668 box fitted to a track's wall and roof points and
to its 2D boxes projected through the rig and poses (see the package docstring)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import box_corners, convex_overlap_area, footprint, polygon_area, transform_points
from ..iso6346 import SIZE_CLASSES
from .clouds import Observation

SLIDE_STEP_M = 0.25  # m: the slide along a face in fit_cuboid, finer than the refinement grid's span (0.3 m)
# Two containers on the ground cannot stand in one place.  Fitted footprints of neighbours
# in a tight row (0.25 m apart) may overlap by their position noise, a few per cent of the
# smaller one; beyond that, each further share of overlap costs AVOID_WEIGHT (the fit
# cost's scale is about 1, so a model takes a clearly worse fit rather than stand inside
# another).
OVERLAP_TOLERANCE = 0.05
AVOID_WEIGHT = 10.0

# Reaches: how far apart two models may stand and still interact.  They are culling radii
# bounded by the largest ISO 668 container (40 ft: 12.19 x 2.44 m, half diagonal 6.22 m),
# not settings: any value above the bound gives the same models (tests/test_model.py
# checks the bound), a smaller one would miss overlaps.
OVERLAP_REACH_M = 13.0
"""Footprints whose centres lie farther apart cannot overlap (2 x 6.22 m = 12.44 m)."""
GROUP_REACH_M = 15.0
"""Track fits compared for grouping: OVERLAP_REACH_M and 2 m for a fit's own error."""
AVOID_REACH_M = 20.0
"""Footprints a fit must keep clear of: OVERLAP_REACH_M around the fit plus the ~7 m its
candidates may slide from the points' centre (a 40 ft face seen at one end)."""
REFIT_REACH_M = 2 * OVERLAP_REACH_M
"""_separate keeps a model's refit unless another moved this close: the overlap reach of
the moved model's old and new place, and as much again for where the refit may go."""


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
        if np.linalg.norm(fp.mean(axis=0) - o.mean(axis=0)) > OVERLAP_REACH_M:
            continue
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
    avoid = [a for a in (avoid or []) if np.linalg.norm(a.mean(axis=0) - mid) < AVOID_REACH_M]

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
