"""Container detection: ONNX detector on onnxruntime (CPU) -> ``WORKSPACE/detections/cN.json``.

Each camera's file is a COCO results list, one entry per detection::

    {"image_id": image_id(frame, cam), "frame": 12, "camera": "c3",
     "file_name": "images/c3/000012.jpg",          # relative to survey/
     "bbox": [x, y, w, h],                          # RAW FISHEYE pixels (tracker and truth use these)
     "bbox_undistorted": [x, y, w, h],              # only when the detector ran on undistorted images
     "score": 0.93, "category_id": 1}

Pre- and post-processing (the YOLOv8 convention, so exported YOLO models run unchanged):
the image is letterboxed to the model's square input (``DetectConfig.input_size``, 640, for
models whose input size is not fixed), grey 114 padding, RGB scaled to 0..1, NCHW float32;
detections below ``score_threshold`` (0.30) are dropped, the rest go through non-maximum
suppression at ``nms_iou`` (0.5), and the boxes are scaled back to the image.

Models
------
* The shipped model ``vat/models/container_detector_448.onnx`` (stage 7 of its model
  card ``container_detector.md``; trained by ``tools/train_detector.py``); its input is
  fixed at 448x448 (its graph also runs the image at 384 and 320 and averages), so
  ``input_size`` does not apply to it.  The earlier ones ship beside it:
  ``container_detector.onnx`` (320x320, stage 5, the default before) and
  ``container_detector_384.onnx`` (stage 6).
* Your own: ``detect.model: /path/to/model.onnx`` (config) or ``--set detect.model=...``.
  Accepted layout: the YOLOv8 / YOLO11 ONNX export (``yolo export format=onnx``): one
  input (1, 3, H, W), first output (1, 4 + nc, N) (or transposed (1, N, 4 + nc)) with
  rows cx, cy, w, h in input pixels followed by nc class scores (no objectness column;
  YOLOv5-style outputs are not supported).  The container class is, in this order: the
  config value ``detect.container_class`` when it is set (>= 0), the model's metadata
  ``vat_container_class``, the class named "container" in the model's ``names``
  metadata (Ultralytics writes it), or class 0 for a one-class model.  The COCO-trained
  YOLO models have no container class: fine-tune one on containers first.

A missing, unreadable or wrong-shaped model is a :class:`vat.errors.VatError` naming the file.
"""
from __future__ import annotations

import ast
import time
from pathlib import Path

import cv2
import numpy as np

from .config import DetectConfig, UndistortConfig
from .errors import VatError
from .io import write_json
from .survey import CAMERA_NAMES, image_id, load_survey, read_image
from .undistort import undistorter

SHIPPED_MODEL = Path(__file__).resolve().parent / "models" / "container_detector_448.onnx"
DETECTIONS_DIR = "detections"
IMAGE_MODES = ("fisheye", "undistorted")
DEFAULT_IMAGE_MODE = "fisheye"
"""Measured on the simulated thesis surveys (docs/detection.md): the raw fisheye image
scores higher than the undistorted one (balance 0 cuts the border, where many containers
are seen), so the detector runs on the raw image unless asked otherwise."""
PAD_VALUE = 114
MAX_CANDIDATES = 3000  # boxes above the score threshold that go into NMS, best first
MAX_DETECTIONS = 300  # per image, after NMS (YOLO's max_det)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def _model_path(cfg: DetectConfig) -> Path:
    return Path(cfg.model).expanduser() if cfg.model else SHIPPED_MODEL


