"""Import a Strecha multi-view set (fountain-P11, Herz-Jesus-P8, ...) as a vat workspace, so
the reconstruction stage runs on real photographs with true poses.

A Strecha scene folder holds ``images/NNNN.jpg`` (already undistorted) and, per image,
``gt_dense_cameras/NNNN.jpg.camera``::

    K (3 lines)
    0 0 0
    R (3 lines, camera-to-world rotation)
    t (1 line, the camera centre in metres)
    W H

World-to-camera is (R^T, -R^T t).  The workspace gets one PINHOLE rig camera ``c0`` with
``T_body_camera`` = identity, one frame per image with ``T_vision_body`` = camera-to-world
(R, t), and a whole-image "track" (id 1, one box per image covering it) in
``tracks/c0.txt``: the reconstruction then runs whole-image SIFT, matches each image with
its neighbours in the set's order, and triangulates with the true poses.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from .errors import VatError
from .geometry import PinholeCamera, is_rotation, make_T
from .io import atomic_dir
from .mot import write_mot
from .survey import Frame, RigCamera, write_frames, write_rig
from .workspace import Workspace


def read_strecha_camera(path) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, int]]:
    """(K 3x3, R camera-to-world 3x3, t camera centre (3,), (W, H)) of one ``.camera`` file."""
    path = Path(path)
    try:
        rows = [l.split() for l in path.read_text().splitlines() if l.strip()]
        vals = [[float(v) for v in r] for r in rows]
    except (OSError, ValueError) as e:
        raise VatError(path, f"cannot read Strecha camera file ({e})") from None
    if len(vals) < 9 or any(len(r) != 3 for r in vals[:8]) or len(vals[8]) != 2:
        raise VatError(path, "expected 3 lines K, a line '0 0 0', 3 lines R, 1 line t and 'W H'")
    K = np.array(vals[0:3])
    R = np.array(vals[4:7])
    t = np.array(vals[7])
    W, H = int(vals[8][0]), int(vals[8][1])
    if not is_rotation(R, tol=1e-4):
        raise VatError(path, "R is not a rotation matrix")
    # re-orthonormalise the 6-digit rotation so the survey's quaternions are exact
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    return K, R, t, (W, H)


def import_strecha(scene_dir, workspace, scale: float = 1.0, log=print) -> dict:
    """Writes ``WORKSPACE/survey`` (rig.yaml, frames.csv, images/c0/) and
    ``WORKSPACE/tracks/c0.txt`` from a Strecha scene folder.

    in:  scene_dir with ``images/`` and ``gt_dense_cameras/``; scale: image scale
         (1.0 links the original JPEGs; < 1 writes resized copies, intrinsics scaled).
    out: summary dict {"images", "width", "height", "fx", "survey", "tracks"}.
    """
    import cv2
    scene = Path(scene_dir)
    img_dir, cam_dir = scene / "images", scene / "gt_dense_cameras"
    if not img_dir.is_dir() or not cam_dir.is_dir():
        raise VatError(scene, "not a Strecha scene (expected images/ and gt_dense_cameras/)")
    if not 0 < scale <= 1:
        raise VatError("scale", f"must be in (0, 1], got {scale}")
    names = sorted(p.name for p in img_dir.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if not names:
        raise VatError(img_dir, "no images")
    cams = []
    for n in names:
        cp = cam_dir / f"{n}.camera"
        if not cp.is_file():
            raise VatError(cp, f"camera file for image {n} not found")
        cams.append(read_strecha_camera(cp))
    K0, _, _, (W, H) = cams[0]
    for n, (K, _, _, size) in zip(names, cams):
        if size != (W, H) or np.abs(K - K0).max() > 0.5:
            raise VatError(cam_dir / f"{n}.camera", "intrinsics or image size differ from the first image's; "
                           "a vat rig camera has one calibration")
    if abs(K0[0, 1]) > 1e-6:
        raise VatError(cam_dir / f"{names[0]}.camera", "skewed K is not supported by PINHOLE")
    cam = PinholeCamera(W, H, K0[0, 0], K0[1, 1], K0[0, 2], K0[1, 2])
    if scale < 1:
        cam = cam.scaled(scale)
    ws = Path(workspace)
    frames = []
    with atomic_dir(Workspace(ws).survey) as tmp:
        (tmp / "images" / "c0").mkdir(parents=True)
        for i, (n, (K, R, t, _)) in enumerate(zip(names, cams)):
            src = img_dir / n
            rel = f"images/c0/{Path(n).stem}.jpg" if scale < 1 else f"images/c0/{n}"
            dst = tmp / rel
            if scale < 1:
                img = cv2.imread(str(src), cv2.IMREAD_COLOR)
                if img is None:
                    raise VatError(src, "cannot be read as an image")
                img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
                cv2.imwrite(str(dst), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
            else:
                try:
                    os.symlink(src.resolve(), dst)
                except OSError:
                    shutil.copyfile(src, dst)
            frames.append(Frame(i, float(i), make_T(R, t), {"c0": rel}))
        # the poses are the set's ground truth (laser scan): exact, bundle adjustment keeps them
        # the full-size images are links to the set's own files: the rig says so
        write_rig(tmp / "rig.yaml", {"c0": RigCamera("c0", cam, np.eye(4))}, pose_sigma_m=0.0,
                  allow_outside_images=scale >= 1)
        write_frames(tmp / "frames.csv", frames, camera_names=("c0",))
    rows = [[i + 1, 1, 0, 0, cam.width, cam.height, 1, -1, -1, -1] for i in range(len(frames))]
    write_mot(Workspace(ws).tracks_file("c0"), rows)
    log(f"import strecha: {len(frames)} images {cam.width}x{cam.height} (scale {scale:g}) from {scene} -> {ws}")
    return {"images": len(frames), "width": cam.width, "height": cam.height, "fx": cam.fx,
            "survey": str(Workspace(ws).survey), "tracks": str(Workspace(ws).tracks_file("c0"))}
