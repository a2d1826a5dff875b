"""Copy-paste augmentation between the two domains, with exact boxes.

* real container crops (from the photos trained on, never the held-out ones) pasted into
  simulated views: real textures at the ring cameras' scale and in simulated yards;
* simulated containers (cut out along the renderer's owner mask, so only their visible
  pixels) pasted onto real photos: the renderer's containers in real surroundings.

A box that a paste covers by more than 60 % becomes an ignore region (neither positive
nor negative); the pasted object's own box is a positive."""
from __future__ import annotations

import json

import cv2
import numpy as np


def _cover(boxes, b):
    """Fraction of each box's area covered by box ``b``."""
    if not len(boxes):
        return np.zeros(0)
    ix = np.clip(np.minimum(boxes[:, 2], b[2]) - np.maximum(boxes[:, 0], b[0]), 0, None)
    iy = np.clip(np.minimum(boxes[:, 3], b[3]) - np.maximum(boxes[:, 1], b[1]), 0, None)
    area = np.maximum((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]), 1e-3)
    return ix * iy / area


def _place(img, boxes, ignore, patch, alpha, rng, height_frac):
    """Paste ``patch`` (h, w, 3; ``alpha`` (h, w) 0..1) into ``img`` at a random place, its
    height ``height_frac`` of the image's; returns img, boxes, ignore updated."""
    H, W = img.shape[:2]
    ph, pw = patch.shape[:2]
    s = height_frac * H / ph
    nw, nh = max(2, int(round(pw * s))), max(2, int(round(ph * s)))
    if nw >= W or nh >= H:
        s = min((W - 1) / pw, (H - 1) / ph)
        nw, nh = max(2, int(pw * s)), max(2, int(ph * s))
    patch = cv2.resize(patch, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    alpha = cv2.resize(alpha.astype(np.float32), (nw, nh), interpolation=cv2.INTER_LINEAR)[..., None]
    x0, y0 = int(rng.integers(0, W - nw + 1)), int(rng.integers(0, H - nh + 1))
    roi = img[y0:y0 + nh, x0:x0 + nw].astype(np.float32)
    img = img.copy()
    img[y0:y0 + nh, x0:x0 + nw] = (roi * (1 - alpha) + patch.astype(np.float32) * alpha).astype(np.uint8)
    a = alpha[..., 0] > 0.5
    ys, xs = np.nonzero(a)
    if len(xs) == 0:
        return img, boxes, ignore
    nb = np.array([x0 + xs.min(), y0 + ys.min(), x0 + xs.max() + 1, y0 + ys.max() + 1], np.float32)
    hidden = _cover(boxes, nb) > 0.6
    ignore = np.concatenate([ignore, boxes[hidden]]) if hidden.any() else ignore
    boxes = np.concatenate([boxes[~hidden], nb[None]])
    return img, boxes, ignore


class RealCrops:
    """Container crops from the training photos (boxes at least ``min_px`` a side)."""

    def __init__(self, photos, photo_boxes, min_px: int = 20):
        self.items = []
        for p in photos:
            boxes, _ = photo_boxes(p)
            for b in boxes:
                if b[2] - b[0] >= min_px and b[3] - b[1] >= min_px:
                    self.items.append((p, b))
        self._cache = {}

    def crop(self, rng):
        p, b = self.items[int(rng.integers(len(self.items)))]
        if p not in self._cache:
            if len(self._cache) > 300:
                self._cache.clear()
            self._cache[p] = cv2.imread(str(p))
        img = self._cache[p]
        x0, y0 = int(max(b[0], 0)), int(max(b[1], 0))
        x1, y1 = int(min(np.ceil(b[2]), img.shape[1])), int(min(np.ceil(b[3]), img.shape[0]))
        return img[y0:y1, x0:x1]


def paste_real(img, boxes, ignore, crops: RealCrops, rng, n=(1, 3)):
    """Real container crops into a (simulated) view."""
    for _ in range(int(rng.integers(n[0], n[1] + 1))):
        patch = crops.crop(rng)
        if patch.size == 0:
            continue
        alpha = np.ones(patch.shape[:2], np.float32)
        alpha[:, [0, -1]] = alpha[[0, -1], :] = 0.6  # a soft one-pixel edge
        img, boxes, ignore = _place(img, boxes, ignore, patch, alpha, rng, float(rng.uniform(0.08, 0.55)))
    return img, boxes, ignore


def sim_cutout(sim_json, rng, min_px: int = 24):
    """(patch, alpha) of one labelled container of a simulated view, cut along its owner
    mask (only its visible pixels), or None."""
    meta = json.loads(sim_json.read_text())
    if not meta["keep_owners"]:
        return None
    k = meta["keep_owners"][int(rng.integers(len(meta["keep_owners"])))]
    mask = cv2.imread(str(sim_json.with_suffix(".png")), cv2.IMREAD_GRAYSCALE)
    ys, xs = np.nonzero(mask == k)
    if len(xs) == 0 or xs.max() - xs.min() < min_px or ys.max() - ys.min() < min_px:
        return None
    img = cv2.imread(str(sim_json.with_suffix(".jpg")))
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    alpha = (mask[y0:y1, x0:x1] == k).astype(np.float32)
    return img[y0:y1, x0:x1], alpha


def paste_sim(img, boxes, ignore, sim_jsons, rng, n=(1, 3)):
    """Simulated containers onto a (real) photo (unchanged while no view is rendered)."""
    if not len(sim_jsons):
        return img, boxes, ignore
    for _ in range(int(rng.integers(n[0], n[1] + 1))):
        cut = None
        for _ in range(4):
            cut = sim_cutout(sim_jsons[int(rng.integers(len(sim_jsons)))], rng)
            if cut is not None:
                break
        if cut is None:
            continue
        img, boxes, ignore = _place(img, boxes, ignore, cut[0], cut[1], rng, float(rng.uniform(0.08, 0.5)))
    return img, boxes, ignore