class Detector:
    """One onnxruntime session, reused for every image."""

    def __init__(self, cfg: DetectConfig | None = None):
        import onnxruntime as ort
        self.cfg = cfg = cfg or DetectConfig()
        if not 0.0 <= cfg.score_threshold <= 1.0:
            raise VatError("detect.score_threshold", f"must lie in [0, 1], got {cfg.score_threshold}")
        if not 0.0 < cfg.nms_iou <= 1.0:
            raise VatError("detect.nms_iou", f"must lie in (0, 1], got {cfg.nms_iou}")
        path = self.path = _model_path(cfg)
        if not path.is_file():
            raise VatError(path, "detector model not found (detect.model: an ONNX file; empty = the shipped model)")
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise VatError(path, f"not a loadable ONNX model ({first[:200]})") from None
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or len(inputs[0].shape) != 4:
            raise VatError(path, f"expected one image input (1, 3, H, W), got "
                                 f"{[(i.name, i.shape) for i in inputs]}")
        shp = inputs[0].shape
        if isinstance(shp[1], int) and shp[1] != 3:
            raise VatError(path, f"input {inputs[0].name} has {shp[1]} channels, expected 3 (RGB)")
        if "float" not in inputs[0].type:
            raise VatError(path, f"input {inputs[0].name} is {inputs[0].type}, expected a float tensor")
        self.input_name = inputs[0].name
        h, w = shp[2], shp[3]
        if isinstance(h, int) and isinstance(w, int):
            self.size = (h, w)  # fixed by the model
        else:
            s = int(cfg.input_size)
            if s < 32 or s % 32:
                raise VatError("detect.input_size", f"must be a multiple of 32 (>= 32), got {s}")
            self.size = (s, s)
        outs = self.session.get_outputs()
        if not outs or len(outs[0].shape) != 3:
            raise VatError(path, f"expected a first output of rank 3 (1, 4 + classes, N) (the YOLOv8 layout), got "
                                 f"{[(o.name, o.shape) for o in outs]}")
        self.meta = dict(self.session.get_modelmeta().custom_metadata_map or {})
        self.names = self._names()
        self._cls: int | None = None

    def _names(self) -> dict:
        raw = self.meta.get("names")
        if not raw:
            return {}
        try:
            names = ast.literal_eval(raw)
            return {int(k): str(v) for k, v in names.items()} if isinstance(names, dict) else {}
        except (ValueError, SyntaxError):
            return {}

    def container_class(self, n_classes: int) -> int:
        """Index (0-based, among the class scores) of the container class."""
        if self._cls is not None:
            return self._cls
        cfg_cls = int(getattr(self.cfg, "container_class", -1))
        if cfg_cls >= 0:
            cls, why = cfg_cls, "detect.container_class"
        elif "vat_container_class" in self.meta:
            cls, why = int(self.meta["vat_container_class"]), "model metadata vat_container_class"
        elif any(v.lower() == "container" for v in self.names.values()):
            cls = next(k for k, v in self.names.items() if v.lower() == "container")
            why = "model metadata names"
        elif n_classes == 1:
            cls, why = 0, "one-class model"
        else:
            raise VatError(self.path, f"the model has {n_classes} classes and none is named 'container': set "
                                      "detect.container_class to the container's class index")
        if not 0 <= cls < n_classes:
            raise VatError(self.path, f"container class {cls} (from {why}) is outside the model's {n_classes} classes")
        self._cls = cls
        return cls

    # -------------------------------------------------------------- one image

    def letterbox(self, img: np.ndarray):
        """(blob (1, 3, H, W) float32, scale, (left, top)) for a BGR uint8 image."""
        H, W = self.size
        h, w = img.shape[:2]
        r = min(H / h, W / w)
        nw, nh = max(1, int(round(w * r))), max(1, int(round(h * r)))
        resized = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if r < 1 else cv2.INTER_LINEAR)
        left, top = int(round((W - nw) / 2 - 0.1)), int(round((H - nh) / 2 - 0.1))
        canvas = cv2.copyMakeBorder(resized, top, H - nh - top, left, W - nw - left, cv2.BORDER_CONSTANT,
                                    value=(PAD_VALUE, PAD_VALUE, PAD_VALUE))
        blob = cv2.dnn.blobFromImage(canvas, 1.0 / 255.0, swapRB=True) if hasattr(cv2, "dnn") else \
            (canvas[:, :, ::-1].transpose(2, 0, 1)[None].astype(np.float32) / 255.0)
        return np.ascontiguousarray(blob, dtype=np.float32), r, (left, top)

    def decode(self, out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's raw output -> (boxes xyxy in input pixels, container scores)."""
        out = np.asarray(out)
        if out.ndim != 3 or out.shape[0] != 1:
            raise VatError(self.path, f"output has shape {tuple(out.shape)}, expected (1, 4 + classes, N)")
        a, b = out.shape[1], out.shape[2]
        # YOLOv8 exports (1, 4 + nc, N); some tools transpose it: the short axis is the channel one.
        rows = out[0] if a <= b else out[0].T
        if rows.shape[0] < 5:
            raise VatError(self.path, f"output has shape {tuple(out.shape)}: fewer than 4 box + 1 class rows")
        nc = rows.shape[0] - 4
        cls = self.container_class(nc)
        scores = rows[4 + cls].astype(np.float32)
        keep = np.nonzero(scores >= self.cfg.score_threshold)[0]
        cx, cy, w, h = (rows[i, keep].astype(np.float32) for i in range(4))
        boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
        if not np.all(np.isfinite(boxes)):
            ok = np.all(np.isfinite(boxes), axis=1)
            boxes, keep = boxes[ok], keep[ok]
        return boxes.reshape(-1, 4), scores[keep]

    def __call__(self, img: np.ndarray, where="image") -> tuple[np.ndarray, np.ndarray]:
        """Detect containers in a BGR image: (boxes (N, 4) x0 y0 x1 y1 in image pixels, scores (N,)),
        best first."""
        img = _as_bgr(img, where)
        blob, r, (left, top) = self.letterbox(img)
        try:
            out = self.session.run(None, {self.input_name: blob})[0]
        except Exception as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise VatError(self.path, f"the model failed on a {blob.shape} input ({first[:200]})") from None
        boxes, scores = self.decode(out)
        if len(scores) > MAX_CANDIDATES:  # as YOLO's max_nms: only the best candidates go into NMS
            top = np.argsort(-scores, kind="stable")[:MAX_CANDIDATES]
            boxes, scores = boxes[top], scores[top]
        keep = nms(boxes, scores, self.cfg.nms_iou)[:MAX_DETECTIONS]
        boxes, scores = boxes[keep], scores[keep]
        boxes = (boxes - np.array([left, top, left, top], np.float32)) / r
        h, w = img.shape[:2]
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
        ok = (boxes[:, 2] - boxes[:, 0] >= 1) & (boxes[:, 3] - boxes[:, 1] >= 1)
        return boxes[ok], scores[ok]


def _as_bgr(img, where) -> np.ndarray:
    if not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or img.size == 0:
        raise VatError(where, "not an image (expected an H x W x 3 array)")
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img / 257).astype(np.uint8)
        else:
            raise VatError(where, f"image pixels are {img.dtype}, expected 8-bit")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.shape[2] == 1:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] != 3:
        raise VatError(where, f"image has {img.shape[2]} channels")
    return img


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression, best score first."""
    order = np.argsort(-scores, kind="stable")
    if len(order) == 0:
        return order
    b = boxes[order]
    area = np.maximum(b[:, 2] - b[:, 0], 0) * np.maximum(b[:, 3] - b[:, 1], 0)
    keep = []
    alive = np.ones(len(b), bool)
    for i in range(len(b)):
        if not alive[i]:
            continue
        keep.append(i)
        xx0 = np.maximum(b[i, 0], b[i + 1:, 0])
        yy0 = np.maximum(b[i, 1], b[i + 1:, 1])
        xx1 = np.minimum(b[i, 2], b[i + 1:, 2])
        yy1 = np.minimum(b[i, 3], b[i + 1:, 3])
        inter = np.maximum(xx1 - xx0, 0) * np.maximum(yy1 - yy0, 0)
        ov = inter / np.maximum(area[i] + area[i + 1:] - inter, 1e-9)
        alive[i + 1:] &= ov <= iou
    return order[np.array(keep, int)]


def _xywh(b) -> list[float]:
    return [round(float(b[0]), 2), round(float(b[1]), 2), round(float(b[2] - b[0]), 2), round(float(b[3] - b[1]), 2)]


def _read(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise VatError(path, "cannot be read as an image")
    return _as_bgr(img, path)


# ------------------------------------------------------------------ workspace


def detect_workspace(workspace, cfg: DetectConfig | None = None, log=print, image: str | None = None,
                     undistort_cfg: UndistortConfig | None = None) -> dict:
    """Run the detector over every survey image; writes ``WORKSPACE/detections/cN.json``.

    ``image``: ``"fisheye"`` (default, see DEFAULT_IMAGE_MODE) runs the model on the raw
    image; ``"undistorted"`` on the pinhole image of :mod:`vat.undistort` (``undistort_cfg``),
    and maps the boxes back to fisheye pixels (``bbox``), keeping ``bbox_undistorted``.
    Returns ``{"images", "detections", "seconds", "ms_per_image", "image": mode}``."""
    cfg = cfg or DetectConfig()
    mode = image or getattr(cfg, "image", "") or DEFAULT_IMAGE_MODE
    if mode not in IMAGE_MODES:
        raise VatError("detect.image", f"{mode!r} is not one of {', '.join(IMAGE_MODES)}")
    workspace = Path(workspace)
    survey = load_survey(workspace)
    det = Detector(cfg)
    results = {cam: [] for cam in survey.cameras}
    total = survey.n_images
    log(f"detect: {total} images, model {det.path.name} ({det.size[1]}x{det.size[0]}), on {mode} images, "
        f"score >= {cfg.score_threshold}, NMS IoU {cfg.nms_iou}")
    t0 = time.time()
    t_model = 0.0
    done = n_det = 0
    for frame in survey.frames:
        for cam, rel in sorted(frame.images.items()):
            img = read_image(survey, frame, cam)
            und = undistorter(survey.cameras[cam].camera, undistort_cfg) if mode == "undistorted" else None
            t = time.perf_counter()
            boxes, scores = det(und.image(img) if und else img, survey.image_path(frame, cam))
            t_model += time.perf_counter() - t
            fish = und.boxes_to_fisheye(boxes) if und is not None else boxes
            for k in range(len(scores)):
                if not np.all(np.isfinite(fish[k])):
                    continue
                r = {"image_id": image_id(frame.index, cam), "frame": frame.index, "camera": cam, "file_name": rel,
                     "bbox": _xywh(fish[k])}
                if und is not None:
                    r["bbox_undistorted"] = _xywh(boxes[k])
                r.update(score=round(float(scores[k]), 5), category_id=1)
                results[cam].append(r)
                n_det += 1
            done += 1
            if done == total or done % max(1, total // 10) == 0:
                el = time.time() - t0
                log(f"detect: {done}/{total} images, {n_det} detections, {el:.0f} s elapsed, "
                    f"about {el / done * (total - done):.0f} s left")
    out_dir = workspace / DETECTIONS_DIR
    for cam in CAMERA_NAMES:
        if cam in results:
            write_json(out_dir / f"{cam}.json", results[cam], indent=None)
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
    if not images_dir.is_dir():
        raise VatError(images_dir, "image folder not found")
    files = sorted(p for p in images_dir.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if names is not None:
        wanted = set(names)
        files = [p for p in files if p.name in wanted]
    if not files:
        raise VatError(images_dir, f"no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    det = Detector(cfg)
    out = []
    t0 = time.time()
    for i, p in enumerate(files):
        boxes, scores = det(_read(p), p)
        for b, s in zip(boxes, scores):
            out.append({"image_id": i + 1, "file_name": p.name, "bbox": _xywh(b), "score": round(float(s), 5),
                        "category_id": 1})
        if i + 1 == len(files) or (i + 1) % max(1, len(files) // 10) == 0:
            log(f"detect: {i + 1}/{len(files)} images, {len(out)} detections, {time.time() - t0:.0f} s")
    write_json(out_path, out, indent=None)
    log(f"detect: wrote {out_path} ({len(out)} detections in {len(files)} images)")
    return {"images": len(files), "detections": len(out), "seconds": time.time() - t0}
