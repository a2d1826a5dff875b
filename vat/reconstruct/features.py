"""Step 1, features: OpenCV SIFT (RootSIFT descriptors) on the crops of every image's
enlarged track boxes, not on the whole image; overlapping boxes share one crop.  Each
keypoint belongs to every track whose enlarged box holds it (``ImageData.members``)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..images import read_image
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
    rgb: np.ndarray = None          # (N, 3) uint8 colour at each keypoint (bilinear)
    desc_file: str = None           # where ``desc`` (and ``xy``, ``rays``) wait on disk for the matching tasks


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


def sift_detector(opts: dict):
    """OpenCV's SIFT with the stage's keypoint budget and contrast threshold."""
    import cv2
    return cv2.SIFT_create(nfeatures=int(opts["max_features"]),
                           contrastThreshold=float(opts["sift_contrast_threshold"]))


def image_features(path, boxes: dict, camera, opts: dict, sift=None, where: str = ""):
    """SIFT (RootSIFT descriptors) on the crops of one image's enlarged track boxes;
    returns (xy (N, 2), desc (N, 128) float32, members {track: feature indices}, rays (N, 3),
    rgb (N, 3) uint8: the colour at each keypoint, for the points' colours)."""
    import cv2
    sift = sift or sift_detector(opts)
    colour = read_image(path, cv2.IMREAD_COLOR, where=where)
    gray = cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY)
    H, W = gray.shape
    big = {key: _enlarge(b, opts["box_margin"], W, H) for key, b in boxes.items()}
    xy_all, desc_all = [], []
    for r in _merge_rects(list(big.values())):
        x0, y0 = int(math.floor(r[0])), int(math.floor(r[1]))
        x1, y1 = int(math.ceil(r[2])) + 1, int(math.ceil(r[3])) + 1
        crop = gray[y0:y1, x0:x1]
        if crop.shape[0] < 16 or crop.shape[1] < 16:
            continue
        s = min(float(opts["crop_scale"]), opts["max_crop_side"] / max(crop.shape))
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
    members = {}
    for key, b in big.items():
        inside = (xy[:, 0] >= b[0]) & (xy[:, 0] <= b[2]) & (xy[:, 1] >= b[1]) & (xy[:, 1] <= b[3])
        idx = np.nonzero(inside)[0]
        if len(idx):
            members[key] = idx
    rays = camera.unproject(xy) if len(xy) else np.empty((0, 3))
    return xy, desc, members, rays, _colours_at(colour, xy)


def _colours_at(bgr: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """RGB at sub-pixel positions (bilinear; OpenCV pixel convention), uint8 (N, 3)."""
    import cv2
    if not len(xy):
        return np.empty((0, 3), np.uint8)
    m = xy.astype(np.float32).reshape(-1, 1, 2)
    c = cv2.remap(bgr, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return c.reshape(-1, 3)[:, ::-1].copy()


def features_chunk(workspace: str, items: list, opts: dict, desc_dir: str) -> list:
    """One task: :func:`image_features` of ``items`` [(path, camera name, boxes, frame,
    image id)]; each image's descriptors go to ``desc_dir/<image id>.npy``, its keypoints and
    rays beside them (:func:`feature_file`; read back by the matching tasks, so neither this
    process nor the stage's holds the descriptors, and no matching task is sent the
    keypoints); returns per image (xy, members, rays, rgb, descriptor file)."""
    from ..parallel import task_survey
    survey = task_survey(workspace)
    sift = sift_detector(opts)
    out = []
    for path, cam, boxes, fi, image_id in items:
        xy, desc, members, rays, rgb = image_features(path, boxes, survey.cameras[cam].camera, opts, sift,
                                                      f"frame {fi}, camera {cam}")
        f = str(Path(desc_dir) / f"{image_id}.npy")
        np.save(f, desc)
        np.save(feature_file(f, "xy"), xy)
        np.save(feature_file(f, "rays"), rays)
        out.append((xy, members, rays, rgb, f))
    return out


def feature_file(desc_file: str, what: str) -> str:
    """Where :func:`features_chunk` wrote an image's keypoints (``what`` "xy") or rays
    ("rays"), beside its descriptors ``desc_file``."""
    return str(Path(desc_file).with_suffix(f".{what}.npy"))


def load_descriptors(path: str) -> np.ndarray:
    """An image's descriptors as written by :func:`features_chunk` (memory-mapped: a
    matching task reads only the rows of the tracks it matches)."""
    return np.load(path, mmap_mode="r")


def load_keypoints(desc_file: str) -> tuple[np.ndarray, np.ndarray]:
    """An image's keypoints and rays as written by :func:`features_chunk` beside its
    descriptors ``desc_file`` (memory-mapped, as the descriptors)."""
    return np.load(feature_file(desc_file, "xy"), mmap_mode="r"), np.load(feature_file(desc_file, "rays"), mmap_mode="r")


IMAGES_PER_TASK = 8
"""Images per features task (about 0.1 s an image)."""


def extract_features(images: list[ImageData], survey: Survey, opts: dict, workspace, desc_dir, log=print,
                     workers=None) -> None:
    """SIFT on the crops of the enlarged track boxes of every image (RootSIFT descriptors),
    in chunks of images on ``workers`` (:mod:`vat.parallel`; default here, in order).
    Sets each image's keypoints, rays, members and colours; its descriptors are written to
    ``desc_dir`` (``ImageData.desc_file``), where the matching tasks read them."""
    from ..parallel import Workers, chunks
    workers = workers or Workers.here(log)
    n_with = [im for im in images if im.boxes]
    ws = str(workspace)
    parts = chunks(n_with, max(1, -(-len(n_with) // IMAGES_PER_TASK)))
    tasks = [(ws, [(str(im.path), im.cam, im.boxes, im.frame_index, im.image_id) for im in part], opts, str(desc_dir))
             for part in parts]
    results = workers.map(features_chunk, tasks, "reconstruct: features", sizes=[len(t[1]) for t in tasks],
                          unit="images")
    for part, res in zip(parts, results):
        for im, (xy, members, rays, rgb, f) in zip(part, res):
            im.xy, im.members, im.rays, im.rgb, im.desc_file = xy, members, rays, rgb, f
    for im in images:
        if im.xy is None:
            im.xy, im.rays, im.rgb = np.empty((0, 2)), np.empty((0, 3)), np.empty((0, 3), np.uint8)
            im.desc = np.empty((0, 128), np.float32)
