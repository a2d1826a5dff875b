"""Training samples for LiteDet: what each batch is drawn from.

Two batch shapes, as for ContainerNet: *frames* (a 16:9 view letterboxed to the input
width, ``frame_canvas``) and *squares* (photos, letterboxed to the square input).

* frames: a simulated view as rendered (raw fisheye, some undistorted: ``td.Samples``), a
  simulated view with real container crops pasted in, or a real photo warped through the
  Spot CAM+ fisheye model (:mod:`.fisheye`);
* squares: a real photo, a real photo with simulated containers pasted on, or (with
  ``tile_share``) one tile of a real photo, cut as ``vat detect``'s ``detect.tiles`` cuts
  it (:func:`photo_tile`).

Real photos are only those :func:`train_detector.training_split` leaves for training (every 5th
by sorted name is held out; :func:`training_photos` is the one place that list is made).
Every sample then gets scale jitter, a random placement on the canvas, a horizontal flip
and strong photometric augmentation (:mod:`.photometric`)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from . import td
from .fisheye import warp_photo
from .paste import RealCrops, paste_real, paste_sim
from .photometric import photometric

FRAME_MIX = {"sim": 0.45, "sim+real": 0.25, "photo-fisheye": 0.30}
SQUARE_MIX = {"photo": 0.65, "photo+sim": 0.35}
TILE_GRIDS = (2, 3)
"""The grids of the tiles a photo is read out on (``detect.tiles: [2, 3]``,
docs/detection.md), which the ``photo-tile`` samples are cut from."""


def training_photos(photos_dir: Path) -> tuple[list[Path], list[str]]:
    """(photos trained on, names held out)."""
    train, held = td.training_split(Path(photos_dir))
    return [Path(photos_dir) / n for n in train], held


def cut_to(boxes, w, h, min_side=0.0):
    """Boxes (xyxy) cut to a w x h window at the origin: (those left with at least 30 % of
    their area and ``min_side`` px a side, clipped; the other cut ones, clipped, as ignore
    regions).  Boxes wholly outside are dropped."""
    b = np.asarray(boxes, np.float32).reshape(-1, 4)
    cl = np.clip(b, 0, np.array([w, h, w, h], np.float32))
    area = np.maximum(b[:, 2] - b[:, 0], 1e-3) * np.maximum(b[:, 3] - b[:, 1], 1e-3)
    carea = np.maximum(cl[:, 2] - cl[:, 0], 0) * np.maximum(cl[:, 3] - cl[:, 1], 0)
    good = (carea >= 0.3 * area) & (cl[:, 2] - cl[:, 0] >= min_side) & (cl[:, 3] - cl[:, 1] >= min_side)
    return cl[good].reshape(-1, 4), cl[~good & (carea > 0)].reshape(-1, 4)


def layout(img, boxes, ignore, base_scale, rng, canvas, jitter=(0.6, 1.5)):
    """Scale jitter around ``base_scale``, random placement on a grey ``canvas`` (w, h),
    horizontal flip.  Boxes cut to under 30 % of their area become ignore regions."""
    s = base_scale * float(np.exp(rng.uniform(np.log(jitter[0]), np.log(jitter[1]))))
    cw, ch = canvas
    h, w = img.shape[:2]
    nw, nh = max(8, int(round(w * s))), max(8, int(round(h * s)))
    img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    k = np.array([nw / w, nh / h, nw / w, nh / h], np.float32)
    boxes, ignore = boxes * k, ignore * k
    ox = int(rng.integers(min(0, nw - cw), max(0, nw - cw) + 1))
    oy = int(rng.integers(min(0, nh - ch), max(0, nh - ch) + 1))
    out = np.full((ch, cw, 3), td.PAD_VALUE, np.uint8)
    x0, y0, x1, y1 = max(ox, 0), max(oy, 0), min(ox + cw, nw), min(oy + ch, nh)
    out[y0 - oy:y1 - oy, x0 - ox:x1 - ox] = img[y0:y1, x0:x1]
    off = np.array([ox, oy, ox, oy], np.float32)
    boxes, ignore = boxes - off, ignore - off
    boxes, cut = cut_to(boxes, cw, ch, min_side=2)
    ignore = np.concatenate([np.clip(ignore, 0, np.array([cw, ch, cw, ch], np.float32)), cut])
    if rng.random() < 0.5:
        out = out[:, ::-1].copy()
        boxes = np.stack([cw - boxes[:, 2], boxes[:, 1], cw - boxes[:, 0], boxes[:, 3]], 1)
        ignore = np.stack([cw - ignore[:, 2], ignore[:, 1], cw - ignore[:, 0], ignore[:, 3]], 1)
    return out, boxes.reshape(-1, 4).astype(np.float32), ignore.reshape(-1, 4).astype(np.float32)


def photo_tile(img, boxes, rng, grids=TILE_GRIDS):
    """One tile of a real photo, drawn from the tiles ``vat detect`` reads it out on
    (:func:`vat.detect.detector.tile_windows` over ``grids``): slicing-aided fine-tuning
    (Akyon et al. 2022, SAHI), so the net sees the small containers of a crowded photo at
    the size the tiled readout shows them.  Returns (tile, boxes, ignore) in the tile's
    pixels; a box the tile cuts to under 30 % of its area becomes an ignore region."""
    from vat.detect.detector import tile_windows
    h, w = img.shape[:2]
    wins = tile_windows(w, h, [int(rng.choice(list(grids)))])
    x0, y0, x1, y1 = wins[int(rng.integers(len(wins)))]
    b = np.asarray(boxes, np.float32).reshape(-1, 4) - np.array([x0, y0, x0, y0], np.float32)
    kept, ignore = cut_to(b, x1 - x0, y1 - y0)
    return img[y0:y1, x0:x1].copy(), kept, ignore


class Mixer:
    """Draws augmented samples of either batch shape from the simulated cache and the photos."""

    def __init__(self, cache: Path, photos: list[Path], input_size: int, undistort_prob: float = 0.15,
                 tile_share: float = 0.0):
        self.size = input_size
        self.square_mix = dict(SQUARE_MIX)
        if tile_share > 0:  # that share of the squares a photo tile, the others in SQUARE_MIX's ratio
            self.square_mix = {k: v * (1 - tile_share) / sum(SQUARE_MIX.values()) for k, v in SQUARE_MIX.items()}
            self.square_mix["photo-tile"] = tile_share
        self.sim = td.Samples(Path(cache), photos, undistort_prob, input_size)
        self.photos = photos
        self.crops = RealCrops(photos, td.photo_boxes)
        self.frame = td.frame_canvas(input_size)
        self.square = (input_size, input_size)
        self.counts: dict[str, int] = {}

    @staticmethod
    def _pick(mix, rng):
        keys = list(mix)
        return keys[int(rng.choice(len(keys), p=np.array([mix[k] for k in keys]) / sum(mix.values())))]

    def sample(self, shape: str, rng):
        """(image BGR uint8 on the canvas, boxes xyxy, ignore xyxy, kind)."""
        kind = self._pick(FRAME_MIX if shape == "frame" else self.square_mix, rng)
        if kind.startswith("sim"):
            img, boxes, ignore, base = self.sim.sim_sample(int(rng.integers(len(self.sim.sim))), rng)
            if kind == "sim+real":
                img, boxes, ignore = paste_real(img, boxes, ignore, self.crops, rng)
        else:
            img, boxes, ignore, base = self.sim.photo_sample(int(rng.integers(len(self.photos))), rng)
            if kind == "photo-fisheye":
                img, boxes, ig2 = warp_photo(img, boxes, rng)
                ignore = ig2
                base = self.size / max(img.shape[:2])
            elif kind == "photo+sim":
                img, boxes, ignore = paste_sim(img, boxes, ignore, self.sim.sim, rng)
            elif kind == "photo-tile":
                img, boxes, ignore = photo_tile(img, boxes, rng)
                base = self.size / max(img.shape[:2])
        canvas = self.frame if shape == "frame" else self.square
        img, boxes, ignore = layout(img, boxes, ignore, base, rng, canvas)
        img = photometric(img, rng)
        self.counts[kind] = self.counts.get(kind, 0) + 1
        return img, boxes, ignore, kind
