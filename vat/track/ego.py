"""Ego-motion prediction for the tracker: moving boxes by the camera's known motion.

The containers are static, so almost all of their motion in the image is the camera's
own motion, which the survey knows (robot pose per frame, rig calibration).  A point
seen at pixel uv in camera pose 1 lies on the ray r = unproject(uv); at depth lam it is
X1 = lam r, and in camera pose 2 it is seen at project(R_21 X1 + t_21).  For lam -> inf
(or a pure rotation) this is project(R_21 r): the fisheye counterpart of the infinite
homography K R K^-1.  A box is moved by moving points on its outline and taking their
bounding box, clipped to the image.

``EgoSortTracker`` is SORT (``vat.track.sort``) with its predictions moved this way."""
from __future__ import annotations

import numpy as np

from ..config import TrackConfig
from ..geometry import invert_T
from .sort import BoxTransform, IdAllocator, SortTracker

CONTAINER_HEIGHT_M = 2.59
"""Height of a standard ISO container (8 ft 6 in); high cubes are 2.90 m."""
CAMERA_HEIGHT_PRIOR_M = 0.75
"""Ring-camera height above the container's base before any box has measured it (Spot
standing, CAM+ on its back); refined from the boxes seen."""
EDGE_SAMPLES = 6
"""Points per box edge (corners included) moved by the ego-motion model."""


def box_outline(boxes, n: int = EDGE_SAMPLES) -> np.ndarray:
    """Points on the outline of each box: (T, 4) ``x1, y1, x2, y2`` -> (T, 4 (n - 1), 2),
    ``n`` points per edge, corners once."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    s = np.linspace(0.0, 1.0, n)[:-1]  # each edge without its end corner
    x1, y1, x2, y2 = (b[:, i:i + 1] for i in range(4))
    xs = np.concatenate([x1 + (x2 - x1) * s, np.broadcast_to(x2, (len(b), n - 1)),
                         x2 - (x2 - x1) * s, np.broadcast_to(x1, (len(b), n - 1))], axis=1)
    ys = np.concatenate([np.broadcast_to(y1, (len(b), n - 1)), y1 + (y2 - y1) * s,
                         np.broadcast_to(y2, (len(b), n - 1)), y2 - (y2 - y1) * s], axis=1)
    return np.stack([xs, ys], axis=2)


def lift_pixels(camera, uv, planes=None, max_range: float = 200.0) -> np.ndarray:
    """Scene points of pixels as homogeneous camera coordinates ``(r, w)`` (N, 4).

    in:  uv (N, 2) pixels; planes: None (every point infinitely far), or (N, 4) rows
         ``n, c`` of the plane ``n . X = c`` (camera coordinates) each pixel's scene
         point lies on; NaN rows, rays missing the plane in front, or beyond ``max_range``
         metres: infinitely far.
    out: (N, 4): ``r`` the unit ray, ``w = 1 / range`` (0 at infinity), so the point is
         ``r / w``; NaN rows where the pixel cannot be unprojected.  Any rigid motion
         ``T`` (4, 4) moves these points as ``h @ T.T``, and ``camera.project(h[:, :3])``
         sees them where the point is seen.
    """
    rays = camera.unproject(np.asarray(uv, dtype=np.float64).reshape(-1, 2))
    h = np.hstack([rays, np.zeros((len(rays), 1))])
    if planes is not None:
        planes = np.asarray(planes, dtype=np.float64).reshape(-1, 4)
        with np.errstate(invalid="ignore", divide="ignore"):
            lam = planes[:, 3] / np.einsum("ij,ij->i", planes[:, :3], rays)
        near = np.isfinite(lam) & (lam > 0) & (lam < max_range)
        h[near, 3] = 1.0 / lam[near]
    return h


def warp_pixels(camera, uv, T_c2_c1, planes_c1=None, max_range: float = 200.0):
    """Where pixels of camera pose 1 are seen from camera pose 2 (the same lens).

    in:  camera: FisheyeCamera or PinholeCamera; uv (N, 2) pixels in pose 1;
         T_c2_c1 (4, 4): pose-1 camera coordinates -> pose-2 camera coordinates;
         planes_c1: None (every point infinitely far: rotation only, the fisheye form of
         the infinite homography K R K^-1), or (N, 4) planes ``n, c`` (``n . X = c`` in
         pose-1 camera coordinates) on which each pixel's scene point lies (see
         ``lift_pixels``).
    out: (uv2 (N, 2), valid (N,)): valid is False where the ray cannot be unprojected or
         the moved point is outside the lens' field of view.
    """
    h = lift_pixels(camera, uv, planes_c1, max_range) @ np.asarray(T_c2_c1, dtype=np.float64).T
    uv2, valid = camera.project(h[:, :3])
    return uv2, valid & np.isfinite(h).all(axis=1)


MIN_IN_VIEW = 0.2
"""A moved box whose part inside the image is under this fraction of its area has left
the view (truth boxes need 20 % of the container visible)."""


def outline_box(camera, h_cam, min_size: float = 2.0, min_in_view: float = MIN_IN_VIEW) -> np.ndarray:
    """The image box of an outline of homogeneous camera points (P, 4) (``lift_pixels``):
    the bounding box of the points in the lens' field of view, clipped to the image; NaN
    (4,) when under half of them are in the field of view, when the clipped box keeps
    under ``min_in_view`` of the unclipped box's area, or is under ``min_size`` px."""
    h_cam = np.asarray(h_cam, dtype=np.float64).reshape(-1, 4)
    ok = np.isfinite(h_cam).all(axis=1)
    out = np.full(4, np.nan)
    if ok.sum() < len(h_cam) / 2:
        return out
    uv, valid = camera.project(h_cam[ok, :3])
    valid &= np.isfinite(uv).all(axis=1)
    if valid.sum() < len(h_cam) / 2:
        return out
    p = uv[valid]
    W, H = float(camera.width), float(camera.height)
    u1, v1 = p.min(axis=0)
    u2, v2 = p.max(axis=0)
    x1, y1 = max(u1, 0.0), max(v1, 0.0)
    x2, y2 = min(u2, W), min(v2, H)
    if (x2 - x1 >= min_size and y2 - y1 >= min_size
            and (x2 - x1) * (y2 - y1) >= min_in_view * (u2 - u1) * (v2 - v1)):
        out[:] = [x1, y1, x2, y2]
    return out


