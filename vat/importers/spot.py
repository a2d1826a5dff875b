"""``vat import spot DIR WORKSPACE``: images saved through the Spot SDK as a survey workspace.

``DIR`` holds serialized ``bosdyn.api.image_pb2`` messages, one per file (any name; hidden
files are skipped): an ``ImageResponse`` each, or a ``GetImageResponse`` holding several
(``tools/spot_capture.py`` records such a folder).  They are read with ``bosdyn-api``'s
protobuf classes:

* the image: ``shot.image`` JPEG (bytes kept as they are) or RAW greyscale / RGB / RGBA
  8-bit (written as PNG); depth and RLE images are refused;
* intrinsics: ``source.pinhole`` -> PINHOLE, ``source.kannala_brandt`` (k1..k4) ->
  OPENCV_FISHEYE (vat's model, the same equidistant polynomial), principal point and focal
  length in pixels as given; ``pinhole_brown_conrady`` is refused;
* poses: from ``shot.transforms_snapshot`` with ``bosdyn.client.frame_helpers.get_a_tform_b``
  (bosdyn-client installs cleanly from PyPI, so the SDK's own walker is used):
  ``vision_tform_body`` (``odom`` with ``--pose-frame odom``) and
  ``body_tform_<frame_name_image_sensor>`` (the image sensor frame has OpenCV axes);
* time: ``shot.acquisition_time`` (the robot's clock), in nanoseconds.

Sources map to c0..c4 as the Spot body cameras ``left``, ``frontleft``, ``frontright``,
``right``, ``back`` (``<name>_fisheye_image``), or as ``--cameras SOURCE...`` lists them;
responses from other sources (depth, hand) and those whose status is not OK are skipped
and counted.  Images are grouped into capture frames by acquisition time (see
:mod:`vat.importers.common`, ``--max-skew``); a frame's pose is the ``vision_tform_body``
of the image whose time is the frame's time, the rig (intrinsics, ``T_body_camera``) comes
from each camera's first image.  The workspace carries the acquisition times
(``frames.csv`` in seconds, ``images/cN/<ns>.<ext>``, ``survey/import.json`` in ns).
"""
from __future__ import annotations

from io import BytesIO
from pathlib import Path

import numpy as np

from ..errors import VatError
from ..geometry import FisheyeCamera, PinholeCamera
from ..survey import CAMERA_NAMES, Frame, RigCamera
from .common import (MAX_SKEW_S, SPOT_BODY_CAMERAS, Shot, clean_rotation, group_shots, new_workspace,
                     remove_unused_images, write_survey)

DEFAULT_SOURCES = tuple(f"{c}_fisheye_image" for c in SPOT_BODY_CAMERAS)


def _why(e: Exception) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def _plausible(r) -> bool:
    return bool(r.shot.image.data) and bool(r.source.name) and r.shot.HasField("transforms_snapshot")


def read_responses(path: Path) -> list:
    """The ImageResponses in one file (an ImageResponse or a GetImageResponse)."""
    from bosdyn.api import image_pb2
    from google.protobuf.message import DecodeError
    data = path.read_bytes()
    for kind in (image_pb2.GetImageResponse, image_pb2.ImageResponse):
        m = kind()
        try:
            m.ParseFromString(data)
        except (DecodeError, ValueError, RuntimeError):
            continue
        rs = list(m.image_responses) if kind is image_pb2.GetImageResponse else [m]
        if rs and all(_plausible(r) for r in rs):
            return rs
    raise VatError(path, "not a serialized bosdyn.api ImageResponse or GetImageResponse "
                   "(with an image, its source and a transforms_snapshot)")


def _camera(where: str, source, w: int, h: int):
    model = source.WhichOneof("camera_models")
    if model == "pinhole":
        I = source.pinhole.intrinsics
    elif model == "kannala_brandt":
        I = source.kannala_brandt.intrinsics.pinhole_intrinsics
    elif model is None:
        raise VatError(where, f"source {source.name!r} has no intrinsics (pinhole or kannala_brandt)")
    else:
        raise VatError(where, f"source {source.name!r}: camera model {model} is not supported (pinhole, kannala_brandt)")
    if abs(I.skew.x) > 1e-9 or abs(I.skew.y) > 1e-9:
        raise VatError(where, f"source {source.name!r}: skewed intrinsics are not supported")
    fx, fy, cx, cy = I.focal_length.x, I.focal_length.y, I.principal_point.x, I.principal_point.y
    if model == "pinhole":
        return PinholeCamera(w, h, fx, fy, cx, cy)
    kb = source.kannala_brandt.intrinsics
    return FisheyeCamera(w, h, fx, fy, cx, cy, kb.k1, kb.k2, kb.k3, kb.k4)


