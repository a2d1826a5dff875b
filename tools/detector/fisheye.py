"""Real photos seen through the Spot CAM+ ring-camera lens.

A photo is treated as a pinhole view (horizontal field of view drawn at random, principal
point at its centre); a virtual ring camera (one of the rig's five fisheye models, at a
reduced resolution) is turned a little away from the photo's axis and each of its pixels
looks up the photo along its ray.  Pixels whose ray misses the photo get a flat fill.
Boxes go the other way: points along each box's edges are cast as rays from the photo's
pinhole and projected through the fisheye model, and the box is their bounding box
(clipped to the frame; boxes left with under 30 % of their area become ignore regions)."""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from vat.geometry import rot_x, rot_y, rot_z
from vat.simulate.route import spot_cam_rig
from vat.survey import CAMERA_NAMES

WARP_SCALE = 0.25  # 480 x 270 virtual ring frames


@lru_cache(maxsize=8)
def _camera(name: str, scale: float):
    cam = spot_cam_rig(scale)[name].camera
    return cam, cam.pixel_rays()


def _edge_points(b, n=12):
    x0, y0, x1, y1 = b
    t = np.linspace(0, 1, n)
    xs = np.concatenate([x0 + (x1 - x0) * t, np.full(n, x1), x1 - (x1 - x0) * t, np.full(n, x0)])
    ys = np.concatenate([np.full(n, y0), y0 + (y1 - y0) * t, np.full(n, y1), y1 - (y1 - y0) * t])
    return np.stack([xs, ys], 1)


def warp_photo(img, boxes, rng, scale: float = WARP_SCALE):
    """(fisheye image BGR, boxes xyxy, ignore xyxy) for a photo and its container boxes."""
    cam, rays = _camera(CAMERA_NAMES[int(rng.integers(5))], scale)
    h, w = img.shape[:2]
    hfov = np.radians(rng.uniform(70, 130))
    f = (w / 2) / np.tan(hfov / 2)
    cx, cy = (w - 1) / 2, (h - 1) / 2
    # Camera-from-photo rotation: the photo's axis turned off the lens axis.
    R = rot_y(np.radians(rng.uniform(-35, 35))) @ rot_x(np.radians(rng.uniform(-12, 12))) @ \
        rot_z(np.radians(rng.normal(0, 3)))
    r = rays.reshape(-1, 3) @ R  # rays in the photo's frame (R^T applied to column vectors)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = r[:, 2]
        mx = np.where(z > 1e-3, f * r[:, 0] / z + cx, -1e4)
        my = np.where(z > 1e-3, f * r[:, 1] / z + cy, -1e4)
    mx = np.nan_to_num(mx, nan=-1e4).reshape(rays.shape[:2]).astype(np.float32)
    my = np.nan_to_num(my, nan=-1e4).reshape(rays.shape[:2]).astype(np.float32)
    fill = [int(v) for v in rng.integers(40, 200) + rng.integers(-15, 15, 3)]
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=fill)
    # Keep the part of the frame the photo covers, plus a random margin of fill.
    inside = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    ys, xs = np.nonzero(inside)
    if len(xs) == 0:
        return out, np.zeros((0, 4), np.float32), np.zeros((0, 4), np.float32)
    mgx, mgy = (xs.max() - xs.min()) * rng.uniform(0, 0.12), (ys.max() - ys.min()) * rng.uniform(0, 0.12)
    ox0, oy0 = int(max(xs.min() - mgx, 0)), int(max(ys.min() - mgy, 0))
    ox1, oy1 = int(min(xs.max() + 1 + mgx, out.shape[1])), int(min(ys.max() + 1 + mgy, out.shape[0]))
    out = out[oy0:oy1, ox0:ox1]
    H, W = out.shape[:2]
    kept, ignore = [], []
    for b in boxes:
        pts = _edge_points(b)
        P = np.stack([(pts[:, 0] - cx) / f, (pts[:, 1] - cy) / f, np.ones(len(pts))], 1) @ R.T
        uv, valid = cam.project(P)
        if not valid.all():
            continue
        uv = uv - np.array([ox0, oy0])
        nb = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
        cb = np.clip(nb, 0, [W, H, W, H])
        area = max(nb[2] - nb[0], 1e-3) * max(nb[3] - nb[1], 1e-3)
        carea = max(cb[2] - cb[0], 0) * max(cb[3] - cb[1], 0)
        if carea <= 0:
            continue
        (kept if carea >= 0.3 * area and cb[2] - cb[0] >= 2 and cb[3] - cb[1] >= 2 else ignore).append(cb)
    return out, np.array(kept, np.float32).reshape(-1, 4), np.array(ignore, np.float32).reshape(-1, 4)
