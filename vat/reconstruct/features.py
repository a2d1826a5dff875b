"""Step 1, features: OpenCV SIFT (RootSIFT descriptors) on the crops of every image's
enlarged track boxes, not on the whole image; overlapping boxes share one crop.  Each
keypoint belongs to every track whose enlarged box holds it (``ImageData.members``)."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import VatError
from ..survey import Survey


@dataclass
class ImageData:
    image_id: int
    frame_index: int
    cam: str
    path: Path
    boxes: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)  # track -> x0,y0,x1,y1
    xy: np.ndarray = None           # (N, 2) keypoints, OpenCV pixel convention (centre of pixel 0 = 0)
    desc: np.ndarray = None         # (N, 128) float32 RootSIFT
    members: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)  # track -> feature indices
    rays: np.ndarray = None         # (N, 3) unit rays in the camera frame
    cfw: np.ndarray = None          # 4x4 cam_from_world
    area: float = 1.0               # image width * height, pixels


def _enlarge(box, margin, w, h):
    x0, y0, x1, y1 = box
    mx, my = margin * (x1 - x0) + 2, margin * (y1 - y0) + 2
    return np.array([max(0.0, x0 - mx), max(0.0, y0 - my), min(w - 1.0, x1 + mx), min(h - 1.0, y1 + my)])


def _merge_rects(rects):
    """Union of overlapping rectangles, repeated until none overlap."""
    rects = [r.copy() for r in rects]
    merged = True
    while merged:
        merged = False
        out = []
        while rects:
            r = rects.pop()
            i = 0
            while i < len(rects):
                q = rects[i]
                if r[0] <= q[2] and q[0] <= r[2] and r[1] <= q[3] and q[1] <= r[3]:
                    r = np.array([min(r[0], q[0]), min(r[1], q[1]), max(r[2], q[2]), max(r[3], q[3])])
                    rects.pop(i)
                    merged = True
                else:
                    i += 1
            out.append(r)
        rects = out
    return rects


def extract_features(images: list[ImageData], survey: Survey, opts: dict, log=print):
    """SIFT on the crops of the enlarged track boxes of every image (RootSIFT descriptors)."""
    import cv2
    sift = cv2.SIFT_create(nfeatures=int(opts["max_features"]))
    t0 = time.perf_counter()
    n_with = [im for im in images if im.boxes]
    for k, im in enumerate(n_with):
        cam = survey.cameras[im.cam].camera
        gray = cv2.imread(str(im.path), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise VatError(im.path, f"cannot be read as an image (frame {im.frame_index}, camera {im.cam})")
        H, W = gray.shape
        big = {key: _enlarge(b, opts["box_margin"], W, H) for key, b in im.boxes.items()}
        xy_all, desc_all = [], []
        for r in _merge_rects(list(big.values())):
            x0, y0 = int(math.floor(r[0])), int(math.floor(r[1]))
            x1, y1 = int(math.ceil(r[2])) + 1, int(math.ceil(r[3])) + 1
            crop = gray[y0:y1, x0:x1]
            if crop.shape[0] < 16 or crop.shape[1] < 16:
                continue
            s = min(1.0, opts["max_crop_side"] / max(crop.shape))
            if s < 1.0:
                crop = cv2.resize(crop, (max(1, round(crop.shape[1] * s)), max(1, round(crop.shape[0] * s))),
                                  interpolation=cv2.INTER_AREA)
            kps, desc = sift.detectAndCompute(crop, None)
            if desc is None or not kps:
                continue
            pts = np.array([kp.pt for kp in kps], dtype=np.float64)
            if s < 1.0:  # pixel centres stay consistent under the resize
                pts = (pts + 0.5) / s - 0.5
            xy_all.append(pts + [x0, y0])
            desc_all.append(desc)
        if xy_all:
            xy = np.concatenate(xy_all)
            desc = np.concatenate(desc_all).astype(np.float32)
            desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)   # RootSIFT
            desc = np.sqrt(desc)
        else:
            xy, desc = np.empty((0, 2)), np.empty((0, 128), np.float32)
        im.xy, im.desc = xy, desc
        for key, b in big.items():
            inside = (xy[:, 0] >= b[0]) & (xy[:, 0] <= b[2]) & (xy[:, 1] >= b[1]) & (xy[:, 1] <= b[3])
            idx = np.nonzero(inside)[0]
            if len(idx):
                im.members[key] = idx
        im.rays = cam.unproject(xy) if len(xy) else np.empty((0, 3))
        if (k + 1) % 25 == 0 or k + 1 == len(n_with):
            dt = time.perf_counter() - t0
            log(f"reconstruct: features {k + 1}/{len(n_with)} images, {dt:.1f} s ({(k + 1) / max(dt, 1e-9):.1f} images/s)")
    for im in images:
        if im.xy is None:
            im.xy, im.desc, im.rays = np.empty((0, 2)), np.empty((0, 128), np.float32), np.empty((0, 3))


def _in_sorted(arr, v):
    j = np.searchsorted(arr, v)
    return j < len(arr) and arr[j] == v