def _write_image(survey: Path, where: str, cam: str, stamp: int, image) -> tuple[str, tuple[int, int]]:
    import cv2
    from bosdyn.api import image_pb2
    Img = image_pb2.Image
    if image.format == Img.FORMAT_JPEG:
        from PIL import Image, UnidentifiedImageError
        try:
            with Image.open(BytesIO(image.data)) as im:
                size = im.size
        except (UnidentifiedImageError, OSError):
            raise VatError(where, "the JPEG image cannot be read") from None
        rel = f"images/{cam}/{stamp}.jpg"
        (survey / rel).write_bytes(image.data)
        return rel, size
    if image.format != Img.FORMAT_RAW:
        raise VatError(where, f"image format {Img.Format.Name(image.format)} is not supported (JPEG or RAW)")
    ch = {Img.PIXEL_FORMAT_GREYSCALE_U8: 1, Img.PIXEL_FORMAT_RGB_U8: 3, Img.PIXEL_FORMAT_RGBA_U8: 4}.get(image.pixel_format)
    if ch is None:
        raise VatError(where, f"pixel format {Img.PixelFormat.Name(image.pixel_format)} is not supported "
                       "(GREYSCALE_U8, RGB_U8, RGBA_U8)")
    w, h = int(image.cols), int(image.rows)
    buf = np.frombuffer(image.data, np.uint8)
    if buf.size != w * h * ch:
        raise VatError(where, f"RAW image has {buf.size} bytes, {w}x{h}x{ch} needs {w * h * ch}")
    img = buf.reshape(h, w, ch)
    img = img[:, :, 0] if ch == 1 else img[:, :, 2::-1]  # RGB(A) -> BGR
    rel = f"images/{cam}/{stamp}.png"
    if not cv2.imwrite(str(survey / rel), np.ascontiguousarray(img)):
        raise VatError(where, f"cannot write {rel}")
    return rel, (w, h)


def _tform(where: str, snapshot, a: str, b: str) -> np.ndarray | None:
    from bosdyn.client.frame_helpers import ValidateFrameTreeError, get_a_tform_b
    try:
        T = get_a_tform_b(snapshot, a, b)
    except (ValidateFrameTreeError, ValueError) as e:
        raise VatError(where, f"transforms_snapshot is not a valid frame tree ({_why(e)})") from None
    return None if T is None else clean_rotation(np.asarray(T.to_matrix(), float))


def import_spot(folder, workspace, cameras=None, pose_frame: str = "vision", max_skew: float = MAX_SKEW_S,
                log=print) -> dict:
    """Writes a new ``WORKSPACE`` (survey/ only) from a folder of ImageResponse files; see
    the module docstring.  out: summary {"frames", "images", "skipped", "cameras", "workspace"}.
    Raises VatError (and leaves no workspace) on any problem with the files."""
    folder = Path(folder)
    if not folder.is_dir():
        raise VatError(folder, "not a folder of ImageResponse files")
    if pose_frame not in ("vision", "odom"):
        raise VatError("--pose-frame", f"must be vision or odom, got {pose_frame!r}")
    sources = list(cameras) if cameras else list(DEFAULT_SOURCES)
    if len(sources) > len(CAMERA_NAMES):
        raise VatError("--cameras", f"{len(sources)} sources given; a rig has at most {len(CAMERA_NAMES)} (c0..c4)")
    cam_of = {s: c for c, s in zip(CAMERA_NAMES, sources)}
    files = sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))
    if not files:
        raise VatError(folder, "no ImageResponse files in the folder")
    with new_workspace(workspace) as tmp:
        summary = _import(folder, files, tmp, cam_of, pose_frame, max_skew, log)
    summary["workspace"] = str(workspace)
    log(f"import spot: {summary['frames']} frames, {summary['images']} images from {folder} -> {workspace}")
    return summary


