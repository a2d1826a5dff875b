"""``vat import rosbag BAG WORKSPACE``: a bag recorded from the Spot ROS 2 driver as a survey
workspace.  Read with ``rosbags`` (pure Python, no ROS install): ROS 2 bags (a bag folder
with ``metadata.yaml``, sqlite3 or MCAP storage, or a bare ``.mcap``) and ROS 1 ``.bag``
files.

What is read:

* images: ``sensor_msgs/Image`` (encodings rgb8, bgr8, mono8, rgba8, bgra8, 8UC1, 8UC3;
  written as lossless PNG) and ``sensor_msgs/CompressedImage`` (JPEG or PNG; the bytes are
  kept as they are).  Default topics are the Spot ROS 2 driver's body cameras,
  ``[NS/]camera/<name>/compressed`` (preferred: the robot's own JPEG) or
  ``[NS/]camera/<name>/image``, with ``<name>`` left, frontleft, frontright, right, back
  as c0..c4.  ``--cameras TOPIC...`` names the topics instead, in the order c0, c1, ...
* intrinsics: the ``sensor_msgs/CameraInfo`` beside each image topic
  (``.../camera_info``), its first message.  ``equidistant`` (= OpenCV fisheye, D = k1..k4)
  becomes an OPENCV_FISHEYE camera; ``plumb_bob`` / ``rational_polynomial`` with zero
  distortion becomes PINHOLE, and with non-zero distortion the images are undistorted at
  import (``cv2.undistort``, same K) and written as PNG under a PINHOLE camera.
* poses: ``tf2_msgs/TFMessage`` on ``/tf`` and ``/tf_static``.  The driver's frames
  (optionally namespaced, ``Spot/body``): ``body``, ``vision``, ``odom``, and each image's
  ``header.frame_id`` (e.g. ``frontleft_fisheye``, OpenCV axes).  A frame's
  ``T_vision_body`` (or ``T_odom_body`` with ``--pose-frame odom``) is looked up along the
  TF chain at the frame's time, each time-stamped edge interpolated between its two
  samples around that time (SLERP for the rotation, linear for the translation); a frame
  whose time lies outside the TF data (or in a gap over 1 s) is dropped and counted in the
  log.  ``T_body_camera`` is the chain body -> image frame (normally ``/tf_static``) at the
  camera's first image.
* capture frames: images grouped by header stamp, see :mod:`vat.importers.common`
  (``--max-skew``, default 0.05 s).

The workspace's ``frames.csv`` carries the source's header stamps (seconds, the frame's
lower-median image stamp), ``images/cN/<stamp ns>.<ext>`` each image's own stamp, and
``survey/import.json`` the topics, frames and every image's stamp in nanoseconds.
"""
from __future__ import annotations

import re
from io import BytesIO
from pathlib import Path

import numpy as np

from ..errors import VatError
from ..geometry import FisheyeCamera, PinholeCamera
from ..survey import CAMERA_NAMES, Frame, RigCamera
from .common import (MAX_SKEW_S, SPOT_BODY_CAMERAS, Shot, TFBuffer, clean_rotation, group_shots, new_workspace,
                     remove_unused_images, write_survey)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
RAW_ENCODINGS = {"rgb8": 3, "bgr8": 3, "mono8": 1, "8uc1": 1, "8uc3": 3, "rgba8": 4, "bgra8": 4}
_SUFFIX = re.compile(r"/(image_raw/compressed|image/compressed|image_raw|image|compressed)$")


def _why(e: Exception) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _bag_path(bag: Path) -> Path:
    """What rosbags opens: a ROS 2 bag folder, a .bag, or a bare .mcap; a storage file
    inside a ROS 2 bag folder opens the folder."""
    if bag.is_file() and bag.suffix in (".db3", ".mcap") and (bag.parent / "metadata.yaml").is_file():
        return bag.parent
    if bag.is_dir() and not (bag / "metadata.yaml").is_file():
        raise VatError(bag, "not a ROS 2 bag folder (no metadata.yaml)")
    if bag.is_file() and bag.suffix not in (".bag", ".mcap"):
        raise VatError(bag, "not a bag: expected a ROS 1 .bag, a .mcap or a ROS 2 bag folder")
    return bag


