"""``vat simulate SCENE.yaml WORKSPACE``: a survey of a simulated yard, with exact truth.

Writes ``WORKSPACE/survey/`` (the same format a real Spot survey is written in, see
:mod:`vat.survey`) and ``WORKSPACE/truth/``:

* ``containers.json``  id, colour, code, tag, size class and size, centre, yaw, 3D corners, footprint
* ``tags.json``        each tag's ID, container, face, centre and corners in ``vision``, T_vision_tag
* ``boxes.json``       COCO: per image the visible box of each container shown at least 20 %
                       (the thesis' VOC rule), with its visible fraction and track id
* ``mot/cN.txt``       per-camera MOTChallenge ground-truth tracks, one identity per container
* ``rig.yaml``, ``frames.csv``  the exact rig and poses (the survey's may carry noise)
* ``scene.yaml``       the scene the survey was made from (for ``--random SEED``: the drawn
                       scene, which ``vat simulate truth/scene.yaml WS2`` renders again)
"""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from ..errors import VatError
from ..geometry import box_corners, footprint, invert_T, make_T, quat_t_from_T, rot_z
from ..io import write_json
from ..parallel import Workers, chunks, default_workers
from ..survey import CAMERA_NAMES, Frame, image_id, write_frames, write_rig
from .render import Box, Tag, World, lighting_for, render
from .route import capture_times, noisy_poses, noisy_rig, plan_trajectory, spot_cam_rig
from .random_yard import random_scene, write_scene_yaml
from .scene import Scene, load_scene, parse_scene
from .textures import backdrop, container_textures, generic_texture, ground_textures, tag_bitmap

MIN_VISIBLE_FRACTION = 0.20  # thesis / PASCAL VOC: label only if at least 20 % is visible
FACE_OF = {"left": "+y", "right": "-y", "door": "-x", "front": "+x"}


def _offset(center, yaw, dx, dy):
    c, s = np.cos(yaw), np.sin(yaw)
    return (center[0] + c * dx - s * dy, center[1] + s * dx + c * dy)


def build_world(scene: Scene) -> World:
    rng = np.random.default_rng(scene.seed + 101)
    boxes = []
    for k, c in enumerate(scene.containers):
        L, W, H = c.size
        tex = container_textures(c, rng)
        tags = []
        if c.tag:
            face = FACE_OF[c.tag.face]
            width = L if face in ("+y", "-y") else W
            tags.append(Tag(face, width / 2 + c.tag.offset, H - c.tag.height, c.tag.size, tag_bitmap(c.tag.id)))
        boxes.append(Box(c.center, c.z0, (L, W, H), c.yaw, tex, tex["+z"], owner=k, specular=0.6, tags=tags))
    for o in scene.occluders:
        if o.type == "car":
            paint = generic_texture(o.color, rng, "paint")
            glass = generic_texture((30, 34, 40), rng, "glass")
            rubber = generic_texture((20, 20, 20), rng, "rubber")
            boxes.append(Box(o.center, 0.30, (4.4, 1.8, 0.72), o.yaw, {}, paint, specular=0.9))
            boxes.append(Box(_offset(o.center, o.yaw, -0.25, 0), 1.02, (2.3, 1.62, 0.46), o.yaw, {"+z": paint}, glass,
                             specular=1.0))
            for dx in (-1.35, 1.35):
                for dy in (-0.78, 0.78):
                    boxes.append(Box(_offset(o.center, o.yaw, dx, dy), 0.0, (0.66, 0.24, 0.62), o.yaw, {}, rubber))
        elif o.type == "pallet":
            wood = generic_texture(o.color, rng, "wood")
            card = generic_texture((170, 140, 100), rng, "cardboard")
            boxes.append(Box(o.center, 0.0, (1.2, 1.0, 0.14), o.yaw, {}, wood))
            boxes.append(Box(o.center, 0.14, (1.1, 0.9, 1.0), o.yaw, {}, card))
        elif o.type == "scaffolding":
            steel = generic_texture(o.color, rng, "steel")
            wood = generic_texture((150, 110, 70), rng, "wood")
            t = 0.05
            for dx in (-1.5, 0.0, 1.5):
                for dy in (-0.6, 0.6):
                    boxes.append(Box(_offset(o.center, o.yaw, dx, dy), 0.0, (t, t, 4.0), o.yaw, {}, steel, specular=0.5))
            for z in (0.2, 2.0, 3.9):
                for dy in (-0.6, 0.6):
                    boxes.append(Box(_offset(o.center, o.yaw, 0, dy), z, (3.0 + t, t, t), o.yaw, {}, steel, specular=0.5))
            for z in (2.0, 3.9):
                for dx in (-1.5, 0.0, 1.5):
                    boxes.append(Box(_offset(o.center, o.yaw, dx, 0), z, (t, 1.2, t), o.yaw, {}, steel, specular=0.5))
            boxes.append(Box(o.center, 2.05, (3.0, 1.2, 0.04), o.yaw, {}, wood))
        else:
            boxes.append(Box(o.center, 0.0, o.size, o.yaw, {}, generic_texture(o.color, rng, "steel"), specular=0.3))
    centre = scene.route.mean(axis=0)
    return World(boxes, ground_textures(rng, scene.ground), backdrop(rng, centre), lighting_for(scene.weather, scene.sun_azimuth,
                                                                                  scene.sun_elevation),
                 len(scene.containers))


