"""Train vat's container detector (dev-only; needs torch, onnx, onnxscript — never vat itself).

Three steps, each seeded and reproducible::

    python tools/train_detector.py render --cache /tmp/vat_det_cache --scenes 135 --views 12 --workers 2
    python tools/train_detector.py train  --cache /tmp/vat_det_cache --name stage1 --minutes 24 \
        --input 640 --crop 352 --undistort-prob 0.2
    python tools/train_detector.py train  --cache /tmp/vat_det_cache --name stage2 --minutes 27 \
        --init /tmp/vat_det_cache/stage1.pt --lr 2e-3 --warmup 50 --undistort-prob 0.2
    python tools/train_detector.py export --cache /tmp/vat_det_cache --name stage2   # -> vat/models/

(vat/models/container_detector.md gives the exact runs behind the shipped model.)

``render`` draws random yards (layouts, sizes, any colour, stacks, weather, occluders and
distractor boxes that are not containers: cars, pallets, scaffolding, sheds) and renders
random robot views through :mod:`vat.simulate` at reduced resolution (``--scale``), writing
``cache/sim/<scene>_<view>.jpg`` + ``.json`` (fisheye visible boxes by the thesis' 20 %
rule) + ``.png`` (the container-owner mask, so undistorted copies get exact boxes).
``--layout packed`` draws tight rows along a lane, ``--layout distractors`` random yards
with more container-sized boxes that are not containers, the views mostly aimed at them
(hard negatives).

``train`` mixes those views (raw fisheye, and undistorted with vat.undistort's default) with
the real photos of ``yard-photos/train``, holding out every 5th photo by sorted file name
(:func:`training_split`: never trained on), and trains a small TTFNet/CenterNet-style one-stage
detector (stride-8 heat map + box distances, GIoU loss) from scratch: stage 1 on
square crops at the 640-letterbox scale, later stages on whole frames at the letterbox
scale the model runs at (``--input``: 320 up to stage 5, 384 for stage 6, 448 for stage 7; on a shared
2-core CPU the steps are what is short).  ``--init`` takes a checkpoint (``.pt``) or an
exported model (``.onnx``, e.g. the shipped one: :func:`net_from_onnx` recovers its
weights), so a fine-tune needs no file outside the repository.

``export`` writes the ONNX model: input ``images`` (1, 3, S, S; ``--size`` S, 0: dynamic) RGB 0..1
letterboxed with grey 114 (the YOLOv8 convention), output (1, 5, N) rows cx, cy, w, h, score in
input pixels (the YOLOv8/YOLO11 layout with one class), peaks already picked by a 3x3
max-pool (``--flip``: from the average of the image's and its mirror image's outputs;
``--scales``: also of the outputs at smaller input sizes, brought to the input's grid), and
checks onnxruntime against torch.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vat import iso6346  # noqa: E402
from vat.errors import VatError  # noqa: E402
from vat.evaluate_detections import photo_split  # noqa: E402
from vat.geometry import make_T, rot_x, rot_y, rot_z  # noqa: E402
from vat.simulate import build_world, labelled_boxes, view_truncation  # noqa: E402
from vat.simulate.render import Box, render  # noqa: E402
from vat.simulate.route import BODY_HEIGHT, camera_yaw, spot_cam_rig  # noqa: E402
from vat.simulate.scene import COLORS, CONTAINER_SIZES, ContainerSpec, parse_scene  # noqa: E402
from vat.simulate.textures import container_textures  # noqa: E402
from vat.survey import CAMERA_NAMES  # noqa: E402

PHOTOS = Path("/work/shared/data/containers/yard-photos/train")
SEED = 20260613


def photo_list(photos_dir: Path = PHOTOS) -> list[str]:
    """The labelled photos' names, sorted."""
    train, held = photo_split(photos_dir)
    return sorted(train + held)


def training_split(photos_dir: Path = PHOTOS) -> tuple[list[str], list[str]]:
    """(trained on, held out): vat's one split of the photos (:func:`vat.evaluate_detections.photo_split`,
    every 5th by sorted name held out), the one the scores are taken on."""
    return photo_split(photos_dir)


