"""The cuboid model: a yaw-oriented ISO 668 box fitted to a track's wall and roof points and
to its 2D boxes projected through the rig and poses (see the package docstring)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import (box_corners, convex_overlap_area, convex_polygons_apart, footprint, footprints, polygon_area,
                        transform_points)
from ..iso6346 import SIZE_CLASSES
from .clouds import Observation

SLIDE_STEP_M = 0.25  # m: the slide along a face in fit_cuboid, finer than the refinement grid's span (0.3 m)
# A fit whose cost lies within this share of the best explains the evidence as well as the
# best: the positions within it make ``Cuboid.uncertainty_m``, and size classes within it
# are undecided (vat.model.size).
FLAT_SHARE = 0.05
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
    """Distance of points to the surface of the box (walls and roof), m: (N,) for one
    ``centre_xy`` (2,), (C, N) for C centres (C, 2), each row what its centre alone gives."""
    u, v = _box_frame(xyz, centre_xy, yaw)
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


def _box_frame(xy, centre_xy, yaw):
    """Plan coordinates (u along the box's length, v across it) of points or cameras
    (N, 2 or more) in the frame of a box at ``centre_xy`` turned by ``yaw``: (N,) each, or
    (C, N) for C centres (C, 2)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.atleast_2d(np.asarray(xy, float))[:, :2] - np.asarray(centre_xy, float)[..., None, :]
    return c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]


def _nearest_wall_is_end(u, v, L, W) -> np.ndarray:
    """Per point (box frame ``u``, ``v``), whether its nearest wall is an end (+-u), not a
    side (+-v)."""
    return (np.abs(u) - L / 2) > (np.abs(v) - W / 2)


def _seen_through(xyz, eye_xy, centre_xy, yaw, size) -> np.ndarray:
    """Points on a wall of the box that faces away from every camera (``eye_xy``, (K, 2):
    where the track was seen from): the box would hide them.  This is what tells a box
    standing behind a seen face from one standing in front of it, on the cameras' side."""
    L, W, _ = size
    (u, v), (eu, ev) = _box_frame(xyz, centre_xy, yaw), _box_frame(eye_xy, centre_xy, yaw)
    on_u = _nearest_wall_is_end(u, v, L, W)
    # the wall at +u faces away from every camera when all of them stand at smaller u than
    # the point (and so on for -u, +-v)
    eu_max, eu_min = eu.max(axis=-1, keepdims=True), eu.min(axis=-1, keepdims=True)
    ev_max, ev_min = ev.max(axis=-1, keepdims=True), ev.min(axis=-1, keepdims=True)
    away_u = ((u > 0) & (u > eu_max)) | ((u < 0) & (u < eu_min))
    away_v = ((v > 0) & (v > ev_max)) | ((v < 0) & (v < ev_min))
    return np.where(on_u, away_u, away_v)


def _to_seen_wall(xyz, eye_xy, centre_xy, yaw, size) -> np.ndarray:
    """Distance (m, in plan) of each point to the nearest wall of the box that faces a
    camera (``eye_xy``: a camera beyond the wall's plane), inf where none does: how far a
    point ``_seen_through`` would have to move to lie where a camera could have seen it.
    A point a little inside a seen long side near its end is nearest to the end wall, which
    faces away: it is off the seen surface by its small distance to the side, no more."""
    L, W, _ = size
    (u, v), (eu, ev) = _box_frame(xyz, centre_xy, yaw), _box_frame(eye_xy, centre_xy, yaw)
    out = np.full(u.shape, np.inf)
    over_v, over_u = np.maximum(np.abs(v) - W / 2, 0), np.maximum(np.abs(u) - L / 2, 0)
    eu_max, eu_min = eu.max(axis=-1, keepdims=True), eu.min(axis=-1, keepdims=True)
    ev_max, ev_min = ev.max(axis=-1, keepdims=True), ev.min(axis=-1, keepdims=True)
    for seen, dist in ((eu_max > L / 2, np.hypot(u - L / 2, over_v)), (eu_min < -L / 2, np.hypot(u + L / 2, over_v)),
                       (ev_max > W / 2, np.hypot(v - W / 2, over_u)), (ev_min < -W / 2, np.hypot(v + W / 2, over_u))):
        out = np.where(seen, np.minimum(out, dist), out)  # per centre: only the walls a camera faces
    return out


_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]