def _import(folder: Path, files, tmp: Path, cam_of: dict, pose_frame: str, max_skew: float, log) -> dict:
    from bosdyn.api import image_pb2
    survey = tmp / "survey"
    for c in cam_of.values():
        (survey / "images" / c).mkdir(parents=True, exist_ok=True)
    shots: list[Shot] = []
    rig: dict[str, RigCamera] = {}
    cam_meta = {}
    seen: set[tuple[str, int]] = set()
    skipped = {"other source": 0, "status not OK": 0, "duplicate": 0}
    others = set()
    for path in files:
        for k, r in enumerate(read_responses(path)):
            where = f"{path}" + (f": response {k}" if k else "")
            src = r.source.name
            if src not in cam_of:
                skipped["other source"] += 1
                others.add(src)
                continue
            if r.status not in (image_pb2.ImageResponse.STATUS_OK, image_pb2.ImageResponse.STATUS_UNKNOWN):
                skipped["status not OK"] += 1
                continue
            cam = cam_of[src]
            shot = r.shot
            stamp = int(shot.acquisition_time.seconds) * 1_000_000_000 + int(shot.acquisition_time.nanos)
            if (cam, stamp) in seen:
                skipped["duplicate"] += 1
                continue
            seen.add((cam, stamp))
            snap = shot.transforms_snapshot
            edges = snap.child_to_parent_edge_map
            if "body" not in edges:
                raise VatError(where, "transforms_snapshot has no 'body' frame, so the robot's pose is unknown "
                               f"(its frames: {', '.join(sorted(edges)[:12]) or 'none'})")
            T_wb = _tform(where, snap, pose_frame, "body")
            if T_wb is None:
                other = "odom" if pose_frame == "vision" else "vision"
                raise VatError(where, f"transforms_snapshot has no '{pose_frame}' frame (try --pose-frame {other})")
            sensor = shot.frame_name_image_sensor
            w, h = int(shot.image.cols or r.source.cols), int(shot.image.rows or r.source.rows)
            if cam not in rig:
                T_bc = _tform(where, snap, "body", sensor) if sensor else None
                if T_bc is None:
                    raise VatError(where, f"image sensor frame {sensor!r} is not in the transforms_snapshot, "
                                   "so T_body_camera is unknown")
                rig[cam] = RigCamera(cam, _camera(where, r.source, w, h), T_bc)
                cam_meta[cam] = {"source": src, "frame_name_image_sensor": sensor,
                                 "camera_model": r.source.WhichOneof("camera_models")}
            rel, size = _write_image(survey, where, cam, stamp, shot.image)
            rc = rig[cam].camera
            if size != (rc.width, rc.height):
                raise VatError(where, f"image is {size[0]}x{size[1]}, the camera's first image was {rc.width}x{rc.height}")
            shots.append(Shot(cam, stamp, rel, {"T": T_wb, "file": path.name}))
    if not shots:
        raise VatError(folder, f"no image from the cameras' sources ({', '.join(cam_of)}); sources found: "
                       f"{', '.join(sorted(others)) or 'none'}; name them with --cameras")
    frames, meta_frames = [], []
    for i, (stamp, group) in enumerate(group_shots(shots, max_skew)):
        ref = next(s for s in group.values() if s.stamp_ns == stamp)
        frames.append(Frame(i, stamp / 1e9, ref.extra["T"], {c: s.rel for c, s in group.items()}))
        meta_frames.append({"frame": i, "stamp_ns": stamp, "images": {c: s.stamp_ns for c, s in sorted(group.items())},
                            "files": {c: s.extra["file"] for c, s in sorted(group.items())}})
    remove_unused_images(survey, {rel for f in frames for rel in f.images.values()})
    for why, n in skipped.items():
        if n:
            log(f"import spot: {n} response(s) skipped ({why}" + (f": {', '.join(sorted(others))})" if why == "other source" else ")"))
    meta = {"source": str(folder), "kind": "spot", "pose_frame": pose_frame, "max_skew_s": max_skew,
            "cameras": cam_meta, "skipped": skipped, "frames": meta_frames}
    write_survey(tmp, rig, frames, meta)
    return {"frames": len(frames), "images": len(shots), "skipped": skipped,
            "cameras": {c: m["source"] for c, m in cam_meta.items()}}
