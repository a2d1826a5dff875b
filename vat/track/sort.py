"""SORT (Bewley et al., "Simple Online and Realtime Tracking", 2016).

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
"""
from __future__ import annotations

import threading
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..config import TrackConfig
from ..mot import read_mot, write_mot

BoxTransform = Callable[[np.ndarray], np.ndarray]
"""Maps the predicted boxes (T, 4) ``x1, y1, x2, y2`` px of this frame to moved boxes (T, 4)."""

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
        # imported here, not with the module: filterpy imports scipy.stats (about a
        # second), which the stage's own process, handing the cameras to the workers, never needs
        from filterpy.kalman import KalmanFilter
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
    """A preset's name (a YAML file in ``configs/``: ``"sort"`` is the paper's parameters) ->
    its track section; a TrackConfig -> itself; None -> the thesis defaults
    (``TrackConfig()``: IoU 0.3, min_hits 3, max_age 3)."""
    if preset is None:
        return TrackConfig()
    if isinstance(preset, TrackConfig):
        return preset
    from ..config import load_config
    return load_config(preset).track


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