def _edge_weights(n=7, spacing: float | None = None, size=None):
    """Weights (M, 8) turning a box's 8 corners into points along each of its 12 edges: n per
    edge, or with ``spacing`` (m) one every ``spacing`` along an edge of a box of ``size``
    (L, W, H), corners included."""
    rows = []
    for a, b in _EDGES:
        if spacing is None:
            m = n
        else:
            length = size[0] if (a, b) in ((0, 1), (2, 3), (4, 5), (6, 7)) else size[1] if (a, b) in (
                (1, 2), (3, 0), (5, 6), (7, 4)) else size[2]
            m = int(np.ceil(length / spacing)) + 1
        s = np.linspace(0, 1, m)
        W = np.zeros((m, 8))
        W[:, a], W[:, b] = 1 - s, s
        rows.append(W)
    return np.concatenate(rows)


_EDGE_WEIGHTS = _edge_weights()
# With occluders the box's image is cut where a neighbour hides it, between two samples of
# an edge: sample the edges at one spacing whatever the box's size, so that two boxes
# sharing a face (a 20 ft and a 40 ft behind one door end) are sampled alike on it.  Half
# a metre is a fifth of a container's width (a neighbour's edge falls within a quarter
# of the door's width of a sample).
OCCLUDED_EDGE_SPACING_M = 0.5
_FINE_WEIGHTS: dict = {}


def _fine_weights(corners: np.ndarray) -> np.ndarray:
    size = (round(float(np.linalg.norm(corners[1] - corners[0])), 3),
            round(float(np.linalg.norm(corners[3] - corners[0])), 3), round(float(corners[4, 2] - corners[0, 2]), 3))
    if size not in _FINE_WEIGHTS:
        _FINE_WEIGHTS[size] = _edge_weights(spacing=OCCLUDED_EDGE_SPACING_M, size=size)
    return _FINE_WEIGHTS[size]


@dataclass(frozen=True)
class Occluder:
    """Another container's box, which may hide part of the one being fitted."""
    centre_xy: tuple
    yaw: float
    size: tuple  # (L, W, H)
    ground_z: float

    @classmethod
    def of(cls, fit: "Cuboid") -> "Occluder":
        return cls(tuple(float(v) for v in fit.centre[:2]), float(fit.yaw), tuple(fit.size), float(fit.ground_z))


HIDDEN_BLOCK = 1 << 18  # segments per block of ``hidden_by`` (2 MB per float64 temporary)
POINT_BLOCK = 1 << 18  # points x centres per block of ``fit_cuboid``'s point cost
COST_BLOCK = 1 << 18  # samples x views per block of ``_BoxViews.costs`` (6 MB per (.., 3) float64 temporary)


