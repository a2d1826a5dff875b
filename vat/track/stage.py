"""The tracking stage: per camera, SORT or the ego-motion tracker over every survey frame,
``detections/cN.json`` -> ``tracks/cN.txt`` (see the package docstring)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import TrackConfig
from ..errors import VatError
from ..mot import write_mot
from .ego import EgoSortTracker
from ..workspace import Workspace
from .sort import IdAllocator, SortTracker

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

    from ..survey import CAMERA_NAMES, image_id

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


def track_camera(workspace: str, cam: str, dets: dict, cfg: TrackConfig, time_scaled: bool, ego_depth: bool):
    """One task: one camera's tracks, IDs from 1; returns (MOT rows, IDs handed out, seconds)."""
    import time

    from ..parallel import task_survey
    survey = task_survey(workspace)
    t = time.perf_counter()
    ids = IdAllocator()
    rows = _track_camera(survey, cam, dets, cfg, ids, time_scaled, ego_depth)
    return rows, ids.next_id() - 1, time.perf_counter() - t


def track_workspace(workspace, cfg: TrackConfig | None = None, log=print, detections_dir=None,
                    tracks_dir=None, time_scaled: bool = True, ego_depth: bool = True, workers=None) -> dict:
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
    ``workers``: where the cameras run, one task each (:mod:`vat.parallel`; default here).
    """
    import json
    import time

    from ..io import atomic_dir
    from ..parallel import Workers
    from ..survey import load_survey

    cfg = cfg if cfg is not None else TrackConfig()
    if cfg.tracker not in TRACKERS:
        raise VatError("track.tracker", f"unknown tracker {cfg.tracker!r} (known: {', '.join(TRACKERS)})")
    workspace = Path(workspace)
    survey = load_survey(workspace, check_images=False)
    det_dir = Path(detections_dir) if detections_dir else Workspace(workspace).detections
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
    out_dir = Path(tracks_dir) if tracks_dir else Workspace(workspace).tracks
    summary = {"tracker": cfg.tracker, "iou_min": cfg.iou_min, "min_hits": cfg.min_hits,
               "max_age": cfg.max_age, "time_scaled": bool(time_scaled),
               "ego_depth": bool(ego_depth) if cfg.tracker == "ego" else None,
               "frames": len(survey.frames), "cameras": {}}
    t0 = time.perf_counter()
    results = {}
    workers = workers or Workers.here(log)
    cams = list(survey.cameras)
    tasks = [(str(workspace), cam, dets[cam], cfg, time_scaled, ego_depth) for cam in cams]
    first = 1  # IDs unique across the cameras: each camera's block follows the one before
    for cam, (rows, n_ids, secs) in zip(cams, workers.map(track_camera, tasks, "track", unit="cameras", final=False)):
        if len(rows):
            rows[:, 1] += first - 1
        first += n_ids
        results[cam] = rows
        summary["cameras"][cam] = {
            "detections": int(sum(len(v) for v in dets[cam].values())),
            "tracks": int(len(np.unique(rows[:, 1]))), "rows": int(len(rows)),
            "seconds": round(secs, 4)}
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