def _render_chunk(world, rig, seed, tmp, tasks):
    """Render and write one chunk of images (a Dask task): ``tasks`` are (frame index,
    camera, T_yard_body, image path under ``tmp/survey``); returns (frame index, camera,
    owner pixel stats, visible fractions) per image.  Each image's noise comes from its own
    seed, so the images are the same whichever worker renders them, in whatever order."""
    from ..parallel import worker_cache
    out = []
    for fi, cam, T_yard_body, rel in tasks:
        rc = rig[cam]
        key = (cam, repr(rc.camera))
        rays = worker_cache(("simulate-rays",) + key, rc.camera.pixel_rays)
        rays_ext = worker_cache(("simulate-rays-ext",) + key, lambda: _extended_rays(rc.camera))
        T_vision_camera = T_yard_body @ rc.T_body_camera
        rng = np.random.default_rng([seed, fi, CAMERA_NAMES.index(cam)])
        img, owner, stats = render(world, rc.camera, rays, T_vision_camera, rng)
        trunc = _truncation(world, rc.camera, rays_ext, T_vision_camera)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])
        (Path(tmp) / "survey" / rel).write_bytes(buf.tobytes())
        out.append((fi, cam, stats, trunc))
    return out


def _extended_rays(camera):
    """Rays on a coarse grid reaching half an image beyond each border: they see the parts
    of a container cut off by the image edge, for the visible fraction."""
    step = max(4, int(camera.width / 240))
    us = np.arange(-camera.width / 2, camera.width * 1.5, step)
    vs = np.arange(-camera.height / 2, camera.height * 1.5, step)
    U, V = np.meshgrid(us, vs)
    rays = camera.unproject(np.stack([U.ravel(), V.ravel()], axis=1))
    inside = (U >= 0) & (U < camera.width) & (V >= 0) & (V < camera.height)
    ok = np.isfinite(rays[:, 0])
    return rays[ok].astype(np.float32), inside.ravel()[ok]


def _truncation(world: World, camera, rays_ext, T_vision_camera):
    rays, inside = rays_ext
    D = rays @ T_vision_camera[:3, :3].T.astype(np.float32)
    o = T_vision_camera[:3, 3]
    out = {}
    for box in world.boxes:
        if box.owner < 0:
            continue
        t = box.intersect(o, D)
        hit = np.isfinite(t)
        n = int(hit.sum())
        if n:
            out[box.owner] = float((hit & inside).sum()) / n
    return out