def lift_boxes(camera, boxes, planes=None) -> np.ndarray:
    """The outlines of boxes (T, 4) as homogeneous camera points (T, P, 4), each box's
    points on its plane (planes (T, 4) or None: at infinity), see ``lift_pixels``."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    pts = box_outline(b)
    n = pts.shape[1]
    if planes is not None:
        planes = np.repeat(np.asarray(planes, dtype=np.float64).reshape(-1, 4), n, axis=0)
    return lift_pixels(camera, pts.reshape(-1, 2), planes).reshape(len(b), n, 4)


def warp_boxes(camera, boxes, T_c2_c1, planes_c1=None, min_size: float = 2.0,
               border: float | None = None) -> np.ndarray:
    """Moves boxes of camera pose 1 to where the same (static) objects appear in pose 2.

    in:  boxes (T, 4) ``x1, y1, x2, y2`` px; T_c2_c1, camera: as ``warp_pixels``;
         planes_c1: None, or (T, 4) one plane per box (see ``warp_pixels``);
         border: a box side within this many pixels of the image border is taken to be
         cut by it (the object goes on beyond), and the moved box's side is put on the
         border too; None: no such rule.
    out: (T, 4) the bounding boxes of the moved outlines (``EDGE_SAMPLES`` points per
         edge), clipped to the image; NaN rows for boxes that leave the view (under half
         of the outline in view, or a clipped box under ``min_size`` px) or were not finite.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    out = np.full_like(b, np.nan)
    if not len(b):
        return out
    finite = np.isfinite(b).all(axis=1)
    h = lift_boxes(camera, np.where(finite[:, None], b, 0.0), planes_c1)
    h = h @ np.asarray(T_c2_c1, dtype=np.float64).T
    W, H = float(camera.width), float(camera.height)
    for i in np.nonzero(finite)[0]:
        box = outline_box(camera, h[i], min_size)
        if border is not None and np.isfinite(box).all():
            # a side on the image border is the border, not the object's edge: the
            # object goes on beyond it, so the moved box still reaches the border
            bx1, by1, bx2, by2 = b[i]
            box[0] = 0.0 if bx1 <= border else box[0]
            box[1] = 0.0 if by1 <= border else box[1]
            box[2] = W if bx2 >= W - border else box[2]
            box[3] = H if by2 >= H - border else box[3]
        out[i] = box
    return out