def camera_info_topic(image_topic: str) -> str:
    """The CameraInfo topic beside an image topic (``camera/left/image`` -> ``camera/left/camera_info``)."""
    return _SUFFIX.sub("", image_topic.rstrip("/")) + "/camera_info"


def _choose_topics(bag, topics: dict[str, str], cameras) -> dict[str, str]:
    """{c0..: image topic}."""
    images = sorted(t for t, ty in topics.items() if ty in (IMAGE, COMPRESSED))
    if cameras:
        if len(cameras) > len(CAMERA_NAMES):
            raise VatError("--cameras", f"{len(cameras)} topics given; a rig has at most {len(CAMERA_NAMES)} (c0..c4)")
        out = {}
        for name, t in zip(CAMERA_NAMES, cameras):
            hit = t if t in topics else ("/" + t if "/" + t in topics else None)
            if hit is None:
                raise VatError(f"{bag}: --cameras", f"topic {t} is not in the bag (its image topics: {', '.join(images) or 'none'})")
            if topics[hit] not in (IMAGE, COMPRESSED):
                raise VatError(f"{bag}: --cameras", f"topic {t} is {topics[hit]}, not sensor_msgs/Image or CompressedImage")
            out[name] = hit
        return out
    out = {}
    for name, spot in zip(CAMERA_NAMES, SPOT_BODY_CAMERAS):
        found = {}
        for t in images:
            m = re.search(rf"(^|/)camera/{spot}/(compressed|image/compressed|image|image_raw)$", t)
            if m:
                found.setdefault(t[: m.start(2)], []).append(t)
        if len(found) > 1:
            raise VatError(bag, f"camera {spot}: topics under several namespaces ({', '.join(sorted(found))}); "
                           "name the five with --cameras")
        if found:
            ts = next(iter(found.values()))
            out[name] = sorted(ts, key=lambda t: (topics[t] != COMPRESSED, t))[0]
    if not out:
        raise VatError(bag, "no camera topic: none of the Spot ROS 2 driver's camera/{left,frontleft,frontright,"
                       "right,back}/{image,compressed} is in the bag (its image topics: "
                       f"{', '.join(images) or 'none'}); name them with --cameras")
    return out


def _camera_from_info(where: str, info) -> tuple[object, tuple | None]:
    """(vat camera, (K, D) to undistort with or None) of a CameraInfo message."""
    K = np.asarray(getattr(info, "k", None) if hasattr(info, "k") else info.K, float).reshape(-1)
    D = np.asarray(getattr(info, "d", None) if hasattr(info, "d") else info.D, float).reshape(-1)
    model = str(info.distortion_model).strip().lower()
    w, h = int(info.width), int(info.height)
    if K.size != 9 or not np.all(np.isfinite(K)) or K[0] <= 0 or K[4] <= 0:
        raise VatError(where, f"camera info has no usable K ({K.tolist()})")
    if abs(K[1]) > 1e-9:
        raise VatError(where, f"camera info K has skew {K[1]}: not supported")
    fx, fy, cx, cy = (float(v) for v in (K[0], K[4], K[2], K[5]))
    if model in ("equidistant", "fisheye", "kannala_brandt"):
        if D.size < 4:
            raise VatError(where, f"{model} camera info needs 4 distortion values k1..k4, has {D.size}")
        return FisheyeCamera(w, h, fx, fy, cx, cy, *(float(v) for v in D[:4])), None
    if model in ("plumb_bob", "rational_polynomial", ""):
        if not np.any(D):
            return PinholeCamera(w, h, fx, fy, cx, cy), None
        Km = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        return PinholeCamera(w, h, fx, fy, cx, cy), (Km, D.copy())
    raise VatError(where, f"distortion model {info.distortion_model!r} is not supported "
                   "(plumb_bob, rational_polynomial, equidistant)")


