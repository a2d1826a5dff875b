"""Tracking stage: SORT (Bewley et al., "Simple Online and Realtime Tracking", 2016).

Per camera, every frame's detector boxes are associated with the existing tracks: each
track is a constant-velocity Kalman filter on ``[u, v, s, r, du, dv, ds]`` (box centre in
pixels, area in square pixels, aspect ratio w/h, and the rates of u, v, s per frame), its
predicted box is matched to a detection by the Hungarian method on IoU, pairs below
``iou_min`` are refused, unmatched detections start tracks, and tracks unmatched for more
than ``max_age`` frames are deleted.  A track is reported in a frame only when it was
matched in that frame and has a streak of ``min_hits`` matches (or during the first
``min_hits`` frames of the sequence).  This follows the reference implementation
(github.com/abewley/sort) step for step, so its published MOT15 numbers reproduce; see
``tests/test_track.py``.

Two deliberate differences from the reference:

* Track IDs come from an ``IdAllocator`` that the caller can share between the trackers
  of all cameras of a survey, so IDs are unique across cameras.  The reference keeps a
  class-global counter, which silently couples every tracker in the process.
* ``SortTracker.update`` takes an optional ``box_transform`` that moves the predicted
  boxes before matching: the hook for the ego-motion tracker (``TrackConfig.tracker ==
  'ego'``), which knows how the robot moved between two frames.  Without it the tracker
  is exactly SORT.

Boxes are ``x1, y1, x2, y2`` in pixels (top-left and bottom-right corners) unless a name
says ``xywh`` (top-left corner, width, height: the MOTChallenge file layout).

The survey stage (``track_workspace``) runs, per camera, either tracker over every survey
frame, with one ``IdAllocator`` for the survey:

* ``sort`` (``TrackConfig.tracker``): ``SortTracker``, the paper's SORT with the
  thesis' parameters, stepped by the real time between frames (``frame_steps``: a
  failed log point is a step of about 2 frame intervals; for regular frames this is the
  reference exactly, and ``time_scaled=False`` gives one step per frame).
* ``ego`` (the default): ``EgoSortTracker``, which moves every prediction by the image
  motion the known camera motion causes (``warp_boxes``: fisheye unproject, rigid
  motion with the track's distance from the container height, project), keeps the box
  still otherwise, and revives tracks lost in a turn or behind an occluder.

``import_tracks`` puts external tracks (MOTChallenge files, CVAT "MOT 1.1" exports) in
place of tracking.  See ``docs/tracking.md``.
"""
from __future__ import annotations

import threading
from pathlib import Path
from typing import Callable

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from .config import TrackConfig
from .errors import VatError
from .geometry import invert_T
from .mot import read_mot, write_mot

BoxTransform = Callable[[np.ndarray], np.ndarray]
"""Maps the predicted boxes (T, 4) ``x1, y1, x2, y2`` px of this frame to moved boxes (T, 4)."""

PRESETS = {
    "sort": TrackConfig(tracker="sort", iou_min=0.3, min_hits=3, max_age=1),
}
"""Named parameter sets: ``sort`` is the paper's (max_age 1, min_hits 3, IoU 0.3)."""


class IdAllocator:
    """Hands out track IDs 1, 2, 3, ... (MOTChallenge IDs are positive).

    Give the same allocator to the trackers of all cameras of a survey and no two tracks
    anywhere in it share an ID.  Thread-safe, so per-camera trackers may run in parallel.
    """

    def __init__(self, first: int = 1):
        self._next = int(first)
        self._lock = threading.Lock()

    def next_id(self) -> int:
        """The next unused ID."""
        with self._lock:
            track_id = self._next
            self._next += 1
            return track_id

    __call__ = next_id

    @property
    def peek(self) -> int:
        """The ID the next call will hand out (nothing is consumed)."""
        return self._next


def xywh_to_xyxy(boxes) -> np.ndarray:
    """(N, 4) ``x, y, w, h`` -> (N, 4) ``x1, y1, x2, y2``, pixels."""
    b = np.array(boxes, dtype=np.float64).reshape(-1, 4)
    b[:, 2:] += b[:, :2]
    return b


def xyxy_to_xywh(boxes) -> np.ndarray:
    """(N, 4) ``x1, y1, x2, y2`` -> (N, 4) ``x, y, w, h``, pixels."""
    b = np.array(boxes, dtype=np.float64).reshape(-1, 4)
    b[:, 2:] -= b[:, :2]
    return b


