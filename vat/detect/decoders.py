"""Output decoders: one function per detector output layout, chosen by the model's
metadata (``vat_layout``; a model without it is read as the YOLOv8 layout, what
``yolo export format=onnx`` writes).  A new kind of model is one new decoder here::

    @decoder("mylayout")
    def decode_mylayout(outputs, detector) -> (boxes xyxy in input pixels, container scores)

``outputs`` is the session's list of output arrays; ``detector`` gives the model's path
(for errors), its configuration (``score_threshold``) and ``container_class(n)``."""
from __future__ import annotations

import numpy as np

from ..errors import VatError

DECODERS: dict = {}
DEFAULT_LAYOUT = "yolo"


def decoder(name: str):
    """Register a decoder for the layout ``name``."""
    def add(fn):
        DECODERS[name] = fn
        return fn
    return add


def decoder_for(meta: dict, path) -> tuple[str, object]:
    layout = meta.get("vat_layout") or DEFAULT_LAYOUT
    if layout not in DECODERS:
        raise VatError(path, f"output layout {layout!r} (model metadata vat_layout) is not one vat decodes "
                             f"(known: {', '.join(sorted(DECODERS))})")
    return layout, DECODERS[layout]


def check_outputs(layout: str, outputs, path) -> None:
    """Refuse a model whose declared outputs cannot be the layout (at load time)."""
    if layout == "yolo" and (not outputs or len(outputs[0].shape) != 3):
        raise VatError(path, f"expected a first output of rank 3 (1, 4 + classes, N) (the YOLOv8 layout), got "
                             f"{[(o.name, o.shape) for o in outputs]}")


@decoder("yolo")
def decode_yolo(outputs, detector) -> tuple[np.ndarray, np.ndarray]:
    """YOLOv8 / YOLO11: first output (1, 4 + nc, N) (or transposed (1, N, 4 + nc)), rows
    cx, cy, w, h in input pixels and nc class scores, no objectness column."""
    out = np.asarray(outputs[0])
    path = detector.path
    if out.ndim != 3 or out.shape[0] != 1:
        raise VatError(path, f"output has shape {tuple(out.shape)}, expected (1, 4 + classes, N)")
    a, b = out.shape[1], out.shape[2]
    # YOLOv8 exports (1, 4 + nc, N); some tools transpose it: the short axis is the channel one.
    rows = out[0] if a <= b else out[0].T
    if rows.shape[0] < 5:
        raise VatError(path, f"output has shape {tuple(out.shape)}: fewer than 4 box + 1 class rows")
    nc = rows.shape[0] - 4
    cls = detector.container_class(nc)
    scores = rows[4 + cls].astype(np.float32)
    keep = np.nonzero(scores >= detector.cfg.score_threshold)[0]
    cx, cy, w, h = (rows[i, keep].astype(np.float32) for i in range(4))
    boxes = np.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=1)
    if not np.all(np.isfinite(boxes)):
        ok = np.all(np.isfinite(boxes), axis=1)
        boxes, keep = boxes[ok], keep[ok]
    return boxes.reshape(-1, 4), scores[keep]