def _write_image(tmp_survey: Path, where: str, cam: str, stamp: int, msg, kind: str) -> tuple[str, tuple[int, int]]:
    """Writes one image message under images/cN/; (path relative to survey/, (w, h))."""
    import cv2
    if kind == COMPRESSED:
        data = bytes(np.asarray(msg.data, dtype=np.uint8).tobytes())
        if data[:3] == b"\xff\xd8\xff":
            ext = "jpg"
        elif data[:8] == b"\x89PNG\r\n\x1a\n":
            ext = "png"
        else:
            raise VatError(where, f"compressed image format {msg.format!r} is not supported (JPEG or PNG)")
        from PIL import Image, UnidentifiedImageError
        try:
            with Image.open(BytesIO(data)) as im:
                size = im.size
        except (UnidentifiedImageError, OSError):
            raise VatError(where, f"a compressed image (stamp {stamp}) cannot be read") from None
        rel = f"images/{cam}/{stamp}.{ext}"
        (tmp_survey / rel).write_bytes(data)
        return rel, size
    enc = str(msg.encoding).strip().lower()
    ch = RAW_ENCODINGS.get(enc)
    if ch is None:
        raise VatError(where, f"image encoding {msg.encoding!r} is not supported "
                       f"({', '.join(RAW_ENCODINGS)})")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < w * ch or data.size < h * step:
        raise VatError(where, f"image (stamp {stamp}) has {data.size} bytes, {w}x{h} {enc} needs {h * max(step, w * ch)}")
    img = data[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if enc == "rgb8":
        img = img[:, :, ::-1]
    elif enc == "rgba8":
        img = img[:, :, 2::-1]
    elif enc == "bgra8":
        img = img[:, :, :3]
    rel = f"images/{cam}/{stamp}.png"
    if not cv2.imwrite(str(tmp_survey / rel), np.ascontiguousarray(img)):
        raise VatError(where, f"cannot write {rel}")
    return rel, (w, h)


def import_rosbag(bag, workspace, cameras=None, pose_frame: str = "vision", max_skew: float = MAX_SKEW_S,
                  log=print) -> dict:
    """Writes a new ``WORKSPACE`` (survey/ only) from a bag; see the module docstring.

    in:  bag (ROS 2 bag folder, .mcap, or ROS 1 .bag); cameras: image topics for c0.. (None:
         the Spot driver's); pose_frame "vision" | "odom"; max_skew: s.
    out: summary {"frames", "images", "dropped_outside_tf", "cameras": {cN: topic}, "workspace"}.
    Raises VatError (and leaves no workspace) on any problem with the bag."""
    bag = Path(bag)
    if not bag.exists():
        raise VatError(bag, "bag not found")
    if pose_frame not in ("vision", "odom"):
        raise VatError("--pose-frame", f"must be vision or odom, got {pose_frame!r}")
    path = _bag_path(bag)
    with new_workspace(workspace) as tmp:
        summary = _import(bag, path, tmp, cameras, pose_frame, max_skew, log)
    summary["workspace"] = str(workspace)
    log(f"import rosbag: {summary['frames']} frames, {summary['images']} images from {bag} -> {workspace}")
    return summary


def _import(bag: Path, path: Path, tmp: Path, cameras, pose_frame, max_skew, log) -> dict:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except VatError:
        raise
    except Exception as e:  # any failure to parse the file is a problem with the bag
        raise VatError(bag, f"cannot read the bag ({_why(e)})") from None
    try:
        return _read(bag, reader, tmp, cameras, pose_frame, max_skew, log)
    finally:
        try:
            reader.close()
        except Exception:
            pass


def _read(bag: Path, reader, tmp: Path, cameras, pose_frame, max_skew, log) -> dict:
    topics = {c.topic: c.msgtype for c in reader.connections}
    cam_topics = _choose_topics(bag, topics, cameras)
    info_topics = {}
    for cam, t in cam_topics.items():
        it = camera_info_topic(t)
        if topics.get(it) != CAMERA_INFO:
            raise VatError(f"{bag}: topic {t}", f"no camera info: {it} (sensor_msgs/CameraInfo) is not in the bag")
        info_topics[cam] = it
    tf_topics = sorted(t for t, ty in topics.items() if ty == TF and t.rstrip("/").split("/")[-1] in ("tf", "tf_static"))
    if not tf_topics:
        raise VatError(bag, "no TF: the bag has no /tf or /tf_static (tf2_msgs/TFMessage), so the body poses are unknown")
    by_topic = {t: ("image", cam) for cam, t in cam_topics.items()}
    by_topic.update({t: ("info", cam) for cam, t in info_topics.items()})
    by_topic.update({t: ("tf", t.rstrip("/").endswith("tf_static")) for t in tf_topics})
    conns = [c for c in reader.connections if c.topic in by_topic]

    survey = tmp / "survey"
    for cam in cam_topics:
        (survey / "images" / cam).mkdir(parents=True, exist_ok=True)
    tf = TFBuffer()
    infos: dict[str, object] = {}
    shots: list[Shot] = []
    seen: set[tuple[str, int]] = set()
    duplicates = 0
    try:
        for con, t_ns, raw in reader.messages(connections=conns):
            what, arg = by_topic[con.topic]
            msg = reader.deserialize(raw, con.msgtype)
            if what == "tf":
                for tr in msg.transforms:
                    r, p = tr.transform.rotation, tr.transform.translation
                    q = np.array([r.w, r.x, r.y, r.z], float)
                    n = float(np.linalg.norm(q))
                    if not np.isfinite(n) or n < 1e-6:
                        continue
                    tf.add(tr.header.frame_id, tr.child_frame_id, _stamp_ns(tr.header.stamp) or t_ns, q / n,
                           [p.x, p.y, p.z], static=arg)
            elif what == "info":
                infos.setdefault(arg, msg)
            else:
                stamp = _stamp_ns(msg.header.stamp) or int(t_ns)
                if (arg, stamp) in seen:
                    duplicates += 1
                    continue
                seen.add((arg, stamp))
                where = f"{bag}: topic {con.topic}"
                rel, size = _write_image(survey, where, arg, stamp, msg, con.msgtype)
                shots.append(Shot(arg, stamp, rel, {"size": size, "frame_id": str(msg.header.frame_id).lstrip("/"),
                                                    "topic": con.topic}))
    except VatError:
        raise
    except Exception as e:  # a truncated or corrupt bag fails somewhere in here
        raise VatError(bag, f"cannot read the bag ({_why(e)})") from None

    counts = {cam: sum(1 for s in shots if s.cam == cam) for cam in cam_topics}
    for cam in [c for c, n in counts.items() if n == 0]:
        log(f"import rosbag: topic {cam_topics[cam]} has no messages; camera {cam} left out")
        del cam_topics[cam]
    if not cam_topics:
        raise VatError(bag, "no images: the camera topics have no messages")
    body = tf.resolve("body")
    if body is None:
        raise VatError(bag, f"TF has no 'body' frame, so the robot's poses are unknown "
                       f"(its frames: {', '.join(tf.frames[:12]) or 'none'})")
    world = tf.resolve(pose_frame)
    if world is None or tf.path(world, body) is None:
        other = "odom" if pose_frame == "vision" else "vision"
        raise VatError(bag, f"TF has no '{pose_frame}' frame connected to '{body}' (try --pose-frame {other}; "
                       f"its frames: {', '.join(tf.frames[:12])})")

    rig: dict[str, RigCamera] = {}
    undistort = {}
    cam_meta = {}
    for cam in cam_topics:
        where = f"{bag}: topic {info_topics[cam]}"
        if cam not in infos:
            raise VatError(where, "has no messages: the camera's intrinsics are unknown")
        camera, und = _camera_from_info(where, infos[cam])
        mine = [s for s in shots if s.cam == cam]
        for s in mine:
            if tuple(s.extra["size"]) != (camera.width, camera.height):
                raise VatError(f"{bag}: topic {cam_topics[cam]}", f"image (stamp {s.stamp_ns}) is "
                               f"{s.extra['size'][0]}x{s.extra['size'][1]}, its camera info says {camera.width}x{camera.height}")
        fid = mine[0].extra["frame_id"] or str(infos[cam].header.frame_id).lstrip("/")
        cam_frame = tf.resolve(fid) if fid else None
        if cam_frame is None or tf.path(body, cam_frame) is None:
            raise VatError(f"{bag}: topic {cam_topics[cam]}", f"camera frame {fid!r} is not connected to '{body}' "
                           "in TF, so T_body_camera is unknown")
        T_bc = next((T for T in (tf.lookup(body, cam_frame, s.stamp_ns) for s in mine) if T is not None), None)
        if T_bc is None:
            raise VatError(f"{bag}: topic {cam_topics[cam]}", f"TF has no {body} -> {cam_frame} at any of its image times")
        rig[cam] = RigCamera(cam, camera, clean_rotation(T_bc))
        if und is not None:
            undistort[cam] = und
        cam_meta[cam] = {"topic": cam_topics[cam], "camera_info": info_topics[cam], "frame_id": cam_frame,
                         "distortion_model": str(infos[cam].distortion_model), "undistorted": und is not None}

    shots = [s for s in shots if s.cam in cam_topics]
    frames, meta_frames = [], []
    dropped = 0
    for stamp, group in group_shots(shots, max_skew):
        T = tf.lookup(world, body, stamp)
        if T is None:
            dropped += 1
            continue
        i = len(frames)
        frames.append(Frame(i, stamp / 1e9, clean_rotation(T), {c: s.rel for c, s in group.items()}))
        meta_frames.append({"frame": i, "stamp_ns": stamp, "images": {c: s.stamp_ns for c, s in sorted(group.items())}})
    tr = tf.time_range()
    if dropped:
        log(f"import rosbag: {dropped} frame(s) dropped: their time lies outside the TF data"
            + (f" ({tr[0] / 1e9:.3f} .. {tr[1] / 1e9:.3f} s)" if tr else ""))
    if not frames:
        raise VatError(bag, "no frame lies within the TF data: every image's time is outside "
                       f"{world} -> {body}'s stamps" + (f" ({tr[0] / 1e9:.3f} .. {tr[1] / 1e9:.3f} s)" if tr else ""))
    if undistort:
        _undistort(survey, frames, undistort)
    used = {rel for f in frames for rel in f.images.values()}
    remove_unused_images(survey, used)
    if duplicates:
        log(f"import rosbag: {duplicates} image(s) with a stamp seen before on the same topic skipped")
    meta = {"source": str(bag), "kind": "rosbag", "format": "ros2" if reader.is2 else "ros1",
            "pose_frame": world, "body_frame": body, "max_skew_s": max_skew, "cameras": cam_meta,
            "dropped_frames_outside_tf": dropped, "duplicate_images": duplicates, "frames": meta_frames}
    write_survey(tmp, rig, frames, meta)
    return {"frames": len(frames), "images": sum(len(f.images) for f in frames), "dropped_outside_tf": dropped,
            "cameras": dict(cam_topics)}


def _undistort(survey: Path, frames: list[Frame], undistort: dict) -> None:
    """plumb_bob / rational_polynomial images -> undistorted PNGs with the same K."""
    import cv2
    for f in frames:
        for cam, (K, D) in undistort.items():
            rel = f.images.get(cam)
            if rel is None:
                continue
            src = survey / rel
            img = cv2.imread(str(src), cv2.IMREAD_COLOR)
            if img is None:
                raise VatError(src, "cannot be read as an image")
            out = cv2.undistort(img, K, D, None, K)
            new = str(Path(rel).with_suffix(".und.png"))
            cv2.imwrite(str(survey / new), out)
            src.unlink()
            f.images[cam] = new
