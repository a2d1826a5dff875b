"""The detector: an ONNX model on onnxruntime (CPU), its pre- and post-processing.

Pre- and post-processing (the YOLOv8 convention, so exported YOLO models run unchanged):
the image is letterboxed to the model's square input (``DetectConfig.input_size``, 640, for
models whose input size is not fixed), grey 114 padding, RGB scaled to 0..1, NCHW float32;
detections below ``score_threshold`` (0.30) are dropped, the rest go through non-maximum
suppression at ``nms_iou`` (0.5), and the boxes are scaled back to the image.  With
``DetectConfig.tiles`` the model also runs on overlapping tiles of the image (small
containers in a photo of stacks), all passes' boxes suppressed together.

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
from pathlib import Path

import cv2
import numpy as np

from ..config import DetectConfig
from ..errors import VatError
from ..images import as_bgr
from .decoders import check_outputs, decoder_for

SHIPPED_MODEL = Path(__file__).resolve().parent.parent / "models" / "container_detector_448.onnx"
PAD_VALUE = 114
MAX_CANDIDATES = 3000  # boxes above the score threshold that go into NMS, best first
MAX_DETECTIONS = 300  # per image, after NMS (YOLO's max_det)
TILE_OVERLAP = 0.25  # share of a tile that its neighbour also covers (DetectConfig.tiles)
TILE_EDGE_PX = 1.0  # a tile's box this close to an inner edge is cut by it
MAX_TILE_GRID = 8  # beyond 8 x 8 a 1920 px image's tiles are under 310 px, smaller than the models' inputs


def model_path(cfg: DetectConfig) -> Path:
    return Path(cfg.model).expanduser() if cfg.model else SHIPPED_MODEL


class Detector:
    """One onnxruntime session, reused for every image."""

    def __init__(self, cfg: DetectConfig | None = None, threads: int = 0):
        """``threads``: onnxruntime's intra-op threads (0: its default, every core; a Dask
        worker, one of one per core, uses 1)."""
        import onnxruntime as ort
        self.cfg = cfg = cfg or DetectConfig()
        if not 0.0 <= cfg.score_threshold <= 1.0:
            raise VatError("detect.score_threshold", f"must lie in [0, 1], got {cfg.score_threshold}")
        if not 0.0 < cfg.nms_iou <= 1.0:
            raise VatError("detect.nms_iou", f"must lie in (0, 1], got {cfg.nms_iou}")
        tiles = cfg.tiles
        if not isinstance(tiles, (list, tuple)) or not all(
                isinstance(n, int) and not isinstance(n, bool) and 2 <= n <= MAX_TILE_GRID for n in tiles):
            raise VatError("detect.tiles", f"must be a list of grid sizes from 2 to {MAX_TILE_GRID} "
                                           f"(e.g. [2, 3]; [] for the whole image only), got {tiles!r}")
        path = self.path = model_path(cfg)
        if not path.is_file():
            raise VatError(path, "detector model not found (detect.model: an ONNX file; empty = the shipped model)")
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        if threads > 0:
            opts.intra_op_num_threads = threads
            opts.inter_op_num_threads = 1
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
        self.meta = dict(self.session.get_modelmeta().custom_metadata_map or {})
        self.layout, self._decode = decoder_for(self.meta, path)
        check_outputs(self.layout, self.session.get_outputs(), path)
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

    def decode(self, out) -> tuple[np.ndarray, np.ndarray]:
        """The model's raw outputs (a list, or the first output alone) -> (boxes xyxy in input
        pixels, container scores), by the decoder of the model's layout."""
        return self._decode(out if isinstance(out, (list, tuple)) else [out], self)

    def _candidates(self, img: np.ndarray):
        """One model run over a BGR image: (boxes xyxy in input pixels, scores, scale, (left,
        top)), at most ``MAX_CANDIDATES`` boxes, best first."""
        blob, r, (left, top) = self.letterbox(img)
        try:
            out = self.session.run(None, {self.input_name: blob})
        except Exception as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise VatError(self.path, f"the model failed on a {blob.shape} input ({first[:200]})") from None
        boxes, scores = _best_candidates(*self.decode(out))
        return boxes, scores, r, (left, top)

    def _tiled_candidates(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every pass's candidates (``DetectConfig.tiles``) in image pixels: the whole image's,
        then each tile's, less the boxes a tile's inner edge cuts."""
        h, w = img.shape[:2]
        boxes, scores, r, pad = self._candidates(img)
        parts = [(_unletterbox(boxes, r, pad), scores)]
        for x0, y0, x1, y1 in tile_windows(w, h, self.cfg.tiles):
            b, s, r, pad = self._candidates(img[y0:y1, x0:x1])
            b = _unletterbox(b, r, pad)
            b[:, [0, 2]] = b[:, [0, 2]].clip(0, x1 - x0)
            b[:, [1, 3]] = b[:, [1, 3]].clip(0, y1 - y0)
            cut = np.zeros(len(s), bool)
            if x0 > 0:
                cut |= b[:, 0] <= TILE_EDGE_PX
            if y0 > 0:
                cut |= b[:, 1] <= TILE_EDGE_PX
            if x1 < w:
                cut |= b[:, 2] >= x1 - x0 - TILE_EDGE_PX
            if y1 < h:
                cut |= b[:, 3] >= y1 - y0 - TILE_EDGE_PX
            parts.append((b[~cut] + np.array([x0, y0, x0, y0], np.float32), s[~cut]))
        return np.concatenate([b for b, _ in parts]), np.concatenate([s for _, s in parts])

    def __call__(self, img: np.ndarray, where="image") -> tuple[np.ndarray, np.ndarray]:
        """Detect containers in a BGR image: (boxes (N, 4) x0 y0 x1 y1 in image pixels, scores (N,)),
        best first."""
        img = as_bgr(img, where)
        if self.cfg.tiles:  # as for one pass: the best of all passes go into NMS
            boxes, scores = _best_candidates(*self._tiled_candidates(img))
            keep = nms(boxes, scores, self.cfg.nms_iou)[:MAX_DETECTIONS]
            boxes, scores = boxes[keep], scores[keep]
        else:  # boxes suppressed in the model's input pixels, then scaled to the image
            boxes, scores, r, pad = self._candidates(img)
            keep = nms(boxes, scores, self.cfg.nms_iou)[:MAX_DETECTIONS]
            boxes, scores = _unletterbox(boxes[keep], r, pad), scores[keep]
        h, w = img.shape[:2]
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, w)
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, h)
        ok = (boxes[:, 2] - boxes[:, 0] >= 1) & (boxes[:, 3] - boxes[:, 1] >= 1)
        return boxes[ok], scores[ok]


def _best_candidates(boxes: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At most ``MAX_CANDIDATES`` boxes, the best first where there were more (as YOLO's
    max_nms: only the best candidates go into NMS)."""
    if len(scores) > MAX_CANDIDATES:
        best = np.argsort(-scores, kind="stable")[:MAX_CANDIDATES]
        boxes, scores = boxes[best], scores[best]
    return boxes, scores


def _unletterbox(boxes: np.ndarray, r: float, pad) -> np.ndarray:
    """Boxes (xyxy) in a letterbox's pixels -> in the image it was made from (scale ``r``,
    ``pad`` = (left, top) grey bands: ``Detector.letterbox``)."""
    left, top = pad
    return (boxes - np.array([left, top, left, top], np.float32)) / r


def tile_windows(width: int, height: int, grids) -> list[tuple[int, int, int, int]]:
    """The tiles (x0, y0, x1, y1) of ``DetectConfig.tiles``: for each n in ``grids`` an n x n
    grid over the image whose neighbouring tiles overlap by ``TILE_OVERLAP`` of a tile, so a
    container under a quarter of a tile across that one tile's edge cuts lies whole in the
    next; the grids in the order given, rows then columns."""
    out = []
    for n in grids:
        tw, th = width / (n - (n - 1) * TILE_OVERLAP), height / (n - (n - 1) * TILE_OVERLAP)
        for i in range(n):
            for j in range(n):
                x0, y0 = int(round(j * tw * (1 - TILE_OVERLAP))), int(round(i * th * (1 - TILE_OVERLAP)))
                x1 = width if j == n - 1 else min(width, int(round(x0 + tw)))
                y1 = height if i == n - 1 else min(height, int(round(y0 + th)))
                if x1 - x0 >= 2 and y1 - y0 >= 2:  # an image a few pixels wide has no tiles to speak of
                    out.append((x0, y0, x1, y1))
    return out


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Indices kept by greedy non-maximum suppression (OpenCV's), best score first."""
    if len(scores) == 0:
        return np.zeros(0, int)
    xywh = np.concatenate([boxes[:, :2], boxes[:, 2:] - boxes[:, :2]], axis=1).astype(np.float64)
    keep = cv2.dnn.NMSBoxes(xywh.tolist(), np.asarray(scores, np.float64).tolist(), 0.0, float(iou))
    return np.asarray(keep, int).reshape(-1)