def box_plane(camera, box, T_world_cam, height: float = CONTAINER_HEIGHT_M,
              cam_height: float | None = CAMERA_HEIGHT_PRIOR_M, margin: float = 2.0):
    """The vertical plane a container's box lies on, from the box's height.

    The rays through the middle of the box's top and bottom edges, turned into the world
    frame (z up), have elevations e_top, e_bot; an object of known ``height`` standing at
    horizontal distance d spans d (tan e_top - tan e_bot) = height, whatever the camera's
    height.  A box cut by the image border at the top (bottom) instead uses the camera's
    height above the container's base, d = cam_height / -tan e_bot (d = (height -
    cam_height) / tan e_top).  The plane is vertical, facing the camera along the box
    centre's horizontal direction, at distance d.

    in:  camera; box ``x1, y1, x2, y2`` px; T_world_cam (4, 4) camera -> world (z up).
    out: (plane, cam_height_measured): plane (4,) ``n, c`` with ``n . X = c`` in the world
         frame, or None when the box says nothing (both ends cut, or degenerate rays);
         the camera's height above the container's base measured by an uncut box, or None.
    """
    x1, y1, x2, y2 = (float(v) for v in box[:4])
    uc = 0.5 * (x1 + x2)
    rays = camera.unproject(np.array([[uc, y1], [uc, y2], [uc, 0.5 * (y1 + y2)]]))
    if not np.isfinite(rays).all():
        return None, None
    R, c_w = T_world_cam[:3, :3], T_world_cam[:3, 3]
    rw = rays @ R.T
    horiz = np.hypot(rw[:, 0], rw[:, 1])
    if (horiz < 1e-6).any():
        return None, None
    tan_top, tan_bot = rw[0, 2] / horiz[0], rw[1, 2] / horiz[1]
    top_ok, bot_ok = y1 > margin, y2 < camera.height - margin
    dist = measured = None
    if top_ok and bot_ok and tan_top - tan_bot > 1e-6:
        dist = height / (tan_top - tan_bot)
        measured = -dist * tan_bot
    elif bot_ok and not top_ok and cam_height and tan_bot < -1e-6:
        dist = cam_height / -tan_bot
    elif top_ok and not bot_ok and cam_height and height > cam_height and tan_top > 1e-6:
        dist = (height - cam_height) / tan_top
    if dist is None or not np.isfinite(dist) or dist <= 0:
        return None, None
    n = np.array([rw[2, 0] / horiz[2], rw[2, 1] / horiz[2], 0.0])
    return np.append(n, n @ c_w + dist), measured


LOST_FRAMES = None
"""Frames a lost ego track (deleted, or carried out of view) can still be revived; None:
for the rest of the survey.  Containers do not move, so a track's outline in the world
stays where it was however long ago it was seen."""
OUTLINE_HISTORY = 4
"""Matched boxes whose outlines (in the world) a track keeps for reviving it."""