def simulate(scene_path, workspace, overwrite: bool = False, workers: int | None = None, log=print,
             scene_doc: dict | None = None) -> dict:
    """Render the scene's survey into ``workspace``; returns a summary dict.  ``scene_doc``
    (a scene as a mapping, e.g. a random yard) is rendered instead of the file
    ``scene_path`` and written to ``truth/scene.yaml``; ``scene_path`` then only names it."""
    scene = load_scene(scene_path) if scene_doc is None else parse_scene(scene_doc, str(scene_path))
    workspace = Path(workspace)
    if (workspace / "survey").exists() and not overwrite:
        raise VatError(workspace / "survey", "already exists (use --overwrite to replace it)")
    t0 = time.time()
    rng = np.random.default_rng(scene.seed)
    rig = spot_cam_rig(scene.image_scale, scene.intrinsics)
    traj = plan_trajectory(scene.route, scene.speed, scene.yaw_rate)
    times = capture_times(traj.duration, scene.fps, scene.drop_prob, rng)
    # The yard is drawn in its own frame; the survey (poses and truth) is written in the
    # robot's vision frame, which a later survey may start somewhere else.
    vx, vy, vyaw = scene.vision_frame
    T_vision_yard = invert_T(make_T(rot_z(vyaw), [vx, vy, 0.0]))
    poses_yard = [traj.pose(t) for t in times]
    poses = [T_vision_yard @ T for T in poses_yard]
    walked = np.array([traj.distance_walked(t) for t in times])
    survey_poses = noisy_poses(poses, walked, scene.noise, rng)
    survey_rig = noisy_rig(rig, scene.noise, rng)

    tmp = workspace / ".simulate.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "survey" / "images").mkdir(parents=True)
    (tmp / "truth" / "mot").mkdir(parents=True)
    image_rel = {}
    frames, frames_true = [], []
    for fi, (t, Ts, Tt) in enumerate(zip(times, survey_poses, poses)):
        imgs = {}
        for cam in CAMERA_NAMES:
            if scene.image_drop_prob and rng.random() < scene.image_drop_prob:
                continue
            imgs[cam] = f"images/{cam}/{fi:06d}.jpg"
            image_rel[(fi, cam)] = imgs[cam]
        frames.append(Frame(fi, float(t), Ts, imgs))
        frames_true.append(Frame(fi, float(t), Tt, imgs))
    for cam in CAMERA_NAMES:
        (tmp / "survey" / "images" / cam).mkdir()

    log(f"simulate: scene {scene.name} ({scene.weather}), {len(scene.containers)} containers, "
        f"{len(frames)} frames over {traj.duration:.1f} s, {len(image_rel)} images "
        f"{rig['c2'].camera.width}x{rig['c2'].camera.height}")
    world = build_world(scene)
    tasks = [(fi, cam, poses_yard[fi], image_rel[(fi, cam)]) for fi, cam in sorted(image_rel)]
    # Chunks of a few images (a task's overhead is small beside a render, each worker
    # builds the cameras' rays once): the render work goes to Dask, the world once to
    # every worker.
    parts = chunks(tasks, max(1, len(tasks) // 4))
    n = min(workers or default_workers(), 4)
    pool = Workers.here(log=log) if n <= 1 or len(tasks) <= 1 else Workers(n, log=log)
    try:
        shared = pool.share(world)
        results = [r for part in pool.map(_render_chunk, [(shared, rig, scene.seed, str(tmp), c) for c in parts],
                                          label="simulate", sizes=[len(c) for c in parts], unit="images", final=False)
                   for r in part]
    finally:
        pool.close()

    write_rig(tmp / "survey" / "rig.yaml", survey_rig)
    write_frames(tmp / "survey" / "frames.csv", frames)
    write_rig(tmp / "truth" / "rig.yaml", rig)
    write_frames(tmp / "truth" / "frames.csv", frames_true)
    _write_truth(tmp / "truth", scene, rig, frames_true, results, scene_path, T_vision_yard, scene_doc)

    for sub in ("survey", "truth"):
        dst = workspace / sub
        if dst.exists():
            shutil.rmtree(dst)
        os.replace(tmp / sub, dst)
    shutil.rmtree(tmp)
    dt = time.time() - t0
    log(f"simulate: wrote {workspace}/survey and {workspace}/truth ({len(tasks)} images) in {dt:.1f} s "
        f"({dt / max(len(tasks), 1):.2f} s per image)")
    return {"frames": len(frames), "images": len(tasks), "seconds": dt}


def simulate_random(seed: int, workspace, overwrite: bool = False, workers: int | None = None, log=print,
                    **draw) -> dict:
    """``vat simulate --random SEED WORKSPACE``: draw a whole yard from ``seed``
    (:func:`vat.simulate.random_yard.random_scene`; ``draw`` passes its options) and render
    it; the drawn scene is written to ``truth/scene.yaml``."""
    doc = random_scene(seed, **draw)
    log(f"simulate: random yard {doc['name']}: {len(doc['containers'])} containers, {doc['weather']}, "
        f"image_scale {doc['image_scale']:.4g}")
    return simulate(f"random:{seed}", workspace, overwrite=overwrite, workers=workers, log=log, scene_doc=doc)


def labelled_boxes(stats, trunc, min_px):
    """The containers of one rendered image that get a truth box, by the thesis' VOC rule
    (at least 20 % visible, not tiny): yields (container index, render stats, visible fraction)."""
    for k, st in enumerate(stats):
        if not st["visible"]:
            continue
        frac = st["visible"] / st["unoccluded"] * trunc.get(k, 1.0)
        if frac >= MIN_VISIBLE_FRACTION and st["visible"] >= min_px:
            yield k, st, frac


def view_truncation(world: World, camera, T_vision_camera) -> dict:
    """Per container, the fraction of its silhouette inside the image (for ``labelled_boxes``)."""
    return _truncation(world, camera, _extended_rays(camera), T_vision_camera)


def _write_truth(dst: Path, scene: Scene, rig, frames, results, scene_path, T_vision_yard=None, scene_doc=None):
    T_vy = np.eye(4) if T_vision_yard is None else T_vision_yard
    yaw_off = float(np.arctan2(T_vy[1, 0], T_vy[0, 0]))

    def to_vision(P):
        P = np.asarray(P, float)
        return P @ T_vy[:3, :3].T + T_vy[:3, 3]
    containers = []
    tags = []
    for k, c in enumerate(scene.containers):
        L, W, H = c.size
        ctr = to_vision([c.center[0], c.center[1], c.z0])
        yaw = c.yaw + yaw_off
        corners = box_corners(ctr, (L, W, H), yaw)
        containers.append({
            "id": c.id, "index": k + 1, "color": [int(v) for v in c.color], "code": c.code,
            "tag_id": c.tag.id if c.tag else None, "size_class": c.size_class, "size": [L, W, H],
            "center": [float(ctr[0]), float(ctr[1]), c.z0 + H / 2], "yaw_deg": float(np.degrees(yaw)),
            "corners": corners.round(4).tolist(),
            "footprint": footprint(ctr[:2], L, W, yaw).round(4).tolist()})
        if c.tag:
            t = _tag_truth(c, T_vy)
            tags.append(t)
    write_json(dst / "containers.json", {"containers": containers})
    write_json(dst / "tags.json", {"tag_family": "tag36h11", "tags": tags})
    vx, vy, vyaw = scene.vision_frame
    write_json(dst / "changes.json", {
        "note": "true changes from the base scene, positions in the yard frame; vision_frame is where this "
                "survey's vision frame lies in the yard",
        "vision_frame": {"x": vx, "y": vy, "yaw_deg": float(np.degrees(vyaw))}, "changes": scene.changes})
    if scene_doc is None:
        shutil.copyfile(scene_path, dst / "scene.yaml")
    else:
        write_scene_yaml(dst / "scene.yaml", scene_doc)

    # COCO boxes and MOT tracks.
    by_key = {(fi, cam): (stats, trunc) for fi, cam, stats, trunc in results}
    images, anns = [], []
    mot = {cam: [] for cam in CAMERA_NAMES}
    ann_id = 1
    min_px = 150 * scene.image_scale ** 2
    for fi, cam in sorted(by_key):
        stats, trunc = by_key[(fi, cam)]
        cam_model = rig[cam].camera
        img_id = image_id(fi, cam)
        images.append({"id": img_id, "file_name": frames[fi].images[cam], "width": cam_model.width,
                       "height": cam_model.height, "frame": fi, "camera": cam})
        for k, st, frac in labelled_boxes(stats, trunc, min_px):
            x0, y0, x1, y1 = st["visible_box"]
            anns.append({"id": ann_id, "image_id": img_id, "category_id": 1, "bbox": [x0, y0, x1 - x0, y1 - y0],
                         "area": (x1 - x0) * (y1 - y0), "iscrowd": 0, "track_id": k + 1,
                         "container": scene.containers[k].id, "visibility": round(frac, 4),
                         "visible_pixels": st["visible"], "full_bbox": [st["full_box"][0], st["full_box"][1],
                                                                        st["full_box"][2] - st["full_box"][0],
                                                                        st["full_box"][3] - st["full_box"][1]]})
            ann_id += 1
            mot[cam].append((fi + 1, k + 1, x0, y0, x1 - x0, y1 - y0, 1, 1, round(frac, 4)))
    write_json(dst / "boxes.json", {
        "info": {"description": f"vat simulated survey {scene.name}: visible container boxes (>= 20 % visible)"},
        "images": images, "annotations": anns,
        "categories": [{"id": 1, "name": "container", "supercategory": "asset"}]}, indent=None)
    for cam, rows in mot.items():
        rows.sort()
        (dst / "mot" / f"{cam}.txt").write_text("".join(",".join(str(v) for v in r) + "\n" for r in rows))


def _tag_truth(c, T_vision_yard=None) -> dict:
    """Tag pose in vision, in AprilTag's convention: origin at the tag centre, x to the
    right as seen from outside, y down, z into the container; corners in AprilTag's order
    (bottom-left, bottom-right, top-right, top-left of the upright tag)."""
    L, W, H = c.size
    face = FACE_OF[c.tag.face]
    # Local (container frame) axes of the face seen from outside: right, down, inward.
    right = {"+y": (-1, 0, 0), "-y": (1, 0, 0), "+x": (0, 1, 0), "-x": (0, -1, 0)}[face]
    outward = {"+y": (0, 1, 0), "-y": (0, -1, 0), "+x": (1, 0, 0), "-x": (-1, 0, 0)}[face]
    half = {"+y": W / 2, "-y": W / 2, "+x": L / 2, "-x": L / 2}[face]
    right, outward = np.array(right, float), np.array(outward, float)
    down = np.array([0.0, 0.0, -1.0])
    centre_local = outward * half + right * c.tag.offset + np.array([0, 0, c.tag.height])
    R_local = np.stack([right, down, -outward], axis=1)
    T_vision_container = (np.eye(4) if T_vision_yard is None else T_vision_yard) @ \
        make_T(rot_z(c.yaw), [c.center[0], c.center[1], c.z0])
    T_vision_tag = T_vision_container @ make_T(R_local, centre_local)
    s = c.tag.size / 2
    corners_tag = np.array([[-s, s, 0], [s, s, 0], [s, -s, 0], [-s, -s, 0]])
    corners = corners_tag @ T_vision_tag[:3, :3].T + T_vision_tag[:3, 3]
    q, t = quat_t_from_T(T_vision_tag)
    return {"tag_id": c.tag.id, "container": c.id, "face": c.tag.face, "size": c.tag.size,
            "center": t.round(5).tolist(), "corners": corners.round(5).tolist(),
            "T_vision_tag": {"rotation": q.round(9).tolist(), "translation": t.round(6).tolist()}}
