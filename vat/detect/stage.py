"""The detect stage: the detector over every survey image -> ``WORKSPACE/detections/cN.json``,
or over a folder of plain images -> one COCO results file.

Each camera's file is a COCO results list, one entry per detection::

    {"image_id": image_id(frame, cam), "frame": 12, "camera": "c3",
     "file_name": "images/c3/000012.jpg",          # relative to survey/
     "bbox": [x, y, w, h],                          # RAW FISHEYE pixels (tracker and truth use these)
     "bbox_undistorted": [x, y, w, h],              # only when the detector ran on undistorted images
     "score": 0.93, "category_id": 1}
"""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from ..config import DetectConfig, UndistortConfig
from ..errors import VatError
from ..images import as_bgr, list_images, read_image as read_image_file
from ..io import write_json
from ..survey import CAMERA_NAMES, image_id, load_survey, read_image
from ..undistort import undistorter
from ..workspace import workspace as _workspace
from ..parallel import Workers, chunks, task_survey, task_threads, worker_cache
from .detector import Detector, model_path

IMAGES_PER_TASK = 20
"""Images per detect task: enough to make a task's overhead (about 10 ms) small against
its work (about 25 ms per image), few enough that the workers share the last tasks."""

IMAGE_MODES = ("fisheye", "undistorted")
DEFAULT_IMAGE_MODE = "fisheye"
"""Measured on the simulated thesis surveys (docs/detection.md): the raw fisheye image
scores higher than the undistorted one (balance 0 cuts the border, where many containers
are seen), so the detector runs on the raw image unless asked otherwise."""


def _xywh(b) -> list[float]:
    return [round(float(b[0]), 2), round(float(b[1]), 2), round(float(b[2] - b[0]), 2), round(float(b[3] - b[1]), 2)]


def _detector(cfg: DetectConfig, threads: int) -> Detector:
    return worker_cache(("detector", str(model_path(cfg)), repr(cfg), threads), lambda: Detector(cfg, threads=threads))


def detect_chunk(workspace: str, cfg: DetectConfig, mode: str, undistort_cfg, keys: list):
    """One task: the detector over the images ``keys`` [(frame index, camera), ...] of the
    survey; returns ([(frame, camera, [COCO rows])], model seconds)."""
    survey = task_survey(workspace)
    frames = {f.index: f for f in survey.frames}
    det = _detector(cfg, task_threads())
    out, t_model = [], 0.0
    for fi, cam in keys:
        frame = frames[fi]
        img = read_image(survey, frame, cam)
        und = undistorter(survey.cameras[cam].camera, undistort_cfg) if mode == "undistorted" else None
        t = time.perf_counter()
        boxes, scores = det(und.image(img) if und else img, survey.image_path(frame, cam))
        t_model += time.perf_counter() - t
        fish = und.boxes_to_fisheye(boxes) if und is not None else boxes
        rows = []
        for k in range(len(scores)):
            if not np.all(np.isfinite(fish[k])):
                continue
            r = {"image_id": image_id(fi, cam), "frame": fi, "camera": cam, "file_name": frame.images[cam],
                 "bbox": _xywh(fish[k])}
            if und is not None:
                r["bbox_undistorted"] = _xywh(boxes[k])
            r.update(score=round(float(scores[k]), 5), category_id=1)
            rows.append(r)
        out.append((fi, cam, rows))
    return out, t_model


def detect_workspace(workspace, cfg: DetectConfig | None = None, log=print, image: str | None = None,
                     undistort_cfg: UndistortConfig | None = None, workers: Workers | None = None) -> dict:
    """Run the detector over every survey image; writes ``WORKSPACE/detections/cN.json``.

    ``image``: ``"fisheye"`` (default, see DEFAULT_IMAGE_MODE) runs the model on the raw
    image; ``"undistorted"`` on the pinhole image of :mod:`vat.undistort` (``undistort_cfg``),
    and maps the boxes back to fisheye pixels (``bbox``), keeping ``bbox_undistorted``.
    ``workers``: where the image chunks run (:mod:`vat.parallel`; default: here, in order).
    Returns ``{"images", "detections", "seconds", "ms_per_image", "image": mode}``."""
    cfg = cfg or DetectConfig()
    mode = image or getattr(cfg, "image", "") or DEFAULT_IMAGE_MODE
    if mode not in IMAGE_MODES:
        raise VatError("detect.image", f"{mode!r} is not one of {', '.join(IMAGE_MODES)}")
    workspace = Path(workspace)
    survey = load_survey(workspace)
    workers = workers or Workers.here(log)
    det = Detector(cfg)  # a bad model fails here, before any task is sent
    results = {cam: [] for cam in survey.cameras}
    keys = [(frame.index, cam) for frame in survey.frames for cam in sorted(frame.images)]
    total = len(keys)
    log(f"detect: {total} images, model {det.path.name} ({det.size[1]}x{det.size[0]}), on {mode} images, "
        f"score >= {cfg.score_threshold}, NMS IoU {cfg.nms_iou}, {workers.n} worker(s)")
    del det
    t0 = time.time()
    tasks = [(str(workspace), cfg, mode, undistort_cfg, c) for c in chunks(keys, max(1, -(-total // IMAGES_PER_TASK)))]
    t_model = 0.0
    n_det = 0
    for part, t in workers.map(detect_chunk, tasks, "detect", sizes=[len(t[4]) for t in tasks], unit="images"):
        t_model += t
        for _, cam, rows in part:
            results[cam].extend(rows)
            n_det += len(rows)
    done = total
    ws = _workspace(workspace)
    out_dir = ws.detections
    for cam in CAMERA_NAMES:
        if cam in results:
            write_json(ws.detections_file(cam), results[cam], indent=None)
    dt = time.time() - t0
    log(f"detect: wrote {out_dir}/ ({n_det} detections in {done} images, {dt:.1f} s, "
        f"model {1000 * t_model / max(done, 1):.0f} ms per image)")
    return {"images": done, "detections": n_det, "seconds": dt, "ms_per_image": 1000 * t_model / max(done, 1),
            "image": mode}


def detect_images(images_dir, out_path, cfg: DetectConfig | None = None, log=print, names=None) -> dict:
    """Detect containers in a folder of plain images (``names``: only these file names);
    writes a COCO results list to ``out_path``: per detection ``image_id`` (1-based index in
    sorted file order), ``file_name`` (relative to ``images_dir``), ``bbox`` [x, y, w, h]
    in image pixels, ``score``, ``category_id`` 1."""
    cfg = cfg or DetectConfig()
    images_dir = Path(images_dir)
    files = list_images(images_dir)
    if names is not None:
        wanted = set(names)
        files = [p for p in files if p.name in wanted]
        if not files:
            raise VatError(images_dir, "none of the images asked for is in this folder")
    det = Detector(cfg)
    out = []
    t0 = time.time()
    for i, p in enumerate(files):
        boxes, scores = det(as_bgr(read_image_file(p, cv2.IMREAD_UNCHANGED), p), p)
        for b, s in zip(boxes, scores):
            out.append({"image_id": i + 1, "file_name": p.name, "bbox": _xywh(b), "score": round(float(s), 5),
                        "category_id": 1})
        if i + 1 == len(files) or (i + 1) % max(1, len(files) // 10) == 0:
            log(f"detect: {i + 1}/{len(files)} images, {len(out)} detections, {time.time() - t0:.0f} s")
    write_json(out_path, out, indent=None)
    log(f"detect: wrote {out_path} ({len(out)} detections in {len(files)} images)")
    return {"images": len(files), "detections": len(out), "seconds": time.time() - t0}