def iou_matrix(boxes_a, boxes_b) -> np.ndarray:
    """Intersection over union of every box in ``a`` (N, 4) with every box in ``b`` (M, 4),
    both ``x1, y1, x2, y2``; returns (N, M) in [0, 1]."""
    a = np.asarray(boxes_a, dtype=np.float64).reshape(-1, 1, 4)
    b = np.asarray(boxes_b, dtype=np.float64).reshape(1, -1, 4)
    iw = np.maximum(0.0, np.minimum(a[..., 2], b[..., 2]) - np.maximum(a[..., 0], b[..., 0]))
    ih = np.maximum(0.0, np.minimum(a[..., 3], b[..., 3]) - np.maximum(a[..., 1], b[..., 1]))
    inter = iw * ih
    area_a = (a[..., 2] - a[..., 0]) * (a[..., 3] - a[..., 1])
    area_b = (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    return inter / (area_a + area_b - inter)


def _box_to_z(box) -> np.ndarray:
    """``x1, y1, x2, y2`` -> measurement ``[u, v, s, r]`` (4, 1): centre, area, w/h."""
    w = box[2] - box[0]
    h = box[3] - box[1]
    return np.array([[box[0] + w / 2.0], [box[1] + h / 2.0], [w * h], [w / h]])


def _x_to_box(x) -> np.ndarray:
    """State ``[u, v, s, r, ...]`` -> ``x1, y1, x2, y2`` (4,); NaN when s * r < 0."""
    u, v, s, r = (float(x[i, 0]) for i in range(4))
    with np.errstate(invalid="ignore"):
        w = np.sqrt(s * r)
        h = s / w
    return np.array([u - w / 2.0, v - h / 2.0, u + w / 2.0, v + h / 2.0])


class KalmanBoxTrack:
    """One track: a Kalman filter on ``[u, v, s, r, du, dv, ds]`` with SORT's settings.

    Time is counted in frames (the filter's step is one frame, whatever the time between
    frames).  ``hits`` counts matched detections after the first, ``hit_streak`` the
    matches in a row, ``time_since_update`` the frames since the last match (0 right
    after one), ``age`` the predictions made.
    """

    def __init__(self, box, track_id: int, score: float = 1.0):
        kf = KalmanFilter(dim_x=7, dim_z=4)
        kf.F = np.array([[1, 0, 0, 0, 1, 0, 0],
                         [0, 1, 0, 0, 0, 1, 0],
                         [0, 0, 1, 0, 0, 0, 1],
                         [0, 0, 0, 1, 0, 0, 0],
                         [0, 0, 0, 0, 1, 0, 0],
                         [0, 0, 0, 0, 0, 1, 0],
                         [0, 0, 0, 0, 0, 0, 1]], dtype=np.float64)
        kf.H = np.eye(4, 7)
        # SORT's published noise settings, applied in its order (they compound).
        kf.R[2:, 2:] *= 10.0           # area and aspect are noisier measurements
        kf.P[4:, 4:] *= 1000.0         # the velocities are unobserved at birth
        kf.P *= 10.0
        kf.Q[-1, -1] *= 0.01           # the area rate changes slowly
        kf.Q[4:, 4:] *= 0.01
        kf.x[:4] = _box_to_z(box)
        self.kf = kf
        self.id = int(track_id)
        self.score = float(score)
        self.time_since_update = 0
        self.hits = 0
        self.hit_streak = 0
        self.age = 0
        self.last_box = np.asarray(box, dtype=np.float64)[:4].copy()
        """The last detection matched (or the birth detection), ``x1, y1, x2, y2``."""
        self.plane_world: tuple[np.ndarray, float] | None = None
        """Ego tracker only: the vertical plane ``(n, c)`` (``n . X = c`` in the world
        frame) the track's object is assumed to lie on, or None when unknown."""

    def predict(self, dt: float = 1.0) -> np.ndarray:
        """Advances the filter by ``dt`` frame intervals (1: one frame, SORT's step);
        returns the predicted box ``x1, y1, x2, y2``.

        With ``dt != 1`` the constant-velocity transition uses ``dt`` in place of 1 (the
        thesis' eq. 2.49 writes it with Delta t) and the process noise is scaled by ``dt``
        (a random walk of the rates grows with time); ``dt == 1`` is the reference exactly.
        """
        # Guard from the reference: an area shrinking through zero would give NaN boxes.
        if self.kf.x[6, 0] * dt + self.kf.x[2, 0] <= 0:
            self.kf.x[6, 0] = 0.0
        if dt == 1.0:
            self.kf.predict()
        else:
            F = self.kf.F.copy()
            F[0, 4] = F[1, 5] = F[2, 6] = dt
            self.kf.predict(F=F, Q=self.kf.Q * dt)
        self.age += 1
        if self.time_since_update > 0:
            self.hit_streak = 0
        self.time_since_update += 1
        return _x_to_box(self.kf.x)

    def update(self, box, score: float = 1.0) -> None:
        """Corrects the filter with a matched detection ``x1, y1, x2, y2`` (pixels)."""
        self.time_since_update = 0
        self.hits += 1
        self.hit_streak += 1
        self.score = float(score)
        self.last_box = np.asarray(box, dtype=np.float64)[:4].copy()
        self.kf.update(_box_to_z(box))

    def move_to(self, box) -> None:
        """Replaces the position part ``[u, v, s, r]`` of the state by ``box`` (pixels),
        keeping the rates and the covariance: how an ego-motion model shifts a prediction."""
        self.kf.x[:4] = _box_to_z(box)

    @property
    def box(self) -> np.ndarray:
        """The current estimate ``x1, y1, x2, y2`` (after update: the filtered box)."""
        return _x_to_box(self.kf.x)


class SortTracker:
    """SORT on one camera's frames.  Call ``update`` once per frame, in order, also for
    frames without detections (they age the tracks).

    iou_min: a detection matches a track only with IoU >= this (paper and thesis: 0.3).
    min_hits: matches in a row before a track is reported (3).
    max_age: frames a track survives without a match (paper 1, thesis 3).
    ids: ID source; share one between the cameras of a survey.  A new one by default.
    """

    def __init__(self, iou_min: float = 0.3, min_hits: int = 3, max_age: int = 1,
                 ids: IdAllocator | None = None):
        self.iou_min = float(iou_min)
        self.min_hits = int(min_hits)
        self.max_age = int(max_age)
        self.ids = ids if ids is not None else IdAllocator()
        self.tracks: list[KalmanBoxTrack] = []
        self.frame_count = 0
        self.report_confirmed = False
        """False (SORT): a track is reported only on a streak of ``min_hits`` matches, so
        after every miss it is silent again for ``min_hits - 1`` frames.  True: once it has
        had ``min_hits`` matches it is reported whenever it is matched."""

    @classmethod
    def from_config(cls, cfg: TrackConfig, ids: IdAllocator | None = None) -> "SortTracker":
        """A tracker with ``cfg``'s iou_min, min_hits and max_age."""
        return cls(iou_min=cfg.iou_min, min_hits=cfg.min_hits, max_age=cfg.max_age, ids=ids)

    def predict(self, box_transform: BoxTransform | None = None, dt: float = 1.0) -> np.ndarray:
        """First half of a frame: advances every track (by ``dt`` frame intervals, see
        ``KalmanBoxTrack.predict``; 1 is SORT) and returns the predicted boxes
        (T, 4) ``x1, y1, x2, y2``, in ``self.tracks`` order.  ``update`` calls it; a
        subclass (the ego-motion tracker) may override it or pass ``box_transform``.

        box_transform, if given, maps those boxes to where the tracks should be looked for
        (e.g. shifted by the camera's own motion since the last frame); the tracks' states
        are moved there (``KalmanBoxTrack.move_to``) before matching, so the filter's
        update starts from the moved prior.  Tracks whose box is not finite are dropped
        (the reference does the same), and so are tracks the transform sends to a
        non-finite or empty box (its way to say "out of view").
        """
        self.frame_count += 1
        predicted = np.array([t.predict(dt) for t in self.tracks]).reshape(-1, 4)
        ok = np.isfinite(predicted).all(axis=1)
        if box_transform is not None and len(predicted):
            moved = np.asarray(box_transform(predicted.copy()), dtype=np.float64)
            if moved.shape != predicted.shape:
                raise ValueError(f"box_transform returned shape {moved.shape}, expected {predicted.shape}")
            ok = np.isfinite(moved).all(axis=1) & (moved[:, 2] > moved[:, 0]) & (moved[:, 3] > moved[:, 1])
            for track, box, keep in zip(self.tracks, moved, ok):
                if keep:
                    track.move_to(box)
            predicted = moved
        if not ok.all():
            self.tracks = [t for t, keep in zip(self.tracks, ok) if keep]
            predicted = predicted[ok]
        return predicted

    def associate(self, det_boxes: np.ndarray, track_boxes: np.ndarray):
        """Matches detections (D, 4) to predicted track boxes (T, 4), both ``x1, y1, x2, y2``.

        Returns (matches (K, 2) of [detection index, track index], unmatched detection
        indices, unmatched track indices).  Hungarian assignment maximising the total IoU,
        then pairs under ``iou_min`` are undone.  When every detection and every track has
        at most one candidate above the gate, those pairs are taken directly, as the
        reference does (the Hungarian method could otherwise trade a gated pair for two
        sub-gate ones that are then refused).
        """
        nd, nt = len(det_boxes), len(track_boxes)
        if nd == 0 or nt == 0:
            return np.empty((0, 2), dtype=int), np.arange(nd), np.arange(nt)
        iou = iou_matrix(det_boxes, track_boxes)
        above = iou > self.iou_min
        if above.sum(axis=1).max() == 1 and above.sum(axis=0).max() == 1:
            pairs = np.argwhere(above)
        else:
            rows, cols = linear_sum_assignment(-iou)
            pairs = np.stack([rows, cols], axis=1)
        pairs = pairs[iou[pairs[:, 0], pairs[:, 1]] >= self.iou_min]
        unmatched_d = np.setdiff1d(np.arange(nd), pairs[:, 0])
        unmatched_t = np.setdiff1d(np.arange(nt), pairs[:, 1])
        return pairs.astype(int), unmatched_d, unmatched_t

    def match(self, det_boxes: np.ndarray, predicted: np.ndarray):
        """This frame's (matches [detection, track], unmatched detections): SORT matches
        all tracks at once (``associate``)."""
        matches, unmatched_d, _ = self.associate(det_boxes, predicted)
        return matches, unmatched_d

    def birth(self, dets: np.ndarray) -> None:
        """Starts a track for each unmatched detection (D, 5) ``x1, y1, x2, y2, score``."""
        for d in dets:
            self.tracks.append(KalmanBoxTrack(d[:4], self.ids.next_id(), d[4]))

    def update(self, detections, box_transform: BoxTransform | None = None,
               dt: float = 1.0) -> np.ndarray:
        """Runs one frame.

        in:  detections (D, 4) ``x1, y1, x2, y2`` px or (D, 5) with the detector score
             last; D may be 0.  Boxes without area are ignored (they cannot match and
             would give the filter an infinite aspect ratio).
             box_transform: see ``predict``; None is plain SORT.
             dt: time since the previous frame in nominal frame intervals (1: SORT).
        out: (M, 6) ``x1, y1, x2, y2, track_id, score`` for the tracks reported in this
             frame, by ascending ID: the filtered box, and the score of the detection it
             matched (1.0 when detections carry no score).
        """
        dets = np.asarray(detections, dtype=np.float64)
        if dets.size == 0:
            dets = dets.reshape(0, 5)
        if dets.ndim != 2 or dets.shape[1] not in (4, 5):
            raise ValueError(f"detections must have shape (D, 4) or (D, 5), got {dets.shape}")
        if dets.shape[1] == 4:
            dets = np.hstack([dets, np.ones((len(dets), 1))])
        dets = dets[(dets[:, 2] > dets[:, 0]) & (dets[:, 3] > dets[:, 1])]

        predicted = self.predict(box_transform, dt)
        matches, unmatched_dets = self.match(dets[:, :4], predicted)
        for d, t in matches:
            self.tracks[t].update(dets[d, :4], dets[d, 4])
        self.birth(dets[unmatched_dets])

        out = []
        for track in self.tracks:
            if track.time_since_update < 1 and (track.hit_streak >= self.min_hits
                                                or self.frame_count <= self.min_hits
                                                or (self.report_confirmed
                                                    and track.hits >= self.min_hits)):
                out.append([*track.box, track.id, track.score])
        self.tracks = [t for t in self.tracks if t.time_since_update <= self.max_age]
        out.sort(key=lambda row: row[4])
        return np.array(out, dtype=np.float64).reshape(-1, 6)


def resolve_preset(preset: str | TrackConfig | None) -> TrackConfig:
    """``"sort"`` -> the paper's parameters; a TrackConfig -> itself; None -> the thesis
    defaults (``TrackConfig()``: IoU 0.3, min_hits 3, max_age 3)."""
    if preset is None:
        return TrackConfig()
    if isinstance(preset, TrackConfig):
        return preset
    if isinstance(preset, str) and preset in PRESETS:
        return PRESETS[preset]
    raise VatError("--preset", f"unknown tracking preset {preset!r} (known: {', '.join(PRESETS)})")


def track_mot(dets: np.ndarray, preset: str | TrackConfig | None = None,
              ids: IdAllocator | None = None, min_score: float | None = None) -> np.ndarray:
    """Runs SORT over detections in MOT layout (``read_mot``'s array).

    in:  dets (N, 6..10) ``frame, id, x, y, w, h[, score, ...]`` (frames from 1, pixels;
         the id column is ignored, a missing score is 1); preset as ``resolve_preset``; ids shared across cameras;
         min_score: drop detections scoring below it (None keeps all, as SORT's
         reference does on MOT15).
    out: MOT rows (M, 10) ``frame, id, x, y, w, h, score, -1, -1, -1``, by frame then ID.
    Every frame from 1 to the last frame with a detection is stepped, empty ones included.
    A detection file carries no robot motion, so this is plain SORT with the preset's
    iou_min / min_hits / max_age whatever ``cfg.tracker`` says.
    """
    cfg = resolve_preset(preset)
    tracker = SortTracker.from_config(cfg, ids=ids)
    dets = np.asarray(dets, dtype=np.float64)
    if dets.size == 0:
        dets = dets.reshape(0, 10)
    if dets.ndim != 2 or dets.shape[1] < 6:
        raise ValueError(f"track_mot: dets must have shape (N, 6..10), got {dets.shape}")
    if dets.shape[1] == 6:  # no score column
        dets = np.hstack([dets, np.ones((len(dets), 1))])
    if min_score is not None:
        dets = dets[dets[:, 6] >= min_score]
    frames = dets[:, 0].astype(int)
    order = np.argsort(frames, kind="stable")
    dets, frames = dets[order], frames[order]
    last = int(frames.max()) if len(frames) else 0
    starts = np.searchsorted(frames, np.arange(1, last + 2))
    rows = []
    for frame in range(1, last + 1):
        chunk = dets[starts[frame - 1]:starts[frame]]
        boxes = np.hstack([xywh_to_xyxy(chunk[:, 2:6]), chunk[:, 6:7]])
        for x1, y1, x2, y2, track_id, score in tracker.update(boxes):
            rows.append([frame, track_id, x1, y1, x2 - x1, y2 - y1, score, -1, -1, -1])
    return np.array(rows, dtype=np.float64).reshape(-1, 10)


def track_mot_file(det_path, out_path, preset: str | TrackConfig | None = None,
                   ids: IdAllocator | None = None, min_score: float | None = None) -> np.ndarray:
    """Tracks a MOTChallenge detection file and writes MOTChallenge results.

    in:  det_path: ``det.txt`` (``frame, -1, x, y, w, h, score, ...``, frames from 1);
         out_path: results file, written atomically; preset: ``"sort"`` (paper: max_age 1,
         min_hits 3, IoU 0.3), a TrackConfig, or None for the thesis defaults;
         ids, min_score: as ``track_mot``.
    out: the rows written, (M, 10) ``frame, id, x, y, w, h, score, -1, -1, -1``.
    """
    cfg = resolve_preset(preset)  # before reading: a bad preset is reported first
    dets = read_mot(det_path)
    rows = track_mot(dets, cfg, ids=ids, min_score=min_score)
    write_mot(Path(out_path), rows)
    return rows


# ------------------------------------------------------------------ ego-motion prediction
#
# The containers are static, so almost all of their motion in the image is the camera's
# own motion, which the survey knows (robot pose per frame, rig calibration).  A point
# seen at pixel uv in camera pose 1 lies on the ray r = unproject(uv); at depth lam it is
# X1 = lam r, and in camera pose 2 it is seen at project(R_21 X1 + t_21).  For lam -> inf
# (or a pure rotation) this is project(R_21 r): the fisheye counterpart of the infinite
# homography K R K^-1.  A box is moved by moving points on its outline and taking their
# bounding box, clipped to the image.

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


# ------------------------------------------------------------------ workspaces

TRACKERS = ("ego", "sort")
MAX_DT = 4.0
"""Longest step (in nominal frame intervals) the filter extrapolates over in one go."""


def frame_steps(timestamps) -> np.ndarray:
    """Time since the previous frame in nominal frame intervals (the first frame: 1).

    The nominal interval is the median interval of the survey, so a failed log point
    (one frame missing) gives a step of about 2; steps are clipped to (0, ``MAX_DT``].
    """
    t = np.asarray(timestamps, dtype=np.float64)
    if len(t) < 2:
        return np.ones(len(t))
    d = np.diff(t)
    nominal = float(np.median(d[d > 0])) if (d > 0).any() else 1.0
    return np.concatenate([[1.0], np.clip(d / nominal, 1e-3, MAX_DT)])


def load_detections(path, survey, cam: str) -> dict[int, np.ndarray]:
    """One camera's detections (the detect stage's COCO results list).

    in:  path to ``cN.json``: a list of ``{"image_id", "frame", "camera", "bbox": [x, y,
         w, h] (raw fisheye pixels), "score", ...}``; ``frame`` is the survey frame index
         (when absent it is recovered from ``image_id``); ``camera``, when present, must be
         ``cam``.  survey: the loaded survey (frames are checked against it).
    out: survey frame index -> (D, 5) ``x1, y1, x2, y2, score``.
    """
    import json

    from .survey import CAMERA_NAMES, image_id

    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise VatError(path, "detections file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise VatError(path, f"cannot read detections ({e})") from None
    if isinstance(doc, dict) and "annotations" in doc:
        doc = doc["annotations"]
    if not isinstance(doc, list):
        raise VatError(path, "expected a list of detections (COCO results format)")
    known = {f.index for f in survey.frames}
    by_frame: dict[int, list] = {}
    for i, d in enumerate(doc):
        where = f"{path}: detection {i}"
        if not isinstance(d, dict):
            raise VatError(where, "must be a mapping")
        if d.get("camera", cam) != cam:
            raise VatError(where, f"field 'camera' is {d.get('camera')!r}, this file is camera {cam}")
        frame = d.get("frame")
        if frame is None:
            iid = d.get("image_id")
            if not isinstance(iid, int) or iid < 1:
                raise VatError(where, "needs field 'frame' or a positive integer 'image_id'")
            frame, k = divmod(iid - 1, len(CAMERA_NAMES))
            if CAMERA_NAMES[k] != cam:
                raise VatError(where, f"image_id {iid} belongs to camera {CAMERA_NAMES[k]}, not {cam}")
        if not isinstance(frame, int) or frame not in known:
            raise VatError(where, f"field 'frame': {frame!r} is not a frame of the survey")
        if "image_id" in d and d["image_id"] != image_id(frame, cam):
            raise VatError(where, f"image_id {d['image_id']!r} is not frame {frame} of camera {cam} "
                           f"({image_id(frame, cam)})")
        bbox = d.get("bbox")
        try:
            x, y, w, h = (float(v) for v in bbox)
            score = float(d.get("score", 1.0))
        except (TypeError, ValueError):
            raise VatError(where, f"field 'bbox' must be [x, y, w, h] numbers, got {bbox!r}") from None
        if not all(np.isfinite([x, y, w, h, score])) or w < 0 or h < 0:
            raise VatError(where, f"bbox {bbox!r} / score must be finite with w, h >= 0")
        by_frame.setdefault(frame, []).append([x, y, x + w, y + h, score])
    return {f: np.array(rows, dtype=np.float64) for f, rows in by_frame.items()}


def _track_camera(survey, cam: str, dets: dict[int, np.ndarray], cfg: TrackConfig,
                  ids: IdAllocator, time_scaled: bool, ego_depth: bool = True) -> np.ndarray:
    """Tracks one camera over every survey frame; MOT rows (frame = index + 1)."""
    frames = sorted(survey.frames, key=lambda f: f.index)
    steps = frame_steps([f.timestamp for f in frames]) if time_scaled else np.ones(len(frames))
    rig = survey.cameras[cam]
    if cfg.tracker == "ego":
        tracker = EgoSortTracker.from_config(cfg, ids=ids, camera=rig.camera, use_depth=ego_depth)
    else:
        tracker = SortTracker.from_config(cfg, ids=ids)
    empty = np.empty((0, 5))
    rows = []
    for frame, dt in zip(frames, steps):
        d = dets.get(frame.index, empty)
        if cfg.tracker == "ego":
            out = tracker.update(d, frame.T_vision_body @ rig.T_body_camera, dt=float(dt))
        else:
            out = tracker.update(d, dt=float(dt))
        for x1, y1, x2, y2, track_id, score in out:
            rows.append([frame.index + 1, track_id, x1, y1, x2 - x1, y2 - y1, score, -1, -1, -1])
    return np.array(rows, dtype=np.float64).reshape(-1, 10)


def track_workspace(workspace, cfg: TrackConfig | None = None, log=print, detections_dir=None,
                    tracks_dir=None, time_scaled: bool = True, ego_depth: bool = True) -> dict:
    """The tracking stage: per camera, SORT (``cfg.tracker == 'sort'``) or the ego-motion
    tracker (``'ego'``) on the workspace's detections.

    in:  workspace with ``survey/`` and ``detections/cN.json`` (see ``load_detections``);
         cfg: TrackConfig (None: the thesis defaults, tracker ego); detections_dir:
         where the cN.json are (default WORKSPACE/detections); tracks_dir: where to write
         (default WORKSPACE/tracks, replaced as a whole, atomically); time_scaled: step
         the filters by the real time between frames (``frame_steps``), else one step
         per frame as SORT's reference does; ego_depth: the ego tracker places each
         track on a plane at its estimated distance (False: rotation only).
    out: ``WORKSPACE/tracks/cN.txt`` for every camera of the rig, MOTChallenge rows
         ``frame, id, x, y, w, h, score, -1, -1, -1`` (frame = survey frame index + 1,
         raw fisheye pixels, IDs unique across all cameras: one IdAllocator), and
         ``tracks/tracking.json`` (settings, counts, time).  Returns that summary.
    Every survey frame is stepped, also those where the camera has no image or no
    detection: the tracks age, and the ego tracker still follows the camera's motion.
    """
    import json
    import time

    from .io import atomic_dir
    from .survey import load_survey

    cfg = cfg if cfg is not None else TrackConfig()
    if cfg.tracker not in TRACKERS:
        raise VatError("track.tracker", f"unknown tracker {cfg.tracker!r} (known: {', '.join(TRACKERS)})")
    workspace = Path(workspace)
    survey = load_survey(workspace, check_images=False)
    det_dir = Path(detections_dir) if detections_dir else workspace / "detections"
    if not det_dir.is_dir():
        raise VatError(det_dir, "no detections folder (run `vat detect` first)")
    dets = {}
    for cam in survey.cameras:
        path = det_dir / f"{cam}.json"
        if path.is_file():
            dets[cam] = load_detections(path, survey, cam)
        elif any(cam in f.images for f in survey.frames):
            raise VatError(path, f"no detections for camera {cam}, which has images (run `vat detect`)")
        else:
            dets[cam] = {}
    ids = IdAllocator()
    out_dir = Path(tracks_dir) if tracks_dir else workspace / "tracks"
    summary = {"tracker": cfg.tracker, "iou_min": cfg.iou_min, "min_hits": cfg.min_hits,
               "max_age": cfg.max_age, "time_scaled": bool(time_scaled),
               "ego_depth": bool(ego_depth) if cfg.tracker == "ego" else None,
               "frames": len(survey.frames), "cameras": {}}
    t0 = time.perf_counter()
    results = {}
    for cam in survey.cameras:
        tc = time.perf_counter()
        results[cam] = _track_camera(survey, cam, dets[cam], cfg, ids, time_scaled, ego_depth)
        rows = results[cam]
        summary["cameras"][cam] = {
            "detections": int(sum(len(v) for v in dets[cam].values())),
            "tracks": int(len(np.unique(rows[:, 1]))), "rows": int(len(rows)),
            "seconds": round(time.perf_counter() - tc, 4)}
    seconds = time.perf_counter() - t0
    summary["seconds"] = round(seconds, 4)
    summary["ms_per_frame"] = round(1000 * seconds / max(len(survey.frames), 1), 3)
    with atomic_dir(out_dir) as tmp:
        for cam, rows in results.items():
            write_mot(tmp / f"{cam}.txt", rows)
        (tmp / "tracking.json").write_text(json.dumps(summary, indent=1) + "\n")
    n_tracks = sum(c["tracks"] for c in summary["cameras"].values())
    log(f"track: {cfg.tracker}: {n_tracks} tracks in {len(results)} cameras over "
        f"{len(survey.frames)} frames ({summary['ms_per_frame']:.1f} ms per frame) -> {out_dir}")
    return summary


def _find_source(src: Path, cam: str, fmt: str) -> Path | None:
    """The file (or CVAT export) for camera ``cam`` in an import folder, or None."""
    cands = [src / f"{cam}.txt", src / cam / "gt" / "gt.txt", src / cam / f"{cam}.txt"]
    if fmt == "cvat":
        cands = [src / f"{cam}.zip", src / cam, *cands]
    for c in cands:
        if c.is_file() or (fmt == "cvat" and c.is_dir() and c.name == cam
                           and ((c / "gt" / "gt.txt").is_file() or (c / "gt.txt").is_file())):
            return c
    return None


def import_tracks(workspace, src, fmt: str = "mot", label: str | None = None, log=print,
                  tracks_dir=None) -> dict:
    """Uses external tracks in place of tracking (the thesis did so with its ground-truth
    tracks): copies them per camera into ``WORKSPACE/tracks/``.

    in:  src: a folder with one source per camera: ``cN.txt`` (or ``cN/gt/gt.txt``);
         for ``fmt="cvat"`` also CVAT "MOT 1.1" exports ``cN.zip`` or a folder ``cN/``
         (see ``vat.mot.read_cvat_mot``).  Frames count from 1 (frame = survey frame index
         + 1), boxes in raw fisheye pixels.  label: CVAT only, keep that label's boxes.
         A CVAT box flagged "ignored" (conf 0) is left out.
    out: ``tracks/cN.txt`` per camera found, rows ``frame, id, x, y, w, h, score, -1, -1,
         -1``; the IDs are renumbered 1, 2, ... across all cameras (camera by camera, in
         order of first appearance), because per-camera files reuse IDs (ground truth
         numbers containers); ``tracks/import.json`` maps camera and source ID to the new
         ID.  Returns that mapping with counts.
    """
    import json

    from .io import atomic_dir
    from .mot import read_cvat_mot
    from .survey import CAMERA_NAMES, load_survey

    if fmt not in ("mot", "cvat"):
        raise VatError("--format", f"unknown track format {fmt!r} (use mot or cvat)")
    workspace, src = Path(workspace), Path(src)
    if not src.exists():
        raise VatError(src, "tracks to import not found")
    cams = list(CAMERA_NAMES)
    n_frames = None
    if (workspace / "survey").is_dir():
        survey = load_survey(workspace, check_images=False)
        cams = list(survey.cameras)
        n_frames = {f.index + 1 for f in survey.frames}
    found = {cam: _find_source(src, cam, fmt) for cam in cams}
    found = {c: p for c, p in found.items() if p is not None}
    if not found:
        raise VatError(src, f"no per-camera tracks found (expected {cams[0]}.txt .. {cams[-1]}.txt"
                       + (" or CVAT exports cN.zip" if fmt == "cvat" else "") + ")")
    ids = IdAllocator()
    out_rows, mapping = {}, {"source": str(src), "format": fmt, "cameras": {}}
    for cam, path in found.items():
        if fmt == "cvat":
            rows, _ = read_cvat_mot(path, label=label)
            rows = rows[rows[:, 6] != 0]
            score = np.ones(len(rows))
        else:
            rows = read_mot(path)
            score = np.where(rows[:, 6] == -1, 1.0, rows[:, 6])
        if n_frames is not None:
            bad = ~np.isin(rows[:, 0].astype(int), list(n_frames))
            if bad.any():
                raise VatError(path, f"frame {int(rows[bad][0, 0])} is not a survey frame "
                               f"(frames count from 1: survey frame index + 1)")
        order = np.lexsort((rows[:, 1], rows[:, 0]))
        rows, score = rows[order], score[order]
        new_id = {}
        for tid in rows[:, 1].astype(int):
            if tid not in new_id:
                new_id[tid] = ids.next_id()
        out = np.zeros((len(rows), 10))
        out[:, 0] = rows[:, 0]
        out[:, 1] = [new_id[int(t)] for t in rows[:, 1]]
        out[:, 2:6] = rows[:, 2:6]
        out[:, 6] = score
        out[:, 7:] = -1
        out_rows[cam] = out
        mapping["cameras"][cam] = {"file": str(path), "rows": int(len(out)),
                                   "ids": {str(k): v for k, v in new_id.items()}}
    missing = [c for c in cams if c not in out_rows]
    if missing:
        log(f"track: no tracks for {', '.join(missing)} in {src}: written empty")
    for cam in missing:
        out_rows[cam] = np.empty((0, 10))
    out_dir = Path(tracks_dir) if tracks_dir else workspace / "tracks"
    with atomic_dir(out_dir) as tmp:
        for cam, rows in out_rows.items():
            write_mot(tmp / f"{cam}.txt", rows)
        (tmp / "import.json").write_text(json.dumps(mapping, indent=1) + "\n")
    log(f"track: imported {sum(len(r) for r in out_rows.values())} boxes of "
        f"{ids.peek - 1} tracks in {len(found)} cameras from {src} -> {out_dir}")
    return mapping