def photo_boxes(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Container boxes (x0, y0, x1, y1) and other labelled objects of one real photo."""
    d = json.loads((path.parent / f"{path.stem}__labels.json").read_text())
    cont, other = [], []
    for lab in d.get("labels", []):
        if lab.get("label_type") != "box":
            continue
        cx, cy = lab["centre"]["x"], lab["centre"]["y"]
        w, h = lab["size"]["x"], lab["size"]["y"]
        (cont if lab.get("label_class") == "container" else other).append([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
    return np.array(cont, np.float32).reshape(-1, 4), np.array(other, np.float32).reshape(-1, 4)


# ----------------------------------------------------------------------------- render

def _code(rng) -> str:
    letters = "ABCDEFGHIJKLMNOPRSTUVWXYZ"
    first = "".join(rng.choice(list(letters), 3)) + "U" + "".join(str(d) for d in rng.integers(0, 10, 6))
    return iso6346.complete(first)


def _color(rng):
    if rng.random() < 0.55:
        names = [n for n in COLORS if n != "gray"]
        return names[rng.integers(len(names))]
    return [int(v) for v in rng.integers(0, 256, 3)]


def _scene_doc(name, seed, rng, containers, occluders, max_stack_prob):
    """A scene document with random weather (sunny 45 %, overcast 40 %, rain 15 %), ground,
    sun and stacking share; the route is a stub (views are placed, not walked)."""
    weather = str(rng.choice(["sunny", "overcast", "rain"], p=[0.45, 0.4, 0.15]))
    return {"name": name, "seed": seed, "weather": weather,
            "ground": str(rng.choice(["asphalt", "concrete"])),
            "sun": {"azimuth_deg": float(rng.uniform(0, 360)), "elevation_deg": float(rng.uniform(12, 70))},
            "route": [[0, 0], [1, 0]], "containers": containers, "occluders": occluders,
            "stack_prob": float(rng.uniform(0.0, max_stack_prob))}


def _mark(containers, prefix, rng, tag_ids, tag_prob):
    """IDs, colours, ISO codes (70 %) and AprilTags (``tag_prob``) for a scene's containers."""
    for i, c in enumerate(containers):
        c["id"] = f"{prefix}{i + 1}"
        c["color"] = _color(rng)
        if rng.random() < 0.7:
            c["code"] = _code(rng)
        if rng.random() < tag_prob and tag_ids:
            c["tag"] = {"id": int(tag_ids.pop()), "face": str(rng.choice(["left", "right", "door", "front"])),
                        "height": float(rng.uniform(0.8, 2.0))}


def random_scene(seed: int) -> dict:
    """A random yard: rows of containers side by side, loose containers, occluders, sheds."""
    rng = np.random.default_rng([SEED, seed])
    containers, occluders, taken = [], [], []
    tag_ids = list(rng.permutation(587)[:40])

    def free(x, y, r):
        return all(np.hypot(x - a, y - b) > r + rb for a, b, rb in taken) and np.hypot(x, y) > r + 1.5

    n_rows = rng.integers(1, 4)
    for _ in range(n_rows):
        x0, y0 = rng.uniform(-22, 22, 2)
        yaw = rng.choice([0.0, 90.0, rng.uniform(0, 180)])
        size = rng.choice(list(CONTAINER_SIZES), p=[0.5, 0.25, 0.25])
        L, W, _ = CONTAINER_SIZES[size]
        gap = rng.uniform(0.05, 0.6) if rng.random() < 0.7 else rng.uniform(0.6, 3.0)
        across = rng.random() < 0.75  # side by side (long sides touching) or end to end
        step = (W + gap) if across else (L + gap)
        dirv = np.array([-np.sin(np.radians(yaw)), np.cos(np.radians(yaw))]) if across else \
            np.array([np.cos(np.radians(yaw)), np.sin(np.radians(yaw))])
        for j in range(rng.integers(2, 7)):
            x, y = np.array([x0, y0]) + dirv * step * j
            if not free(x, y, L / 2 * 0.9):
                continue
            taken.append((x, y, L / 2 * 0.9))
            containers.append({"size": str(size), "center": [float(x), float(y)], "yaw_deg": float(yaw)})
    for _ in range(rng.integers(1, 6)):
        x, y = rng.uniform(-22, 22, 2)
        size = rng.choice(list(CONTAINER_SIZES))
        L = CONTAINER_SIZES[size][0]
        if free(x, y, L / 2 + 0.3):
            taken.append((x, y, L / 2 + 0.3))
            containers.append({"size": str(size), "center": [float(x), float(y)], "yaw_deg": float(rng.uniform(0, 180))})
    if not containers:
        containers.append({"size": "20ft", "center": [6.0, 4.0], "yaw_deg": 0.0})
    _mark(containers, "K", rng, tag_ids, tag_prob=0.4)
    for _ in range(rng.integers(2, 10)):
        typ = rng.choice(["car", "car", "pallet", "scaffolding", "box", "box", "box"])
        x, y = rng.uniform(-24, 24, 2)
        if not free(x, y, 1.5):
            continue
        taken.append((x, y, 1.5))
        o = {"type": str(typ), "center": [float(x), float(y)], "yaw_deg": float(rng.uniform(0, 180)),
             "color": _color(rng)}
        if typ == "box":  # sheds, crates, cabins: boxes that are not containers
            o["size"] = [float(rng.uniform(0.6, 5.0)), float(rng.uniform(0.6, 3.0)), float(rng.uniform(0.5, 3.2))]
        occluders.append(o)
    return _scene_doc(f"train{seed:04d}", int(seed * 7 + 1), rng, containers, occluders, max_stack_prob=0.5)


def distractor_scene(seed: int) -> dict:
    """A random yard (as ``random_scene``) with 3 to 8 more boxes of container size that are
    not containers (cabins, sheds, plain crates, any colour): hard negatives.  The views of
    such a scene are aimed at one of those boxes more often than at a container."""
    doc = random_scene(seed)
    doc["name"] = f"distract{seed:04d}"
    rng = np.random.default_rng([SEED, seed, 3])
    taken = [(c["center"][0], c["center"][1], CONTAINER_SIZES[c["size"]][0] / 2 + 0.3) for c in doc["containers"]]
    taken += [(o["center"][0], o["center"][1], 1.5) for o in doc["occluders"]]
    for _ in range(rng.integers(3, 9)):
        x, y = rng.uniform(-24, 24, 2)
        L = float(rng.uniform(1.5, 6.5))
        if not all(np.hypot(x - a, y - b) > L / 2 + 0.5 + r for a, b, r in taken) or np.hypot(x, y) < L / 2 + 2:
            continue
        taken.append((x, y, L / 2 + 0.5))
        doc["occluders"].append({"type": "box", "center": [float(x), float(y)], "yaw_deg": float(rng.uniform(0, 180)),
                                 "color": _color(rng) if rng.random() < 0.6 else str(rng.choice(["white", "grey"])),
                                 "size": [L, float(rng.uniform(1.2, 3.0)), float(rng.uniform(1.2, 3.2))]})
    return doc


def packed_scene(seed: int) -> dict:
    """A packed yard: a lane with a long tight row on each side, as real yards are stacked.
    Each row stands side by side (door ends towards the lane) or end to end (long sides
    towards it), mixed 20 ft / 40 ft / high cube with the lane-side faces in line, gaps of
    0.05 to 0.6 m; sometimes a second row behind. The robot's views come from the lane."""
    rng = np.random.default_rng([SEED, seed, 2])
    lane_yaw = float(rng.uniform(0, 180))
    c, s = np.cos(np.radians(lane_yaw)), np.sin(np.radians(lane_yaw))
    along, across = np.array([c, s]), np.array([-s, c])
    half = float(rng.uniform(14, 24))  # the rows' half length along the lane
    containers = []
    for side in (-1, 1):
        if rng.random() < 0.1:
            continue  # an open side now and then
        offset = float(rng.uniform(2.5, 7.0))  # lane centre to the row's lane-side faces
        for rank in range(1 + int(rng.random() < 0.35)):
            doors_out = rng.random() < 0.6  # side by side, door ends towards the lane
            gap = float(rng.uniform(0.05, 0.6))
            a = -half + float(rng.uniform(0, 3))
            front = offset + rank * float(rng.uniform(13.0, 16.0))
            while a < half:
                size = str(rng.choice(list(CONTAINER_SIZES), p=[0.45, 0.3, 0.25]))
                L, W, _ = CONTAINER_SIZES[size]
                along_ext, depth = (W, L) if doors_out else (L, W)
                centre = along * (a + along_ext / 2) + across * side * (front + depth / 2)
                yaw = lane_yaw + (90.0 if doors_out else 0.0)
                if rng.random() > 0.08:  # an empty slot now and then
                    containers.append({"size": size, "center": [float(v) for v in centre], "yaw_deg": float(yaw)})
                a += along_ext + gap
    if not containers:
        containers.append({"size": "20ft", "center": [float(v) for v in across * 6.0], "yaw_deg": lane_yaw})
    tag_ids = list(rng.permutation(587)[:60])
    _mark(containers, "P", rng, tag_ids, tag_prob=0.3)
    occluders = []
    for _ in range(rng.integers(0, 5)):
        typ = str(rng.choice(["car", "pallet", "box", "scaffolding"]))
        pos = along * rng.uniform(-half, half) + across * rng.choice([-1, 1]) * rng.uniform(1.6, 2.2)
        o = {"type": typ, "center": [float(v) for v in pos], "yaw_deg": float(lane_yaw + rng.uniform(-10, 10)),
             "color": _color(rng)}
        if typ == "box":
            o["size"] = [float(rng.uniform(0.6, 3.0)), float(rng.uniform(0.6, 1.2)), float(rng.uniform(0.5, 2.5))]
        occluders.append(o)
    doc = _scene_doc(f"packed{seed:04d}", int(seed * 7 + 3), rng, containers, occluders, max_stack_prob=0.4)
    doc["lane"] = {"yaw_deg": lane_yaw, "half_length": half}
    return doc


def _add_stacks(world, scene, doc, rng):
    """Stack a second container on some of the floor ones (real yards stack them)."""
    for k, c in enumerate(list(scene.containers)):
        if rng.random() >= doc["stack_prob"]:
            continue
        H = c.size[2]
        color = tuple(float(v) for v in rng.integers(0, 256, 3))
        spec = ContainerSpec(f"S{k}", c.size_class, color, c.center, c.yaw, _code(rng) if rng.random() < 0.6 else None)
        tex = container_textures(spec, rng)
        L, W, H2 = spec.size
        world.boxes.append(Box(c.center, H + 0.002, (L, W, H2), c.yaw, tex, tex["+z"], owner=world.n_owners, specular=0.6))
        world.n_owners += 1


def _render_scene(args):
    idx, cache, views, scale, layout = args
    out_dir = Path(cache) / "sim"
    if (out_dir / f"{idx:04d}_{views - 1:02d}.json").exists():
        return idx, 0
    doc = {"packed": packed_scene, "distractors": distractor_scene}.get(layout, random_scene)(idx)
    rng = np.random.default_rng([SEED, idx, 1])
    lane = doc.pop("lane", None)
    try:
        scene = parse_scene({k: v for k, v in doc.items() if k != "stack_prob"}, f"{layout} scene {idx}")
    except VatError as e:  # the generator's rare unusable draw (e.g. two containers overlapping)
        print(f"render: skipped {e}", flush=True)
        return idx, 0
    world = build_world(scene)
    _add_stacks(world, scene, doc, rng)
    rig = spot_cam_rig(scale)
    rays = {}
    centres = [np.array(c.center) for c in scene.containers] + [np.array(o.center) for o in scene.occluders]
    radii = [max(c.size[:2]) / 2 + 0.6 for c in scene.containers] + [2.5] * len(scene.occluders)
    crates = [o.center for o in scene.occluders if o.type == "box"]  # what distractor views aim at
    n = 0
    for v in range(views):
        cam = CAMERA_NAMES[rng.integers(5)]
        rc = rig[cam]
        for _ in range(50):
            if layout == "distractors" and crates and rng.random() < 0.6:
                target = crates[rng.integers(len(crates))]
            else:
                target = scene.containers[rng.integers(len(scene.containers))].center if rng.random() < 0.9 else \
                    rng.uniform(-20, 20, 2)
            d, bearing = rng.uniform(2.5, 26), rng.uniform(0, 2 * np.pi)
            pos = np.array(target) + d * np.array([np.cos(bearing), np.sin(bearing)])
            if all(np.linalg.norm(pos - c) > r for c, r in zip(centres, radii)):
                break
        look = np.arctan2(target[1] - pos[1], target[0] - pos[0])
        body_yaw = look - camera_yaw(cam) + np.radians(rng.uniform(-55, 55))
        if lane is not None:  # walking the lane, heading along it give or take a turn
            ly = np.radians(lane["yaw_deg"])
            for _ in range(50):  # not inside a car or crate standing at the lane's edge
                pos = rng.uniform(-lane["half_length"], lane["half_length"]) * np.array([np.cos(ly), np.sin(ly)]) + \
                    rng.uniform(-0.5, 0.5) * np.array([-np.sin(ly), np.cos(ly)])
                if all(np.linalg.norm(pos - np.array(o.center)) > 2.4 for o in scene.occluders):
                    break
            body_yaw = ly + np.pi * rng.integers(2) + np.radians(rng.normal(0, 20))
        R = rot_z(body_yaw) @ rot_y(np.radians(rng.normal(0, 2.0))) @ rot_x(np.radians(rng.normal(0, 2.0)))
        T_vision_body = make_T(R, [pos[0], pos[1], BODY_HEIGHT + rng.normal(0, 0.03)])
        T_vision_camera = T_vision_body @ rc.T_body_camera
        if cam not in rays:
            rays[cam] = rc.camera.pixel_rays()
        img, owner, stats = render(world, rc.camera, rays[cam], T_vision_camera, np.random.default_rng([SEED, idx, v]))
        trunc = view_truncation(world, rc.camera, T_vision_camera)
        boxes = [[float(x) for x in st["visible_box"]] for _, st, _ in labelled_boxes(stats, trunc, 150 * scale ** 2)]
        # Owners below the 20 % rule are "ignore" regions: neither positive nor penalised.
        keep = {k for k, _, _ in labelled_boxes(stats, trunc, 150 * scale ** 2)}
        ignore = [[float(x) for x in st["visible_box"]] for k, st in enumerate(stats)
                  if st["visible"] and k not in keep]
        stem = f"{idx:04d}_{v:02d}"
        cv2.imwrite(str(out_dir / f"{stem}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(80, 96))])
        mask = np.where(owner >= 0, owner, 255).astype(np.uint8)
        cv2.imwrite(str(out_dir / f"{stem}.png"), mask)
        (out_dir / f"{stem}.json").write_text(json.dumps({
            "camera": cam, "scale": scale, "weather": scene.weather, "boxes": boxes, "ignore": ignore,
            "keep_owners": sorted(int(k) for k in keep), "width": rc.camera.width, "height": rc.camera.height}))
        n += 1
    return idx, n


def cmd_render(a):
    out = Path(a.cache) / "sim"
    out.mkdir(parents=True, exist_ok=True)
    tasks = [(i, a.cache, a.views, a.scale, a.layout) for i in range(a.first, a.first + a.scenes)]
    t0 = time.time()
    # one scene per Dask task (vat.parallel: a local cluster of a.workers processes)
    from vat.parallel import Workers
    pool = Workers(a.workers, log=lambda m: print(m, flush=True)) if a.workers > 1 else \
        Workers.here(log=lambda m: print(m, flush=True))
    try:
        done = sum(n for _, n in pool.map(_render_scene, [(t,) for t in tasks], label="render", unit="scenes"))
    finally:
        pool.close()
    print(f"render: {len(tasks)} scenes, {done} views in {time.time() - t0:.0f} s", flush=True)


# ----------------------------------------------------------------------------- model

STRIDE = 8
CROP = 352
INPUT = 320
"""The detector's input (letterbox square): the model is exported with this fixed size."""


def frame_canvas(size: int) -> tuple[int, int]:
    """A whole 16:9 frame letterboxed to ``size``, its height padded to a multiple of 64."""
    return size, -(-round(size * 9 / 16) // 64) * 64


SIM_CANVAS = frame_canvas(INPUT)  # (320, 192): 320 x 180 padded
PAD_VALUE = 114


def build_model():
    """ContainerNet: a ~0.5 M-parameter one-stage detector (depthwise-separable backbone to
    stride 64, FPN down to stride 8, TTFNet-style heads: a centre heat map and four box
    distances).  torch is imported here only: vat itself never needs it."""
    import torch
    from torch import nn
    import torch.nn.functional as F

    def cbr(cin, cout, k=3, s=1, g=1, d=1):
        return nn.Sequential(nn.Conv2d(cin, cout, k, s, (k // 2) * d, dilation=d, groups=g, bias=False),
                             nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

    class Block(nn.Module):
        def __init__(self, c, d=1):
            super().__init__()
            self.dw = nn.Sequential(nn.Conv2d(c, c, 3, 1, d, dilation=d, groups=c, bias=False), nn.BatchNorm2d(c))
            self.pw = nn.Sequential(nn.Conv2d(c, c, 1, bias=False), nn.BatchNorm2d(c))

        def forward(self, x):
            return F.relu(x + self.pw(F.relu(self.dw(x))))

    def down(cin, cout):
        return nn.Sequential(nn.Conv2d(cin, cin, 3, 2, 1, groups=cin, bias=False), nn.BatchNorm2d(cin),
                             cbr(cin, cout, 1))

    class Net(nn.Module):
        def __init__(self):
            super().__init__()
            self.stem = nn.Sequential(cbr(3, 16, s=2), down(16, 32), Block(32))            # /4
            self.s8 = nn.Sequential(down(32, 64), Block(64), Block(64))                     # /8
            self.s16 = nn.Sequential(down(64, 128), Block(128), Block(128), Block(128, 2))  # /16
            self.s32 = nn.Sequential(down(128, 160), Block(160), Block(160, 2))             # /32
            self.s64 = nn.Sequential(down(160, 160), Block(160), Block(160, 2))             # /64
            N = 64
            self.lat = nn.ModuleList([cbr(c, N, 1) for c in (64, 128, 160, 160)])
            self.smooth = nn.ModuleList([nn.Sequential(nn.Conv2d(N, N, 3, 1, 1, groups=N, bias=False),
                                                       nn.BatchNorm2d(N), cbr(N, N, 1)) for _ in range(3)])
            self.heat = nn.Sequential(nn.Conv2d(N, N, 3, 1, 1, groups=N, bias=False), nn.BatchNorm2d(N),
                                      cbr(N, N, 1), nn.Conv2d(N, 1, 1))
            self.box = nn.Sequential(nn.Conv2d(N, N, 3, 1, 1, groups=N, bias=False), nn.BatchNorm2d(N),
                                     cbr(N, N, 1), nn.Conv2d(N, 4, 1))
            nn.init.constant_(self.heat[-1].bias, -4.6)
            self.register_buffer("mean", torch.tensor([0.45, 0.45, 0.45]).view(1, 3, 1, 1))
            self.register_buffer("std", torch.tensor([0.25, 0.25, 0.25]).view(1, 3, 1, 1))

        def features(self, x):
            x = (x - self.mean) / self.std
            f8 = self.s8(self.stem(x))
            f16 = self.s16(f8)
            f32 = self.s32(f16)
            f64 = self.s64(f32)
            feats = [f8, f16, f32, f64]
            p = self.lat[3](f64)
            for i in (2, 1, 0):
                lat = self.lat[i](feats[i])
                p = self.smooth[i](lat + F.interpolate(p, size=lat.shape[-2:], mode="nearest"))
            return p

        def forward(self, x):
            """x: (B, 3, H, W) RGB 0..1 -> heat logits (B, 1, H/8, W/8), distances (B, 4, H/8, W/8) in px."""
            p = self.features(x)
            return self.heat(p), F.softplus(self.box(p)) * 16.0

    return Net()


def grid_points(h, w, torch, stride=STRIDE):
    """Input-pixel coordinates of the heat map's cell centres (stride 8 unless told)."""
    ys = (torch.arange(h, dtype=torch.float32) + 0.5) * stride - 0.5
    xs = (torch.arange(w, dtype=torch.float32) + 0.5) * stride - 0.5
    return torch.meshgrid(ys, xs, indexing="ij")


class Exported:
    """The net plus decoding, as exported: (1, 5, N) rows cx, cy, w, h, score (YOLO layout)."""

    @staticmethod
    def wrap(net, flip=False, size=0, scales=(), peaks=True, stride=STRIDE):
        """``flip``: also run the horizontally mirrored image and average the two heat maps
        and box distances (left and right swapped) before picking peaks.  ``peaks``: a cell
        is a candidate only where its score is the largest of its 3x3 neighbourhood
        (CenterNet's peak picking); ``False``: every cell is one, and ``vat.detect``'s
        non-maximum suppression alone removes a box's duplicates, so neighbours whose
        centres fall in adjacent cells (stacks in a crowded photo) both survive.  ``scales``
        (smaller square inputs, multiples of 64, for a fixed input ``size``): also run the
        image resized to each (bilinear), bring its heat map and box distances back to the
        input's stride-8 grid (bilinear; distances times size / scale) and average them in
        too: multi-scale testing, peaks picked once from the average.  ``stride``: the heat
        map's (8 for ContainerNet and LiteDet, 4 for LiteDet built with ``stride=4``)."""
        import torch
        from torch import nn
        import torch.nn.functional as F

        class Deploy(nn.Module):
            def __init__(self, net):
                super().__init__()
                self.net = net

            def one(self, images):
                heat, dist = self.net(images)
                heat = torch.sigmoid(heat)
                if flip:
                    fh, fd = self.net(torch.flip(images, dims=[3]))
                    fh, fd = torch.flip(torch.sigmoid(fh), dims=[3]), torch.flip(fd, dims=[3])
                    heat = (heat + fh) / 2
                    dist = (dist + fd[:, [2, 1, 0, 3]]) / 2
                return heat, dist

            def forward(self, images):
                heat, dist = self.one(images)
                grid = (heat.shape[-2], heat.shape[-1])
                for s in scales:
                    sh, sd = self.one(F.interpolate(images, size=(s, s), mode="bilinear", align_corners=False))
                    heat = heat + F.interpolate(sh, size=grid, mode="bilinear", align_corners=False)
                    dist = dist + F.interpolate(sd, size=grid, mode="bilinear", align_corners=False) * (size / s)
                if scales:
                    heat, dist = heat / (1 + len(scales)), dist / (1 + len(scales))
                score = heat * (F.max_pool2d(heat, 3, 1, 1) == heat).to(heat.dtype) if peaks else heat
                h, w = grid
                ys = (torch.arange(h, dtype=heat.dtype) + 0.5) * stride - 0.5
                xs = (torch.arange(w, dtype=heat.dtype) + 0.5) * stride - 0.5
                gy = ys.view(1, h, 1).expand(1, h, w)
                gx = xs.view(1, 1, w).expand(1, h, w)
                x0 = gx - dist[:, 0]
                y0 = gy - dist[:, 1]
                x1 = gx + dist[:, 2]
                y1 = gy + dist[:, 3]
                out = torch.stack([(x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0, score[:, 0]], dim=1)
                return out.flatten(2)

        return Deploy(net)


def onnxruntime_gap(dep, sess, x) -> tuple[float, float, int, int]:
    """How far onnxruntime's ``sess`` is from the torch module ``dep`` on input ``x``:
    (largest score difference, largest box difference relative to its size in pixels,
    peak cells tie-broken differently, cells).  float32 holds 600 px to about 6e-5 px; a
    3x3 peak whose neighbour ties to within rounding may be picked by one runtime and not
    the other: those cells are counted, not compared."""
    import torch
    with torch.no_grad():
        ref = dep(x).numpy()
    got = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})[0]
    flip = (ref[0, 4] > 0) != (got[0, 4] > 0)
    score = float(np.abs(ref[0, 4] - got[0, 4])[~flip].max())
    box = float((np.abs(ref[0, :4] - got[0, :4]) / np.maximum(1.0, np.abs(ref[0, :4]))).max())
    return score, box, int(flip.sum()), flip.size


def _conv_bn_pairs(net):
    """Every convolution of ``net`` with the BatchNorm that normalises its output: the next
    module registered after it, past its own submodules (a Sequential's next child, or the
    next layer of a block such as EfficientNet's ``_expand_conv`` / ``_bn0``); None for a
    convolution with a bias of its own (the heads' last ones)."""
    from torch import nn
    mods = list(net.modules())
    pairs = {}
    for k, m in enumerate(mods):
        if not isinstance(m, nn.Conv2d):
            continue
        if m.bias is not None:
            pairs[m] = None
            continue
        inner = set(m.modules())
        bn = next((n for n in mods[k + 1:] if n not in inner and not isinstance(n, nn.Sequential)), None)
        if not isinstance(bn, nn.BatchNorm2d) or bn.num_features != m.out_channels:
            raise SystemExit(f"train: a bias-free convolution of {m.out_channels} channels has no BatchNorm after it")
        pairs[m] = bn
    return pairs


def net_from_onnx(path, batches):
    """A trainable ContainerNet recovered from an exported model, so a fine-tune can start
    from the shipped ``container_detector.onnx`` when no checkpoint is at hand (see
    :func:`recover_from_onnx`)."""
    import onnx
    if "net.mean" not in {t.name for t in onnx.load(str(path)).graph.initializer}:
        raise SystemExit(f"train: {path} is not a ContainerNet export (no net.mean)")
    return recover_from_onnx(build_model(), path, batches, (SIM_CANVAS[1], SIM_CANVAS[0]))


def recover_from_onnx(net, path, batches, probe_hw):
    """``net`` (ContainerNet, or LiteDet from ``tools/detector``) given the weights of its
    export ``path`` and returned in eval mode.

    The exporter folds each BatchNorm into its convolution (weight and bias).  The
    convolutions get the exported weights (matched in execution order, on a ``probe_hw``
    input, shapes checked); each BatchNorm is re-parameterised around the folded bias with
    running statistics measured on ``batches`` (a list of (B, 3, H, W) tensors): in eval
    mode it passes the convolution's output on plus the bias, exactly the exported function,
    and in train mode batch normalisation gives about the same, so training resumes without
    a jolt.  Other named weights of the export (ContainerNet's ``net.mean``, ``net.std``) are
    copied by name.  A ``--flip`` export (metadata ``vat_flip_average``) runs the net twice;
    the first run's weights are taken.  The recovered net is checked against the file under
    onnxruntime."""
    import onnx
    import torch
    from onnx import numpy_helper
    model = onnx.load(str(path))
    weights = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    nodes = [n for n in model.graph.node if n.op_type == "Conv"]
    meta = {e.key: e.value for e in model.metadata_props}
    flip = meta.get("vat_flip_average") == "1"
    size, *scales = [int(v) for v in meta.get("vat_scales", "0").split(",")]
    # The net runs once per scale, twice with --flip (the image, its mirror image), with the
    # same weights: the first run's are taken.
    nodes = nodes[:len(nodes) // ((1 + flip) * (1 + len(scales)))]
    net = net.eval()
    pairs = _conv_bn_pairs(net)
    order = []
    hooks = [c.register_forward_hook(lambda mod, i, o: order.append(mod)) for c in pairs]
    with torch.no_grad():
        net(torch.zeros(1, 3, *probe_hw))
    for h in hooks:
        h.remove()
    if len(order) != len(nodes):
        raise SystemExit(f"train: {path} does not fit this network ({len(nodes)} convolutions, expected {len(order)})")
    folded = {}
    with torch.no_grad():
        for conv, node in zip(order, nodes):
            w = weights[node.input[1]]
            b = weights[node.input[2]] if len(node.input) > 2 else np.zeros(w.shape[0], np.float32)
            if tuple(w.shape) != tuple(conv.weight.shape):
                raise SystemExit(f"train: {path}: convolution {node.name} has weights {w.shape}, "
                                 f"expected {tuple(conv.weight.shape)}")
            conv.weight.copy_(torch.from_numpy(np.array(w)))
            bn = pairs[conv]
            if bn is None:
                conv.bias.copy_(torch.from_numpy(np.array(b)))
                continue
            folded[conv] = torch.from_numpy(np.array(b))
            bn.running_mean.zero_(), bn.running_var.fill_(1.0)
            bn.weight.fill_(math.sqrt(1.0 + bn.eps)), bn.bias.copy_(folded[conv])
        for name, buf in net.named_buffers():
            if f"net.{name}" in weights and not name.endswith(("running_mean", "running_var", "num_batches_tracked")):
                buf.copy_(torch.from_numpy(np.array(weights[f"net.{name}"])))
        # Running statistics of each convolution's output (eval mode: the exported function).
        sums = {c: [0.0, 0.0, 0] for c in folded}

        def record(mod, inp, out):
            s = sums[mod]
            s[0] = s[0] + out.sum(dim=(0, 2, 3))
            s[1] = s[1] + (out ** 2).sum(dim=(0, 2, 3))
            s[2] += out.numel() // out.shape[1]
        hooks = [c.register_forward_hook(record) for c in folded]
        for x in batches:
            net(x)
        for h in hooks:
            h.remove()
        for conv, b in folded.items():
            s0, s1, n = sums[conv]
            m = s0 / n
            v = (s1 / n - m ** 2).clamp(min=1e-6)
            bn = pairs[conv]
            bn.running_mean.copy_(m), bn.running_var.copy_(v)
            bn.weight.copy_(torch.sqrt(v + bn.eps)), bn.bias.copy_(m + b)
        # The recovered net must be the exported function: checked under onnxruntime.
        import onnxruntime as ort
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        shape = [v if isinstance(v, int) else INPUT for v in sess.get_inputs()[0].shape]  # dynamic axes: 320
        x = torch.rand(*shape, generator=torch.Generator().manual_seed(0))
        dep = Exported.wrap(net, flip=flip, size=size, scales=scales,
                            peaks=meta.get("vat_peaks") != "every cell",
                            stride=int(meta.get("vat_stride", STRIDE))).eval()
        worst, _, ties, _ = onnxruntime_gap(dep, sess, x)
        if worst > 1e-4 or ties:
            raise SystemExit(f"train: the net recovered from {path} differs from it under onnxruntime "
                             f"(scores by {worst:.1e}, {ties} peaks)")
    return net


# ----------------------------------------------------------------------------- data

def _undistort_sample(img, mask, meta, und):
    """Undistort a fisheye training view with vat.undistort's default and take exact boxes
    from the remapped owner mask."""
    m1, m2 = und.maps
    img = cv2.remap(img, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    mask = cv2.remap(mask, m1, m2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=255)
    boxes, ignore = [], []
    keep = set(meta["keep_owners"])
    for k in np.unique(mask):
        if k == 255:
            continue
        ys, xs = np.nonzero(mask == k)
        b = [xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]
        (boxes if k in keep and len(xs) >= 150 * meta["scale"] ** 2 else ignore).append(b)
    return img, np.array(boxes, np.float32).reshape(-1, 4), np.array(ignore, np.float32).reshape(-1, 4)


class Samples:
    """Training samples: (image BGR uint8, container boxes xyxy, ignore boxes xyxy, base scale),
    where ``base scale`` maps the image to the detector's 640 letterbox."""

    def __init__(self, cache: Path, photos: list[Path], undistort_prob: float, input_size: int = INPUT):
        self.input_size = input_size
        self.sim = sorted((cache / "sim").glob("*.json"))
        self.photos = photos
        self.undistort_prob = undistort_prob
        self._und = {}

    def sim_sample(self, i, rng):
        meta = json.loads(self.sim[i].read_text())
        img = cv2.imread(str(self.sim[i].with_suffix(".jpg")))
        if rng.random() < self.undistort_prob:
            from vat.undistort import undistorter
            key = (meta["camera"], meta["scale"])
            if key not in self._und:
                self._und[key] = undistorter(spot_cam_rig(meta["scale"])[meta["camera"]].camera)
            mask = cv2.imread(str(self.sim[i].with_suffix(".png")), cv2.IMREAD_GRAYSCALE)
            img, boxes, ignore = _undistort_sample(img, mask, meta, self._und[key])
        else:
            boxes = np.array(meta["boxes"], np.float32).reshape(-1, 4)
            ignore = np.array(meta["ignore"], np.float32).reshape(-1, 4)
        return img, boxes, ignore, self.input_size / max(img.shape[:2])

    def photo_sample(self, i, rng):
        p = self.photos[i]
        img = cv2.imread(str(p))
        boxes, _ = photo_boxes(p)
        return img, boxes, np.zeros((0, 4), np.float32), self.input_size / max(img.shape[:2])


def to_input(img) -> np.ndarray:
    """A BGR uint8 image as the network's input: RGB 0..1, channels first."""
    return img[:, :, ::-1].transpose(2, 0, 1).astype(np.float32) / 255.0


def augment(img, boxes, ignore, base_scale, rng, crop=(CROP, CROP), jitter=(0.55, 1.5)):
    """Scale jitter around the 640-letterbox scale, random crop (grey padding), flip,
    colour jitter (any hue), blur, noise.  Boxes cut by the crop to under 30 % of their
    area become ignore regions."""
    s = base_scale * float(np.exp(rng.uniform(np.log(jitter[0]), np.log(jitter[1]))))
    cw, ch = crop
    h, w = img.shape[:2]
    nw, nh = max(8, int(round(w * s))), max(8, int(round(h * s)))
    img = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    sx, sy = nw / w, nh / h
    boxes = boxes * np.array([sx, sy, sx, sy], np.float32)
    ignore = ignore * np.array([sx, sy, sx, sy], np.float32)
    ox = int(rng.integers(min(0, nw - cw), max(0, nw - cw) + 1))
    oy = int(rng.integers(min(0, nh - ch), max(0, nh - ch) + 1))
    canvas = np.full((ch, cw, 3), PAD_VALUE, np.uint8)
    x0, y0 = max(ox, 0), max(oy, 0)
    x1, y1 = min(ox + cw, nw), min(oy + ch, nh)
    canvas[y0 - oy:y1 - oy, x0 - ox:x1 - ox] = img[y0:y1, x0:x1]
    off = np.array([ox, oy, ox, oy], np.float32)
    boxes, ignore = boxes - off, ignore - off
    lim = np.array([cw, ch, cw, ch], np.float32)
    clipped = np.clip(boxes, 0, lim)
    area = np.maximum(boxes[:, 2] - boxes[:, 0], 1e-3) * np.maximum(boxes[:, 3] - boxes[:, 1], 1e-3)
    carea = np.maximum(clipped[:, 2] - clipped[:, 0], 0) * np.maximum(clipped[:, 3] - clipped[:, 1], 0)
    good = (carea >= 0.3 * area) & (clipped[:, 2] - clipped[:, 0] >= 2) & (clipped[:, 3] - clipped[:, 1] >= 2)
    ignore = np.concatenate([np.clip(ignore, 0, lim), clipped[~good & (carea > 0)]])
    boxes = clipped[good]
    if rng.random() < 0.5:
        canvas = canvas[:, ::-1].copy()
        boxes = np.stack([cw - boxes[:, 2], boxes[:, 1], cw - boxes[:, 0], boxes[:, 3]], 1)
        ignore = np.stack([cw - ignore[:, 2], ignore[:, 1], cw - ignore[:, 0], ignore[:, 3]], 1)
    # Colour: containers come in any colour, so hue moves freely.
    hsv = cv2.cvtColor(canvas, cv2.COLOR_BGR2HSV).astype(np.int16)
    if rng.random() < 0.8:
        hsv[..., 0] = (hsv[..., 0] + int(rng.integers(0, 180))) % 180
    hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.5, 1.5), 0, 255)
    hsv[..., 2] = np.clip(hsv[..., 2] * rng.uniform(0.6, 1.4) + rng.uniform(-20, 20), 0, 255)
    canvas = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR)
    if rng.random() < 0.1:
        canvas = cv2.cvtColor(cv2.cvtColor(canvas, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    if rng.random() < 0.3:
        canvas = cv2.GaussianBlur(canvas, (0, 0), rng.uniform(0.4, 1.3))
    if rng.random() < 0.3:
        canvas = np.clip(canvas + rng.normal(0, rng.uniform(2, 8), canvas.shape), 0, 255).astype(np.uint8)
    return canvas, boxes.astype(np.float32), ignore.astype(np.float32)


def targets(boxes, ignore, size, alpha=0.54, beta=0.54, stride=STRIDE):
    """TTFNet targets on the heat map's grid (stride 8 unless told) for a training image of
    ``size`` (width, height): Gaussian heat map (1, h, w), ignore mask, box targets (4, h, w)
    x0 y0 x1 y1 and regression weights (h, w)."""
    w, h = size[0] // stride, size[1] // stride
    heat = np.zeros((h, w), np.float32)
    reg = np.zeros((4, h, w), np.float32)
    regw = np.zeros((h, w), np.float32)
    ign = np.zeros((h, w), np.float32)
    for b in ignore:
        c0, r0 = int(max(b[0] // stride, 0)), int(max(b[1] // stride, 0))
        c1, r1 = int(min(np.ceil(b[2] / stride), w)), int(min(np.ceil(b[3] / stride), h))
        ign[r0:r1, c0:c1] = 1
    order = np.argsort(-(boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]))
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    for k in order:
        x0, y0, x1, y1 = boxes[k]
        bw, bh = max(x1 - x0, 1.0), max(y1 - y0, 1.0)
        cx, cy = (x0 + x1) / 2 / stride, (y0 + y1) / 2 / stride
        ci, cj = min(int(cy), h - 1), min(int(cx), w - 1)
        sx, sy = max(alpha * bw / 6 / stride, 0.4), max(alpha * bh / 6 / stride, 0.4)
        g = np.exp(-((xs - cj) ** 2 / (2 * sx ** 2) + (ys - ci) ** 2 / (2 * sy ** 2)))
        heat = np.maximum(heat, g)
        ign[max(ci - 1, 0):ci + 2, max(cj - 1, 0):cj + 2] = 0
        # Regression area: the centre part of the box, weighted by a (narrower) Gaussian.
        bx, by = max(beta * bw / 6 / stride, 0.4), max(beta * bh / 6 / stride, 0.4)
        gb = np.exp(-((xs - cj) ** 2 / (2 * bx ** 2) + (ys - ci) ** 2 / (2 * by ** 2)))
        inside = (np.abs(xs - cj) <= max(beta * bw / 2 / stride, 0.5)) & (np.abs(ys - ci) <= max(beta * bh / 2 / stride, 0.5))
        gb = np.where(inside, gb, 0)
        gb[ci, cj] = max(gb[ci, cj], 1.0)
        sel = gb > 0
        reg[:, sel] = np.array([x0, y0, x1, y1], np.float32)[:, None]
        regw[sel] = gb[sel] / gb.sum() * np.log(max(bw * bh, 2.0))
    return heat[None], ign[None], reg, regw


def losses(heat_logit, dist, heat_t, ign, reg_t, regw, torch, stride=STRIDE):
    p = torch.sigmoid(heat_logit).clamp(1e-4, 1 - 1e-4)
    pos = (heat_t >= 1.0 - 1e-6).float()
    neg = (1 - pos) * (1 - ign)
    pos_l = -torch.log(p) * (1 - p) ** 2 * pos
    neg_l = -torch.log(1 - p) * p ** 2 * (1 - heat_t) ** 4 * neg
    n_pos = pos.sum().clamp(min=1.0)
    l_heat = (pos_l.sum() + neg_l.sum()) / n_pos
    B, _, h, w = dist.shape
    gy, gx = grid_points(h, w, torch, stride)
    px0, py0 = gx - dist[:, 0], gy - dist[:, 1]
    px1, py1 = gx + dist[:, 2], gy + dist[:, 3]
    tx0, ty0, tx1, ty1 = reg_t[:, 0], reg_t[:, 1], reg_t[:, 2], reg_t[:, 3]
    m = regw > 0
    if m.any():
        ix0, iy0 = torch.max(px0, tx0), torch.max(py0, ty0)
        ix1, iy1 = torch.min(px1, tx1), torch.min(py1, ty1)
        inter = (ix1 - ix0).clamp(min=0) * (iy1 - iy0).clamp(min=0)
        ap = (px1 - px0) * (py1 - py0)
        at = (tx1 - tx0) * (ty1 - ty0)
        union = ap + at - inter + 1e-6
        ex0, ey0 = torch.min(px0, tx0), torch.min(py0, ty0)
        ex1, ey1 = torch.max(px1, tx1), torch.max(py1, ty1)
        enc = (ex1 - ex0) * (ey1 - ey0) + 1e-6
        giou = inter / union - (enc - union) / enc
        l_box = ((1 - giou) * regw)[m].sum() / (regw.sum() + 1e-4)
    else:
        l_box = dist.sum() * 0
    return l_heat, l_box


def cmd_train(a):
    import torch
    torch.manual_seed(SEED)
    torch.set_num_threads(a.threads)
    cache = Path(a.cache)
    train_names, held = training_split(Path(a.photos))
    photos = [Path(a.photos) / n for n in train_names]
    data = Samples(cache, photos, a.undistort_prob, a.input)
    print(f"train: {len(data.sim)} simulated views, {len(photos)} real photos "
          f"(held out: {len(held)}, every 5th by sorted name)", flush=True)
    rng = np.random.default_rng(SEED)
    if a.init.endswith(".onnx"):  # the shipped model: weights recovered, BatchNorm re-measured
        calib = []
        for _ in range(8):
            imgs = [augment(*data.sim_sample(int(rng.integers(len(data.sim))), rng), rng, crop=SIM_CANVAS,
                            jitter=(0.7, 1.4))[0] for _ in range(16)]
            calib.append(torch.from_numpy(np.stack([to_input(im) for im in imgs])))
        net = net_from_onnx(a.init, calib)
        print(f"train: starting from {a.init} (weights recovered from the export, "
              f"BatchNorm statistics measured on {16 * len(calib)} views)", flush=True)
    else:
        net = build_model()
        if a.init:
            net.load_state_dict(torch.load(a.init, map_location="cpu")["model"])
            print(f"train: starting from {a.init}", flush=True)
    n_params = sum(p.numel() for p in net.parameters())
    print(f"train: ContainerNet, {n_params / 1e6:.2f} M parameters", flush=True)
    opt = torch.optim.AdamW(net.parameters(), lr=a.lr, weight_decay=1e-4)
    sim_canvas, photo_canvas = frame_canvas(a.input), (a.input, a.input)  # whole frames; photos square
    budget = a.minutes * 60
    t0 = time.time()
    step, seen = 0, 0
    log_l = []
    ckpt = cache / f"{a.name}.pt"
    net.train()
    while True:
        el = time.time() - t0
        frac = min(el / budget, 1.0) if budget > 0 else 1.0  # --minutes 0: save the start point
        if frac >= 1.0:
            break
        # Warm-up then cosine decay over the time budget (the schedule follows wall time).
        lr = a.lr * min(1.0, (step + 1) / a.warmup) * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * frac)))
        for g in opt.param_groups:
            g["lr"] = lr
        imgs, hts, igs, rts, rws = [], [], [], [], []
        photo_batch = bool(photos) and rng.random() < a.photo_frac
        if a.crop:  # stage 1: square crops of the letterboxed scale
            canvas, bsz, jitter = (a.crop, a.crop), a.batch, (0.55, 1.5)
        else:  # whole frames
            canvas = photo_canvas if photo_batch else sim_canvas
            bsz = a.batch if photo_batch else int(a.batch * photo_canvas[1] / sim_canvas[1])
            jitter = (0.7, 1.4)
        for _ in range(bsz):
            if photo_batch:
                s = data.photo_sample(int(rng.integers(len(photos))), rng)
            else:
                s = data.sim_sample(int(rng.integers(len(data.sim))), rng)
            img, boxes, ignore = augment(*s, rng, crop=canvas, jitter=jitter)
            ht, ig, rt, rw = targets(boxes, ignore, canvas)
            imgs.append(to_input(img))
            hts.append(ht), igs.append(ig), rts.append(rt), rws.append(rw)
        x = torch.from_numpy(np.stack(imgs))
        heat, dist = net(x)
        l_heat, l_box = losses(heat, dist, torch.from_numpy(np.stack(hts)), torch.from_numpy(np.stack(igs)),
                               torch.from_numpy(np.stack(rts)), torch.from_numpy(np.stack(rws)), torch)
        loss = l_heat + a.box_weight * l_box
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
        opt.step()
        step += 1
        seen += bsz
        log_l.append((l_heat.item(), l_box.item()))
        if step % 25 == 0:
            lh, lb = np.mean(log_l, axis=0)
            log_l = []
            print(f"train: step {step}, {seen} samples, {seen / (time.time() - t0):.1f} img/s, lr {lr:.2e}, "
                  f"heat {lh:.3f}, giou {lb:.3f}, {(time.time() - t0) / 60:.1f} min", flush=True)
        if step % 100 == 0:
            n_before = len(data.sim)
            data.sim = sorted((cache / "sim").glob("*.json"))  # views rendered meanwhile join in
            if len(data.sim) != n_before:
                print(f"train: {len(data.sim)} simulated views now", flush=True)
        if step % 200 == 0:
            torch.save({"model": net.state_dict(), "step": step, "seen": seen}, ckpt)
    info = {"init": a.init, "input": a.input, "crop": a.crop, "steps": step, "samples": seen,
            "minutes": (time.time() - t0) / 60, "batch": a.batch,
            "sim_views": len(data.sim), "photos_train": len(photos), "photos_held_out": len(held),
            "params": n_params, "lr": a.lr, "photo_frac": a.photo_frac, "undistort_prob": a.undistort_prob,
            "seed": SEED}
    torch.save({"model": net.state_dict(), "step": step, "seen": seen, "info": info}, ckpt)
    (cache / f"{a.name}_info.json").write_text(json.dumps(info, indent=1))
    print(f"train: done, {step} steps, {seen} samples in {info['minutes']:.1f} min -> {ckpt}", flush=True)


def save_with_metadata(tmp: Path, out: Path, meta: dict) -> None:
    """The exported graph at ``tmp`` gets ``meta`` as ONNX metadata (what vat.detect reads:
    ``vat_layout``, ``vat_container_class``, ``names``, ...), is checked, and replaces ``out``."""
    import onnx
    m = onnx.load(str(tmp))
    for k, v in meta.items():
        e = m.metadata_props.add()
        e.key, e.value = k, v
    onnx.checker.check_model(m)
    onnx.save(m, str(tmp))
    os.replace(tmp, out)


def cmd_export(a):
    import torch
    import onnxruntime as ort
    cache = Path(a.cache)
    ck = torch.load(cache / f"{a.name}.pt", map_location="cpu")
    net = build_model()
    net.load_state_dict(ck["model"])
    net.eval()
    size = a.size
    scales = [int(v) for v in a.scales.split(",")] if a.scales else []
    if scales and (not size or any(s % 64 or not 64 <= s < size for s in scales)):
        raise SystemExit("export: --scales needs a fixed --size and smaller multiples of 64")
    dep = Exported.wrap(net, flip=a.flip, size=size, scales=scales).eval()
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    x = torch.rand(1, 3, size or 640, size or 640, generator=torch.Generator().manual_seed(0))
    tmp = out.with_suffix(".tmp.onnx")
    torch.onnx.export(dep, (x,), str(tmp), input_names=["images"], output_names=["output0"], opset_version=17,
                      dynamic_axes=None if size else {"images": {2: "height", 3: "width"}, "output0": {2: "anchors"}},
                      dynamo=False)
    # (dynamo=False: the TorchScript exporter gives one plain graph; fixed input size unless --size 0.)
    save_with_metadata(tmp, out, {
        "vat_layout": "yolo", "vat_container_class": "0", "vat_input_size": str(size or "dynamic"), "vat_stride": str(STRIDE),
        "vat_flip_average": str(int(a.flip)), **({"vat_scales": ",".join(map(str, [size] + scales))} if scales else {}),
        "names": "{0: 'container'}", "description": "vat ContainerNet container detector (tools/train_detector.py)"})
    sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    worst_score = worst_box = 0.0
    flips = cells = 0
    for k, hw in enumerate([(size, size)] if size else [(640, 640), (352, 640)]):
        xi = torch.rand(1, 3, *hw, generator=torch.Generator().manual_seed(k + 1))
        score, box, f, c = onnxruntime_gap(dep, sess, xi)
        worst_score, worst_box, flips, cells = max(worst_score, score), max(worst_box, box), flips + f, cells + c
    worst = max(worst_score, worst_box)
    print(f"export: {out} ({out.stat().st_size / 1e6:.2f} MB), onnxruntime vs torch: scores within {worst_score:.1e}, "
          f"boxes within {worst_box:.1e} (relative), {flips} of {cells} peak cells tie-broken differently")
    if worst > 1e-4 or flips > 0.001 * cells:
        raise SystemExit("export: onnxruntime does not match torch within 1e-4")
    (cache / "export_check.json").write_text(json.dumps({"score_max_abs_diff": worst_score, "box_max_rel_diff": worst_box,
                                                          "peak_flips": flips, "cells": cells, "bytes": out.stat().st_size}))


# ----------------------------------------------------------------------------- main

def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render")
    r.add_argument("--cache", default="/tmp/vat_det_cache")
    r.add_argument("--scenes", type=int, default=160)
    r.add_argument("--first", type=int, default=0)
    r.add_argument("--views", type=int, default=10)
    r.add_argument("--scale", type=float, default=0.4)
    r.add_argument("--workers", type=int, default=1)
    r.add_argument("--layout", choices=["random", "packed", "distractors"], default="random",
                   help="random yards, packed yards (tight rows along a lane, views from the lane), or random yards "
                        "with more container-sized boxes that are not containers, the views mostly aimed at them")
    t = sub.add_parser("train")
    t.add_argument("--cache", default="/tmp/vat_det_cache")
    t.add_argument("--photos", default=str(PHOTOS))
    t.add_argument("--minutes", type=float, default=40.0,
                   help="wall-time budget; 0 saves the start point (with --init X.onnx: the export as a checkpoint)")
    t.add_argument("--batch", type=int, default=16)
    t.add_argument("--lr", type=float, default=3e-3)
    t.add_argument("--photo-frac", type=float, default=0.3)
    t.add_argument("--undistort-prob", type=float, default=0.3)
    t.add_argument("--box-weight", type=float, default=5.0)
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--name", default="ckpt", help="checkpoint name in the cache folder")
    t.add_argument("--init", default="", help="start from this checkpoint (.pt), or from an exported model (.onnx, e.g. the shipped one)")
    t.add_argument("--warmup", type=int, default=200)
    t.add_argument("--input", type=int, default=INPUT, help="letterbox scale the samples are drawn at (stage 1: 640)")
    t.add_argument("--crop", type=int, default=0, help="square crops of this size (stage 1: 352); 0: whole frames")
    e = sub.add_parser("export")
    e.add_argument("--cache", default="/tmp/vat_det_cache")
    e.add_argument("--out", default=str(ROOT / "vat" / "models" / "container_detector.onnx"))
    e.add_argument("--name", default="ckpt")
    e.add_argument("--size", type=int, default=INPUT, help="fixed square input (0: dynamic height and width)")
    e.add_argument("--flip", action="store_true", help="average the image's and its mirror's outputs (twice the time)")
    e.add_argument("--scales", default="", help="also run the image at these smaller sizes (e.g. 384,320) and "
                                                 "average the outputs on the input's grid (multi-scale testing)")
    a = ap.parse_args(argv)
    {"render": cmd_render, "train": cmd_train, "export": cmd_export}[a.cmd](a)


if __name__ == "__main__":
    main()