class EgoSortTracker(SortTracker):
    """SORT whose predictions are moved by the camera's own motion before matching.

    ``update(detections, T_world_cam, dt)`` takes the camera's pose in this frame.  From
    the second frame on, each track's box is moved (``warp_boxes``) by the camera motion
    ``T_c2_c1`` since the previous frame, its outline placed on the track's plane
    (``box_plane``: from the container height 2.59 m, refreshed from every matched
    detection, fixed in the world while unmatched), or at infinity (rotation only) while
    a track has no plane or ``use_depth`` is False.  More departures from SORT, each an
    attribute (the defaults were chosen on the simulated thesis surveys with noisy-truth
    detections, see ``docs/tracking.md``):

    * ``residual_velocity = False``: the filter's rates are held at zero, so between
      frames a box moves only as the camera motion says (containers are static; a
      constant image velocity is what the camera motion breaks).  True keeps SORT's
      constant-velocity model on top of the camera motion.
    * ``border = 3.0``: a box side on the image border stays on it when moved
      (``warp_boxes``); None: off.
    * ``report_confirmed = True``: a track with ``min_hits`` matches is reported whenever
      matched, not only on a new streak of ``min_hits`` after each miss (SORT's rule).
    * ``confirmed_first = True``: confirmed tracks are matched before tentative ones
      (``match``), as DeepSORT's matching cascade does.
    * ``lost_frames = None``: a confirmed track that is deleted (``max_age`` misses) or
      carried out of the image keeps the outlines of its last ``OUTLINE_HISTORY`` matched
      boxes, in the world frame; for this many frames (None: the rest of the survey;
      0: off), detections that no live track
      takes are first matched (IoU >= iou_min, Hungarian) to those outlines projected
      into the current image, and a match revives the track with its ID instead of
      starting a new one: a container that leaves the view in a turn, or hides behind a
      car for longer than ``max_age`` frames, comes back as itself.  0: off.

    The rest is ``SortTracker``: the same filter, gating, assignment, birth and deletion.
    """

    def __init__(self, camera, iou_min: float = 0.3, min_hits: int = 3, max_age: int = 3,
                 ids: IdAllocator | None = None, use_depth: bool = True,
                 container_height: float = CONTAINER_HEIGHT_M,
                 cam_height: float = CAMERA_HEIGHT_PRIOR_M, lost_frames: int | None = LOST_FRAMES):
        super().__init__(iou_min=iou_min, min_hits=min_hits, max_age=max_age, ids=ids)
        self.camera = camera
        self.use_depth = bool(use_depth)
        self.container_height = float(container_height)
        self.residual_velocity = False
        self.border: float | None = 3.0
        self.report_confirmed = True
        self.confirmed_first = True
        self.lost_frames = None if lost_frames is None else int(lost_frames)
        self.lost: list[list] = []
        """Tracks that can be revived: ``[track, frames since lost]``."""
        self._outlines: dict[int, list[np.ndarray]] = {}  # id -> (P, 4) homogeneous world points
        self._cam_heights = [float(cam_height)]  # the prior counts as one measurement
        self._T_prev: np.ndarray | None = None
        self._T_now: np.ndarray | None = None

    @classmethod
    def from_config(cls, cfg: TrackConfig, ids: IdAllocator | None = None, camera=None,
                    **kw) -> "EgoSortTracker":
        if camera is None:
            raise ValueError("EgoSortTracker.from_config needs the camera")
        return cls(camera, iou_min=cfg.iou_min, min_hits=cfg.min_hits, max_age=cfg.max_age,
                   ids=ids, **kw)

    @property
    def cam_height(self) -> float:
        """The camera's height above the containers' base, as the boxes measured it."""
        return float(np.median(self._cam_heights[-50:]))

    def _planes(self, tracks, T_world_cam) -> np.ndarray | None:
        """The tracks' planes (T, 4) in the coordinates of camera pose ``T_world_cam``
        (NaN rows: none); None when depth is off."""
        if not self.use_depth:
            return None
        planes = np.full((len(tracks), 4), np.nan)
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        for i, track in enumerate(tracks):
            if track.plane_world is not None:
                n_w, c = track.plane_world[:3], track.plane_world[3]
                planes[i] = [*(R.T @ n_w), c - n_w @ t]  # n . X_w = c, X_w = R X + t
        return planes

    def motion_transform(self, T_c2_c1) -> BoxTransform:
        """The ``box_transform`` for this frame: moves the predicted boxes of
        ``self.tracks`` (in that order) by the camera motion ``T_c2_c1``."""
        def transform(boxes):
            planes = self._planes(self.tracks, self._T_prev)
            return warp_boxes(self.camera, boxes, T_c2_c1, planes, border=self.border)
        return transform

    def predict(self, box_transform: BoxTransform | None = None, dt: float = 1.0) -> np.ndarray:
        if not self.residual_velocity:
            for track in self.tracks:
                track.kf.x[4:, 0] = 0.0
        return super().predict(box_transform, dt)

    def match(self, det_boxes: np.ndarray, predicted: np.ndarray):
        """Confirmed tracks (``min_hits`` matches) are matched first, tentative ones to the
        detections left over (with ``confirmed_first``; else as SORT).  A container the
        detector cuts in two for a frame starts a tentative track on the second piece;
        matched together, that newborn can take the next frame's whole box from the
        track it belongs to, which then dies."""
        if not self.confirmed_first:
            return super().match(det_boxes, predicted)
        confirmed = np.array([t.hits >= self.min_hits for t in self.tracks], dtype=bool)
        first = np.nonzero(confirmed)[0]
        second = np.nonzero(~confirmed)[0]
        m1, rest, _ = self.associate(det_boxes, predicted[first])
        m2, rest2, _ = self.associate(det_boxes[rest], predicted[second])
        matches = np.concatenate([np.c_[m1[:, 0], first[m1[:, 1]]],
                                  np.c_[rest[m2[:, 0]], second[m2[:, 1]]]]).astype(int).reshape(-1, 2)
        return matches, rest[rest2]

    def birth(self, dets: np.ndarray) -> None:
        """Revives lost tracks whose projected outlines the detections match, then starts
        tracks for the rest (``SortTracker.birth``)."""
        if self.lost and len(dets) and self._T_now is not None:
            T_cam_world = invert_T(self._T_now)
            boxes = np.array([outline_box(self.camera, np.concatenate(self._outlines[t.id]) @ T_cam_world.T)
                              for t, _ in self.lost]).reshape(-1, 4)
            ok = np.isfinite(boxes).all(axis=1)
            if ok.any():
                idx = np.nonzero(ok)[0]
                pairs, rest, _ = self.associate(dets[:, :4], boxes[idx])
                revived = set()
                for d, k in pairs:
                    track = self.lost[idx[k]][0]
                    track.move_to(boxes[idx[k]])
                    track.kf.x[4:, 0] = 0.0
                    track.update(dets[d, :4], dets[d, 4])
                    self.tracks.append(track)
                    revived.add(track.id)
                self.lost = [e for e in self.lost if e[0].id not in revived]
                dets = dets[rest]
        super().birth(dets)

    def update(self, detections, T_world_cam=None, dt: float = 1.0) -> np.ndarray:
        """One frame: detections as ``SortTracker.update``; T_world_cam (4, 4) the camera's
        pose (camera -> world, z up) in this frame, None when unknown (no ego motion, no
        revival this frame); dt the time since the previous frame in nominal frame
        intervals."""
        transform = None
        self._T_now = None if T_world_cam is None else np.asarray(T_world_cam, dtype=np.float64)
        if self._T_now is not None and self._T_prev is not None:
            transform = self.motion_transform(invert_T(self._T_now) @ self._T_prev)
        before = {t.id: t for t in self.tracks}
        # the lost pool ages before this frame's revivals
        self.lost = [[t, k + 1] for t, k in self.lost if self.lost_frames is None or k + 1 <= self.lost_frames]
        out = super().update(detections, box_transform=transform, dt=dt)
        alive = {t.id for t in self.tracks}
        for tid, track in before.items():
            if tid not in alive:
                if self.lost_frames != 0 and track.hits >= self.min_hits and tid in self._outlines:
                    self.lost.append([track, 0])
                else:
                    self._outlines.pop(tid, None)
        if self._T_now is not None:
            T = self._T_now
            seen = [t for t in self.tracks if t.time_since_update == 0]  # matched or born
            for track in seen:
                plane, measured = box_plane(self.camera, track.last_box, T,
                                            self.container_height, self.cam_height)
                if plane is not None:
                    track.plane_world = plane
                if measured is not None and 0.0 < measured < self.container_height:
                    self._cam_heights.append(measured)
            if self.lost_frames != 0 and seen:
                boxes = np.array([t.last_box for t in seen])
                h = lift_boxes(self.camera, boxes, self._planes(seen, T)) @ T.T
                for track, pts in zip(seen, h):
                    hist = self._outlines.setdefault(track.id, [])
                    hist.append(pts)
                    del hist[:-OUTLINE_HISTORY]
        dropped = {t.id for t, _ in self.lost} | {t.id for t in self.tracks}
        for tid in [k for k in self._outlines if k not in dropped]:
            del self._outlines[tid]
        self._T_prev = self._T_now
        return out