def hidden_by(eyes: np.ndarray, pts: np.ndarray, occluders: list) -> np.ndarray:
    """(K, N) mask: the segment from camera centre ``eyes[k]`` to point ``pts[n]`` passes
    through one of the ``occluders`` (slab test in each box's own frame) before it reaches
    the point.  Points are taken in blocks of at most ``HIDDEN_BLOCK`` segments: the test's
    temporaries are (K, N) arrays, and a whole shortlist's spread samples seen from every
    camera of a long track made them hundreds of megabytes."""
    eyes, pts = np.asarray(eyes, float), np.asarray(pts, float)
    block = max(1, HIDDEN_BLOCK // max(len(eyes), 1))
    if len(pts) > block:
        return np.concatenate([_hidden_block(eyes, pts[i:i + block], occluders) for i in range(0, len(pts), block)],
                              axis=1)
    return _hidden_block(eyes, pts, occluders)


HIDES_ANY_BLOCK = 1 << 15
"""Segments per block of ``hides_any``: small, so that an occluder hiding something is
told after a block or two, large enough that a block's numpy calls outweigh their overhead."""


def hides_any(eyes: np.ndarray, pts: np.ndarray, occluders: list) -> bool:
    """``hidden_by(eyes, pts, occluders).any()``, the points taken a block at a time and
    stopping at the first hidden segment (the test runs on each block as ``hidden_by`` runs
    on it, so the answer is the same)."""
    eyes, pts = np.asarray(eyes, float), np.asarray(pts, float)
    block = max(1, HIDES_ANY_BLOCK // max(len(eyes), 1))
    return any(_hidden_block(eyes, pts[i:i + block], occluders).any() for i in range(0, len(pts), block))


def _hidden_block(eyes: np.ndarray, pts: np.ndarray, occluders: list) -> np.ndarray:
    """``hidden_by`` on one block of points."""
    out = np.zeros((len(eyes), len(pts)), bool)
    both = np.concatenate([eyes, pts])
    span_lo, span_hi = both.min(axis=0), both.max(axis=0)  # every segment lies in this box
    for o in occluders:
        c, s = np.cos(o.yaw), np.sin(o.yaw)
        L, W, H = o.size
        r = 0.5 * float(np.hypot(L, W))  # the occluder's footprint lies in this circle
        near = np.clip(o.centre_xy, span_lo[:2], span_hi[:2])
        if np.hypot(*(near - np.asarray(o.centre_xy))) > r or span_hi[2] < o.ground_z or span_lo[2] > o.ground_z + H:
            continue  # no segment can reach it: the same answer without the slab test
        cx, cy = o.centre_xy
        # one slab (axis of the box's own frame) at a time, each a (K, N) array: the
        # segment is inside the box for t in [max of the entries, min of the exits]
        t_in = t_out = None
        for e_ax, p_ax, lo, hi in (
                (c * (eyes[:, 0] - cx) + s * (eyes[:, 1] - cy), c * (pts[:, 0] - cx) + s * (pts[:, 1] - cy), -L / 2, L / 2),
                (-s * (eyes[:, 0] - cx) + c * (eyes[:, 1] - cy), -s * (pts[:, 0] - cx) + c * (pts[:, 1] - cy), -W / 2, W / 2),
                (eyes[:, 2] - o.ground_z, pts[:, 2] - o.ground_z, 0.0, H)):
            e = e_ax[:, None]
            d = p_ax[None, :] - e
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = 1.0 / d
            t1, t2 = (lo - e) * inv, (hi - e) * inv
            zero = d == 0  # parallel to the slab: inside it for every t, or never
            if zero.any():
                inside = np.broadcast_to((e >= lo) & (e <= hi), d.shape)
                t1 = np.where(zero, np.where(inside, -np.inf, np.inf), t1)
                t2 = np.where(zero, np.where(inside, np.inf, -np.inf), t2)
            a_in, a_out = np.minimum(t1, t2), np.maximum(t1, t2)
            if t_in is None:
                t_in, t_out = a_in, a_out
            else:
                np.maximum(t_in, a_in, out=t_in)
                np.minimum(t_out, a_out, out=t_out)
        out |= (t_out >= np.maximum(t_in, 0.0)) & (t_in < 1.0 - 1e-6)
    return out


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
    projected into all of them at once (``_projected_box`` per view, vectorised, except that a
    box reaching out of the lens's view is clipped at the image edge: ``_beyond_view``)."""

    def __init__(self, observations: list):
        by_cam: dict[int, list] = {}
        for ob in observations:
            by_cam.setdefault(id(ob.camera), []).append(ob)
        self.n = len(observations)
        self.groups = [(obs[0].camera, np.array([o.cam_from_world[:3, :3] for o in obs]),
                        np.array([o.cam_from_world[:3, 3] for o in obs]), np.array([o.box for o in obs], float),
                        np.array([o.centre for o in obs], float))
                       for obs in by_cam.values()]

    def cost(self, corners: np.ndarray, occluders: list | None = None, face: tuple | None = None) -> float:
        """Mean over the views of 1 - IoU between the box's image (the bounding box of its
        projected edges, clipped to the image) and the track box; 1 where it is unseen.

        ``occluders``: other containers' boxes (``Occluder``).  A track box shows only what
        the camera saw of the container, so the box's image is then made of the edge points
        that no occluder hides (the segment from the camera to the point passes through
        none): the far part of a container standing between neighbours, hidden behind
        them, is neither demanded nor penalised by the track boxes.

        ``face``: the end wall that carries the track's points (its two bottom corners'
        indices, ``end_face``).  A track box then need only be explained by that wall's
        image, where it is explained better so: in a row seen end-on the cameras see a door
        end and nothing of the walls behind it, hidden by neighbours that may not be
        modelled yet, so the whole box's image, which grows as the cameras pass, would
        count against the right box and for one lying along the row.  (Not a long side:
        the whole box adds only the end's sliver to its image, and where part of the side
        is hidden, a car before it, the end's sliver is what pins the box along it.)"""
        return float(self.costs(np.asarray(corners, float)[None], occluders, [face])[0])

    def costs(self, corners: np.ndarray, occluders: list | None = None, faces: list | None = None) -> np.ndarray:
        """``cost`` of each of C candidate boxes (``corners`` (C, 8, 3), ``faces`` one per box
        or None), all projected at once: each the number ``cost`` gives for it alone."""
        out = np.zeros(len(corners))
        if not self.n or not len(corners):
            return out
        fine = bool(occluders)
        faces = faces if faces is not None else [None] * len(corners)
        alike: dict = {}  # boxes sampled by the same weights go together
        for i, (c, face) in enumerate(zip(corners, faces)):
            w = _fine_weights(c) if fine else _EDGE_WEIGHTS
            fw = None if face is None else _face_weights(c, face, fine)
            alike.setdefault((id(w), id(fw)), (w, fw, []))[2].append(i)
        for w, fw, idx in alike.values():
            per_box = (len(w) + (0 if fw is None else len(fw))) * self.n
            step = max(1, COST_BLOCK // per_box)
            for j in range(0, len(idx), step):
                sel = idx[j:j + step]
                out[sel] = self._costs(corners[sel], w, fw, occluders)
        return out

    def _costs(self, corners, w, fw, occluders) -> np.ndarray:
        pts = np.matmul(w, corners)  # (C, n, 3)
        n_box = pts.shape[1]
        if fw is not None:
            pts = np.concatenate([pts, np.matmul(fw, corners)], axis=1)
        n_c, n_pts = pts.shape[:2]
        total = np.zeros(n_c)
        for cam, R, t, boxes, eyes in self.groups:
            k = len(boxes)
            P = (np.matmul(pts[:, None], R.transpose(0, 2, 1)[None]) + t[None, :, None, :]).reshape(-1, 3)
            uv, valid = cam.project(P)
            uv = _beyond_view(cam, P, uv, valid)
            valid = valid.reshape(n_c, k, n_pts)
            # (2, C, k, n): u and v each contiguous along the samples, which are reduced
            uv = np.ascontiguousarray(uv.T).reshape(2, n_c, k, n_pts)
            seen = None
            if occluders:  # (C, k, n)
                seen = ~hidden_by(eyes, pts.reshape(-1, 3), occluders).reshape(k, n_c, n_pts).transpose(1, 0, 2)
            size = np.array([cam.width, cam.height], float)
            cost = _image_cost(uv[..., :n_box], valid[..., :n_box], None if seen is None else seen[..., :n_box], boxes, size)
            if fw is not None:
                cost = np.minimum(cost, _image_cost(uv[..., n_box:], valid[..., n_box:],
                                                    None if seen is None else seen[..., n_box:], boxes, size))
            total += np.ascontiguousarray(cost).sum(axis=-1)
        return total / self.n


def _image_cost(uv, valid, seen, boxes, size) -> np.ndarray:
    """Per view (k), 1 - IoU of the bounding box of the samples' images (``uv`` (2, ..., k, n),
    ``valid`` (..., k, n); ``seen`` (..., k, n) or None: the samples no occluder hides) with the
    track box; 1 where no sample projects or nothing is seen.  (...: candidate boxes.)"""
    ok = valid.any(axis=-1)
    if seen is not None:
        ok &= seen.any(axis=-1)
        lo_raw = np.moveaxis(uv.min(axis=-1, where=seen, initial=np.inf), 0, -1)
        hi_raw = np.moveaxis(uv.max(axis=-1, where=seen, initial=-np.inf), 0, -1)
        lo_raw = np.where(np.isfinite(lo_raw), lo_raw, 0.0)
        hi_raw = np.where(np.isfinite(hi_raw), hi_raw, 0.0)
    else:
        lo_raw, hi_raw = np.moveaxis(uv.min(axis=-1), 0, -1), np.moveaxis(uv.max(axis=-1), 0, -1)
    lo, hi = np.clip(lo_raw, 0, size), np.clip(hi_raw, 0, size)
    ok &= ((hi - lo) >= 1).all(axis=-1)
    ix = np.maximum(0.0, np.minimum(hi[..., 0], boxes[:, 2]) - np.maximum(lo[..., 0], boxes[:, 0]))
    iy = np.maximum(0.0, np.minimum(hi[..., 1], boxes[:, 3]) - np.maximum(lo[..., 1], boxes[:, 1]))
    inter = ix * iy
    union = np.prod(hi - lo, axis=-1) + np.prod(boxes[:, 2:] - boxes[:, :2], axis=1) - inter
    return np.where(ok, 1.0 - inter / np.maximum(union, 1e-9), 1.0)


def _beyond_view(cam, P: np.ndarray, uv: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """``uv`` with the samples beyond the lens's field of view (``valid`` False) put where
    their direction from the optical axis leaves the image: a box that reaches out of view
    (a 40 ft container's far end beside or behind the camera that sees its door end) has
    its image clipped at the image's edge, as the track box is, not the view counted as
    one where the box is unseen.  (The lens maps the field of view's rim beyond the image
    edge, so a sample past the rim lies beyond the edge in that direction.)"""
    out = np.where(np.isfinite(uv), uv, 0.0)
    if valid.all():
        return out
    bad = ~valid
    d = P[bad, :2] * [cam.fx, cam.fy]  # the image direction (fisheye: radial from the centre)
    n = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.where(n > 1e-12, d / np.maximum(n, 1e-12), [1.0, 0.0])
    c = np.array([cam.cx, cam.cy])
    size = np.array([cam.width, cam.height], float)
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = np.where(d > 0, (size - c) / d, np.where(d < 0, -c / d, np.inf))  # to each edge
    out[bad] = c + np.min(reach, axis=1, keepdims=True) * d
    return out


# the walls by their bottom corners (``box_corners``' order): -v side, +u end, +v side, -u end
WALLS = ((0, 1), (1, 2), (2, 3), (3, 0))
_FACE_WEIGHTS: dict = {}


def _face_weights(corners: np.ndarray, face: tuple, fine: bool) -> np.ndarray:
    """Weights (M, 8) turning the box's corners into points along the four edges of one
    wall (``face``: its bottom corners), as ``_EDGE_WEIGHTS`` (``fine``: as
    ``_fine_weights``) sample the whole box's edges."""
    a, b = face
    width = round(float(np.linalg.norm(corners[b] - corners[a])), 3)
    height = round(float(corners[a + 4, 2] - corners[a, 2]), 3)
    key = (face, fine, width, height)
    if key not in _FACE_WEIGHTS:
        rows = []
        for p, q, length in ((a, b, width), (a + 4, b + 4, width), (a, a + 4, height), (b, b + 4, height)):
            m = int(np.ceil(length / OCCLUDED_EDGE_SPACING_M)) + 1 if fine else 7
            s = np.linspace(0, 1, m)
            w = np.zeros((m, 8))
            w[:, p], w[:, q] = 1 - s, s
            rows.append(w)
        _FACE_WEIGHTS[key] = np.concatenate(rows)
    return _FACE_WEIGHTS[key]


def end_face(xyz: np.ndarray, centre_xy, yaw: float, size) -> tuple | None:
    """The wall (bottom corners' indices, ``WALLS``) that most of the points lie nearest,
    where it is an end wall of the box at ``centre_xy``, ``yaw`` (``size``); else None."""
    return end_faces(xyz, np.asarray(centre_xy, float)[None], yaw, size)[0]


def end_faces(xyz: np.ndarray, centres: np.ndarray, yaw: float, size) -> list:
    """``end_face`` for each of the centres (C, 2)."""
    L, W, _ = size
    u, v = _box_frame(xyz, centres, yaw)
    on_u = _nearest_wall_is_end(u, v, L, W)
    counts = np.stack([np.sum(~on_u & (v < 0), axis=-1), np.sum(on_u & (u > 0), axis=-1), np.sum(~on_u & (v > 0), axis=-1),
                       np.sum(on_u & (u < 0), axis=-1)], axis=-1)
    return [WALLS[k] if k in (1, 3) else None for k in np.argmax(counts, axis=-1).tolist()]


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
    # with ``fit_cuboid(per_class=True)``: the best fit of every size class and its cost
    # (with the ``avoid`` term), from which vat.model.size decides the class
    alternatives: dict | None = None
    class_costs: dict | None = None
    # with ``fit_cuboid(turned=True)``: the cost of the best fit whose long axis lies across
    # this one's (any class), refined as this one was
    turned_cost: float | None = None

    @property
    def orientation_open(self) -> bool:
        """Whether the fit turned by a right angle explains the evidence as well (its cost
        within ``FLAT_SHARE``): a few points on one corner, part of an end and part of a
        side, say little of which face is which."""
        return self.turned_cost is not None and self.turned_cost <= self.cost * (1 + FLAT_SHARE) + 1e-9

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


def axes_across(yaw_a: float, yaw_b: float) -> bool:
    """Whether two boxes' long axes lie across each other (more than 45 degrees apart)."""
    return bool(abs(np.sin(yaw_a - yaw_b)) > np.sin(np.radians(45)))


def interpenetration(fp: np.ndarray, others) -> float:
    """How far a footprint stands inside others: the sum over ``others`` of the overlap's
    share of the smaller footprint, less ``OVERLAP_TOLERANCE``, where positive.  ``others``:
    footprints, or an (M, 4, 2) array of them."""
    return float(interpenetrations(np.asarray(fp, float)[None], others)[0])


def interpenetrations(fps: np.ndarray, others) -> np.ndarray:
    """``interpenetration`` of each of the footprints ``fps`` (C, N, 2): (C,).  Only the
    pairs that touch are clipped (``convex_polygons_apart`` tells the others, whose overlap
    is 0, all at once; in a row of neighbours most candidates touch none), in the order of
    ``others``, so each sum is the one clipping every pair would give."""
    out = np.zeros(len(fps))
    if not len(others) or not len(fps):
        return out
    try:
        stack = np.asarray(others, float)
    except ValueError:  # footprints of different vertex counts
        stack = None
    if stack is not None and stack.ndim == 3:
        touch = ~convex_polygons_apart(fps, stack)
    else:
        touch = np.ones((len(fps), len(others)), bool)
    areas: dict = {}
    for i in np.nonzero(touch.any(axis=1))[0]:
        fp = fps[i]
        a = polygon_area(fp)
        total = 0.0
        for m in np.nonzero(touch[i])[0]:
            o = others[m]
            if np.linalg.norm(fp.mean(axis=0) - o.mean(axis=0)) > OVERLAP_REACH_M:
                continue
            if m not in areas:
                areas[m] = polygon_area(o)
            share = convex_overlap_area(fp, o) / max(min(a, areas[m]), 1e-9)
            total += max(0.0, share - OVERLAP_TOLERANCE)
        out[i] = total
    return out


def fit_cuboid(xyz: np.ndarray, observations: list, ground_z: float, box_weight: float = 1.0,
               size_class: str | None = None, avoid: list | None = None, occluders: list | None = None,
               per_class: bool = False, seeds: list | None = None, turned: bool = False,
               yaw: float | None = None) -> Cuboid | None:
    """Fit a yaw-oriented ISO container box to wall/roof points and the track's 2D boxes.

    Candidates (size class x the two axis assignments x face positions) are ranked by the
    points' distance to the surface alone; the best few of each size class are then scored
    with the 2D-box term too, and the winner is refined on a coarse-to-fine grid.
    ``size_class`` (from the size-type code painted on the container) fixes the class: a
    door end seen head-on shows nothing of the container's length.  ``avoid``: footprints of
    other containers; standing inside one costs ``AVOID_WEIGHT`` per share of overlap
    (``interpenetration``).  ``occluders``: other containers' boxes that may hide part of
    this one from the cameras (``_BoxViews.cost``).  With ``per_class`` every size class is
    refined, not only the winner's, and ``Cuboid.alternatives`` holds the best fit of each
    (what ``vat.model.size`` decides the class from).  ``seeds``: (centre_xy, yaw, size
    class) of earlier fits, candidates too (a refit is then never worse than they are).
    With ``turned`` the best candidate whose axis lies across the winner's is refined too,
    its cost kept as ``Cuboid.turned_cost`` (``Cuboid.orientation_open``).  ``yaw``
    (radians, modulo 90 degrees) replaces the yaw the points line up into walls along.
    ``Cuboid.cost`` is the fit's cost without the ``avoid`` term."""
    if len(xyz) < 6:
        return None
    yaw0 = estimate_yaw(xyz[:, :2]) if yaw is None else float(yaw)
    # every track box has a say: a dozen of them, as this took once for speed, left a
    # container whose points lie on part of one face (R1 behind the car) up to 0.7 m off,
    # depending on which dozen
    views = _BoxViews(observations)

    # where the track was seen from: a point can only lie on a wall that faces a camera
    eye = (np.array([o.centre[:2] for o in observations[:: max(1, len(observations) // 24)]])
           if observations else None)

    # candidates are costed together, as many at a time as keep a temporary near POINT_BLOCK
    per_block = max(1, POINT_BLOCK // max(len(xyz), 1))

    def point_costs(centres, yaw, size) -> np.ndarray:
        """(C,) the point cost of each of the centres (C, 2)."""
        out = np.empty(len(centres))
        for i in range(0, len(centres), per_block):
            ctr = centres[i:i + per_block]
            d = np.minimum(_surface_distance(xyz, ctr, yaw, *size, ground_z), 0.5)
            if eye is not None:
                away = _seen_through(xyz, eye, ctr, yaw, size)
                if away.any():  # off the seen surface: by the distance to a seen wall, at most 0.5
                    d = np.where(away, np.maximum(d, np.minimum(_to_seen_wall(xyz, eye, ctr, yaw, size), 0.5)), d)
            out[i:i + per_block] = np.mean(d, axis=-1) / 0.1
        return out

    mid = xyz[:, :2].mean(axis=0)
    avoid = [a for a in (avoid or []) if np.linalg.norm(a.mean(axis=0) - mid) < AVOID_REACH_M]
    occluders = [o for o in (occluders or []) if np.linalg.norm(np.asarray(o.centre_xy) - mid) < AVOID_REACH_M]

    def penalties(centres, yaw, size) -> np.ndarray:
        if not avoid:
            return np.zeros(len(centres))
        return AVOID_WEIGHT * interpenetrations(footprints(centres, size[0], size[1], yaw), avoid)

    def totals(centres, yaw, size) -> np.ndarray:
        """(C,) the fit's cost at each of the centres (C, 2), for one yaw and size."""
        centres = np.asarray(centres, float).reshape(-1, 2)
        corners = np.array([box_corners([c[0], c[1], ground_z], size, yaw) for c in centres])
        faces = None if occluders_given else end_faces(xyz, centres, yaw, size)
        return (point_costs(centres, yaw, size) + box_weight * views.costs(corners, occluders, faces)
                + penalties(centres, yaw, size))

    def total(centre, yaw, size) -> float:
        return float(totals(centre, yaw, size)[0])

    def best_of(centres, ks, k_best, ctr_best, tried):
        """The first of the centres that costs less than ``k_best``, and the least (what
        trying them one by one, keeping each that beats the best so far, ends with); each
        centre and its cost go onto ``tried``."""
        tried.extend(zip(ks.tolist(), centres))
        i = int(np.argmin(np.where(np.isnan(ks), np.inf, ks)))
        return (float(ks[i]), centres[i]) if ks[i] < k_best else (k_best, ctr_best)

    # Without the other models as occluders, nothing says what hides the walls behind the
    # face the points lie on: its own image may explain a track box (``_BoxViews.cost``).
    # With them, only the whole box's unhidden image does: a longer box whose end would
    # show beyond a neighbour and is not in the track boxes is then ruled out.
    occluders_given = occluders
    shortlist = []
    classes = {size_class: SIZE_CLASSES[size_class]} if size_class in SIZE_CLASSES else SIZE_CLASSES
    occluders = []  # none while ranking: see below
    for cls, size in classes.items():
        L, W, H = size
        ranked = []
        for yaw in (yaw0, yaw0 + np.pi / 2):
            c, s = np.cos(yaw), np.sin(yaw)
            u = c * xyz[:, 0] + s * xyz[:, 1]
            v = -s * xyz[:, 0] + c * xyz[:, 1]
            centres = np.array([[c * cu - s * cv, s * cu + c * cv]
                                for cu in _axis_candidates(u, L) for cv in _axis_candidates(v, W)])
            ks = point_costs(centres, yaw, size) + penalties(centres, yaw, size)
            ranked += [(k, centre, yaw) for k, centre in zip(ks.tolist(), centres)]
        ranked.sort(key=lambda t: t[0])
        picked = ranked[:4]
        # one visible face fits the points as well as a long side as it does as an end (a
        # door end seen head-on): the other axis assignment's best always gets a say, and
        # the projection against the track boxes tells them apart
        if len({round(float(y), 6) for _, _, y in picked}) == 1:
            picked += [next(r for r in ranked if abs(r[2] - picked[0][2]) > 1e-6)]
        shortlist += [(ctr, yaw, cls) for _, ctr, yaw in picked]
    shortlist += [(np.asarray(c, float)[:2], float(y), k) for c, y, k in (seeds or []) if k in classes]
    # Only the occluders that hide part of some candidate from some camera count (a box far
    # off or behind the cameras changes nothing, and testing it in every view is costly).
    if occluders_given:
        eyes_all = np.array([o.centre for o in observations]) if observations else np.zeros((0, 3))
        samples = np.concatenate([_fine_weights(box_corners([c[0], c[1], ground_z], SIZE_CLASSES[k], y))
                                  @ box_corners([c[0], c[1], ground_z], SIZE_CLASSES[k], y) for c, y, k in shortlist])
        # a candidate may slide by half its length: grow each sample set by that much
        spread = _spread(samples, shortlist)
        occluders = [o for o in occluders_given if len(eyes_all) and hides_any(eyes_all, spread, [o])]
    shortlist = [(total(ctr, yaw, SIZE_CLASSES[cls]), ctr, yaw, cls) for ctr, yaw, cls in shortlist]

    # every class refined (per_class): slide in steps of twice SLIDE_STEP_M, which the
    # refinement grid's span (+-0.3 m) still closes, for the time four refinements take
    step_m = 2 * SLIDE_STEP_M if per_class else SLIDE_STEP_M

    def refine(centre, yaw, cls):
        size = SIZE_CLASSES[cls]
        c, s = np.cos(yaw), np.sin(yaw)
        k_best, ctr_best = total(centre, yaw, size), centre
        costs = [(k_best, ctr_best)]  # every centre tried, with its cost
        # Points on part of one face leave the box free to slide along that face: every
        # candidate above was ranked by the points alone, so slide the winner along each axis
        # by up to half its extent and let the 2D boxes decide too.
        for axis, extent in ((np.array([c, s]), size[0]), (np.array([-s, c]), size[1])):
            ds = np.arange(-extent / 2, extent / 2 + 1e-9, step_m)
            ctrs = ctr_best + ds[:, None] * axis
            k_best, ctr_best = best_of(ctrs, totals(ctrs, yaw, size), k_best, ctr_best, costs)
        for step in (0.1, 0.03):
            du, dv = (g.ravel() for g in np.meshgrid(np.arange(-3, 4) * step, np.arange(-3, 4) * step, indexing="ij"))
            ctrs = ctr_best + np.stack([c * du - s * dv, s * du + c * dv], axis=1)
            k_best, ctr_best = best_of(ctrs, totals(ctrs, yaw, size), k_best, ctr_best, costs)
        near = np.array([ctr for k, ctr in costs if k <= k_best * (1 + FLAT_SHARE) + 1e-6])
        unc = float(np.max(np.linalg.norm(near - ctr_best, axis=1))) + 0.03
        L, W, H = size
        d = _surface_distance(xyz, ctr_best, yaw, L, W, H, ground_z)
        k_fit = k_best - float(penalties([ctr_best], yaw, size)[0])
        yaw_out = float((yaw + np.pi) % (2 * np.pi) - np.pi)
        return k_best, Cuboid(np.array([ctr_best[0], ctr_best[1], ground_z + H / 2]), yaw_out, cls, size, ground_z,
                              k_fit, float(np.median(d)), unc, len(xyz))

    if not per_class:
        _, centre, yaw, cls = min(shortlist, key=lambda t: t[0])
        fit = refine(centre, yaw, cls)[1]
        across = [t for t in shortlist if axes_across(t[2], yaw)] if turned else []
        if across:
            _, c2, y2, k2 = min(across, key=lambda t: t[0])
            fit.turned_cost = refine(c2, y2, k2)[1].cost
        return fit
    refined = {}
    for cls in classes:
        _, centre, yaw, _ = min((t for t in shortlist if t[3] == cls), key=lambda t: t[0])
        refined[cls] = refine(centre, yaw, cls)
    best = min(refined, key=lambda k: refined[k][0])
    fit = refined[best][1]
    fit.alternatives = {k: f for k, (_, f) in refined.items()}
    fit.class_costs = {k: float(t) for k, (t, _) in refined.items()}
    return fit


def _spread(samples: np.ndarray, shortlist: list) -> np.ndarray:
    """The samples and copies of them moved half a box length either way along each
    candidate's axes (where the slide in ``fit_cuboid`` may take it)."""
    out = [samples]
    half_l = max(v[0] for v in SIZE_CLASSES.values()) / 2
    half_w = max(v[1] for v in SIZE_CLASSES.values()) / 2
    for yaw in {round(float(y), 6) for _, y, _ in shortlist}:
        for axis, reach in ((np.array([np.cos(yaw), np.sin(yaw), 0.0]), half_l),
                            (np.array([-np.sin(yaw), np.cos(yaw), 0.0]), half_w)):
            out += [samples + axis * reach, samples - axis * reach]
    return np.concatenate(out)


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
