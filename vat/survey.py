"""The survey: the pipeline's input, as it lies in a workspace.

::

    WORKSPACE/survey/rig.yaml      the five ring cameras: intrinsics and T_body_camera
    WORKSPACE/survey/frames.csv    one row per capture: time, T_vision_body, an image per camera
    WORKSPACE/survey/images/...    the images (any layout; frames.csv names them)

``rig.yaml``::

    pose_sigma_m: 0.05            # optional: how far the frames' positions may be off (m,
                                  # per axis).  0 = exact (surveyed ground truth, e.g. the
                                  # Strecha sets): bundle adjustment then keeps poses, rig
                                  # and intrinsics.  Absent = robot odometry (Spot)
    allow_outside_images: false   # optional: true lets frames.csv name images outside
                                  # survey/ (absolute paths, .., links); refused otherwise
    cameras:
      - name: c0                  # c0..c4
        model: OPENCV_FISHEYE         # or PINHOLE (params fx fy cx cy: undistorted images)
        width: 1920
        height: 1080
        params: [fx, fy, cx, cy, k1, k2, k3, k4]     # pixels; cv2.fisheye's k1..k4
        T_body_camera:                                # camera -> body, OpenCV camera axes
          rotation: [qw, qx, qy, qz]
          translation: [x, y, z]                      # metres

``frames.csv`` (header required, comma separated)::

    frame,timestamp,qw,qx,qy,qz,tx,ty,tz,c0,c1,c2,c3,c4

``frame`` is an integer index, ``timestamp`` seconds (strictly increasing), ``q*``/``t*``
the robot pose ``T_vision_body`` (body -> vision), and one column per camera holding the
image path relative to ``survey/``; an empty cell means that camera's image is missing.

``load_survey`` checks all of it and raises :class:`vat.errors.VatError` with one line
naming the file, the frame or line, and the field.
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from .errors import VatError
from .geometry import FisheyeCamera, PinholeCamera, T_from_quat_t, camera_model_name, invert_T, quat_t_from_T
from .images import header_size
from .io import atomic_path, read_yaml

CAMERA_NAMES = ("c0", "c1", "c2", "c3", "c4")
FRAME_COLUMNS = ("frame", "timestamp", "qw", "qx", "qy", "qz", "tx", "ty", "tz")


@dataclass
class RigCamera:
    name: str
    camera: FisheyeCamera | PinholeCamera
    T_body_camera: np.ndarray  # 4x4, camera -> body


@dataclass
class Frame:
    index: int
    timestamp: float
    T_vision_body: np.ndarray  # 4x4, body -> vision
    images: dict[str, str]  # camera name -> path relative to survey/ (missing cameras absent)


@dataclass
class Survey:
    root: Path  # the survey/ folder
    cameras: dict[str, RigCamera]
    frames: list[Frame] = field(default_factory=list)
    pose_sigma_m: float | None = None  # rig.yaml's pose_sigma_m: 0 exact poses, None not declared

    def image_path(self, frame: Frame, cam: str) -> Path | None:
        rel = frame.images.get(cam)
        return self.root / rel if rel else None

    def cam_from_world(self, frame: Frame, cam: str) -> np.ndarray:
        """COLMAP's cam_from_world (4x4) of camera ``cam`` at ``frame``."""
        return invert_T(frame.T_vision_body @ self.cameras[cam].T_body_camera)

    @property
    def n_images(self) -> int:
        return sum(len(f.images) for f in self.frames)


# ------------------------------------------------------------------------ writing


def _T_to_yaml(T):
    q, t = quat_t_from_T(T)
    return {"rotation": [round(float(v), 12) for v in q], "translation": [round(float(v), 9) for v in t]}


def write_rig(path, cameras: dict[str, RigCamera], pose_sigma_m: float | None = None,
              allow_outside_images: bool = False) -> None:
    doc = {} if pose_sigma_m is None else {"pose_sigma_m": float(pose_sigma_m)}
    if allow_outside_images:
        doc["allow_outside_images"] = True
    doc["cameras"] = [
        {"name": rc.name, "model": camera_model_name(rc.camera), "width": rc.camera.width, "height": rc.camera.height,
         "params": [float(p) for p in rc.camera.params], "T_body_camera": _T_to_yaml(rc.T_body_camera)}
        for rc in cameras.values()]
    with atomic_path(path) as tmp:
        tmp.write_text(yaml.safe_dump(doc, sort_keys=False))


def write_frames(path, frames: list[Frame], camera_names=CAMERA_NAMES) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(list(FRAME_COLUMNS) + list(camera_names))
            for f in frames:
                q, t = quat_t_from_T(f.T_vision_body)
                w.writerow([f.index, f"{f.timestamp:.6f}"] + [f"{v:.12f}" for v in q] + [f"{v:.9f}" for v in t]
                           + [f.images.get(c, "") for c in camera_names])


# ------------------------------------------------------------------------ loading


def _finite_list(where, value, n, what):
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise VatError(where, f"{what} must be a list of {n} numbers, got {value!r}")
    try:
        arr = np.array([float(v) for v in value])
    except (TypeError, ValueError):
        raise VatError(where, f"{what} must be numbers, got {value!r}") from None
    if not np.all(np.isfinite(arr)):
        raise VatError(where, f"{what} has a non-finite value: {value!r}")
    return arr


def _check_quat(where, q):
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or abs(n - 1.0) > 1e-3:
        raise VatError(where, f"rotation quaternion has norm {n:.6g}, not 1: not a rotation")


def load_rig(path) -> dict[str, RigCamera]:
    path = Path(path)
    return _rig_cameras(path, read_yaml(path, "rig file"))


def _rig_cameras(path: Path, doc) -> dict[str, RigCamera]:
    """The cameras of a parsed rig.yaml (``path`` names it in errors)."""
    if not isinstance(doc, dict) or not isinstance(doc.get("cameras"), list) or not doc["cameras"]:
        raise VatError(path, "field 'cameras' must be a non-empty list")
    cams: dict[str, RigCamera] = {}
    for i, c in enumerate(doc["cameras"]):
        where = f"{path}: cameras[{i}]"
        if not isinstance(c, dict):
            raise VatError(where, "must be a mapping")
        name = c.get("name")
        if name not in CAMERA_NAMES:
            raise VatError(where, f"field 'name': unknown camera {name!r} (expected one of {', '.join(CAMERA_NAMES)})")
        if name in cams:
            raise VatError(where, f"field 'name': camera {name} listed twice")
        where = f"{path}: camera {name}"
        model = c.get("model")
        if model not in ("OPENCV_FISHEYE", "PINHOLE"):
            raise VatError(where, f"field 'model': {model!r} is not supported (use OPENCV_FISHEYE or PINHOLE)")
        try:
            width, height = int(c.get("width")), int(c.get("height"))
        except (TypeError, ValueError):
            raise VatError(where, "fields 'width' and 'height' must be integers") from None
        if width <= 0 or height <= 0:
            raise VatError(where, f"fields 'width'/'height' must be positive, got {width}x{height}")
        if model == "PINHOLE":
            p = _finite_list(f"{where}: field 'params'", c.get("params"), 4, "params (fx fy cx cy) for PINHOLE")
        else:
            p = _finite_list(f"{where}: field 'params'", c.get("params"), 8, "params (fx fy cx cy k1 k2 k3 k4)")
        fx, fy, cx, cy = p[:4]
        if fx <= 0 or fy <= 0:
            raise VatError(f"{where}: field 'params'", f"bad intrinsics: focal lengths must be positive (fx={fx}, fy={fy})")
        if not (0 <= cx <= width and 0 <= cy <= height):
            raise VatError(f"{where}: field 'params'", f"bad intrinsics: principal point ({cx}, {cy}) is outside the {width}x{height} image")
        if model == "PINHOLE":
            cam = PinholeCamera(width, height, *[float(v) for v in p])
        else:
            cam = FisheyeCamera(width, height, *[float(v) for v in p])
            if cam.max_theta() < 0.5:
                raise VatError(f"{where}: field 'params'", "bad intrinsics: distortion k1..k4 fold the image (theta_d not increasing)")
        T = c.get("T_body_camera")
        if not isinstance(T, dict):
            raise VatError(f"{where}: field 'T_body_camera'", "missing (needs 'rotation' [qw,qx,qy,qz] and 'translation' [x,y,z])")
        q = _finite_list(f"{where}: field 'T_body_camera.rotation'", T.get("rotation"), 4, "rotation [qw, qx, qy, qz]")
        _check_quat(f"{where}: field 'T_body_camera.rotation'", q)
        t = _finite_list(f"{where}: field 'T_body_camera.translation'", T.get("translation"), 3, "translation [x, y, z]")
        cams[name] = RigCamera(name, cam, T_from_quat_t(q, t))
    return cams


def _pose_sigma(path: Path, doc) -> float | None:
    """A parsed rig.yaml's optional ``pose_sigma_m`` (a number >= 0), None when absent."""
    v = doc.get("pose_sigma_m") if isinstance(doc, dict) else None
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise VatError(f"{path}: field 'pose_sigma_m'", f"must be a number >= 0 (metres; 0 = exact poses), got {v!r}")
    return float(v)


def _inside(path: Path, root: Path) -> bool:
    try:
        path.resolve().relative_to(root)
        return True
    except ValueError:
        return False


def resolve_image(survey_root: Path, rel: str, where: str, allow_outside: bool = False) -> Path:
    """The file an image cell names, relative to ``survey/``.  Unless the rig allows it
    (``allow_outside_images: true``), a path that leaves the survey folder (``..``, an
    absolute path, or a symlink to elsewhere) is refused: vat reads only the survey."""
    p = survey_root / rel
    if not allow_outside:
        if Path(rel).is_absolute() or ".." in Path(rel).parts:
            raise VatError(where, f"image path {rel!r} leaves the survey folder (paths are relative to survey/; "
                                  "rig.yaml's allow_outside_images: true permits images kept elsewhere)")
        if not _inside(p, survey_root.resolve()):
            raise VatError(where, f"image {rel!r} is a link to {p.resolve()}, outside the survey folder "
                                  "(rig.yaml's allow_outside_images: true permits it)")
    return p


def load_frames(path, cameras: dict[str, RigCamera], survey_root: Path, check_images: bool = True,
                allow_outside: bool = False) -> list[Frame]:
    path = Path(path)
    if path.is_dir():
        raise VatError(path, "is a folder, expected the frames CSV file")
    if not path.is_file():
        raise VatError(path, "frames file not found")
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:  # -sig: a spreadsheet's byte-order mark
            rows = list(csv.reader(fh))
    except UnicodeDecodeError as e:
        raise VatError(path, f"not UTF-8 text (byte {e.start}): save it as UTF-8 CSV") from None
    except csv.Error as e:
        raise VatError(path, f"not a readable CSV file ({e})") from None
    if not rows:
        raise VatError(path, "empty survey: no header and no frames")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in FRAME_COLUMNS if c not in header]
    if missing:
        raise VatError(f"{path}: header", f"missing column(s) {', '.join(missing)}")
    cam_cols = [h for h in header if h not in FRAME_COLUMNS]
    for c in cam_cols:
        if c not in cameras:
            raise VatError(f"{path}: header", f"unknown camera column {c!r} (the rig has {', '.join(cameras)})")
    col = {h: i for i, h in enumerate(header)}
    frames: list[Frame] = []
    last_t = -math.inf
    seen = set()
    for lineno, row in enumerate(rows[1:], start=2):
        if not any(cell.strip() for cell in row):
            continue
        if len(row) != len(header):
            raise VatError(f"{path}: line {lineno}", f"has {len(row)} fields, the header has {len(header)}")
        try:
            index = int(row[col["frame"]])
        except ValueError:
            raise VatError(f"{path}: line {lineno}", f"field 'frame': {row[col['frame']]!r} is not an integer") from None
        where = f"{path}: line {lineno} (frame {index})"
        if index in seen:
            raise VatError(where, "field 'frame': index used twice")
        seen.add(index)
        vals = {}
        for name in FRAME_COLUMNS[1:]:
            cell = row[col[name]].strip()
            if cell == "":
                raise VatError(where, f"field '{name}': missing pose value")
            try:
                vals[name] = float(cell)
            except ValueError:
                raise VatError(where, f"field '{name}': {cell!r} is not a number") from None
            if not math.isfinite(vals[name]):
                raise VatError(where, f"field '{name}': non-finite value {cell}")
        if vals["timestamp"] <= last_t:
            raise VatError(where, f"field 'timestamp': {vals['timestamp']} does not increase (previous {last_t})")
        last_t = vals["timestamp"]
        q = np.array([vals["qw"], vals["qx"], vals["qy"], vals["qz"]])
        _check_quat(f"{where}: field 'qw,qx,qy,qz'", q)
        T = T_from_quat_t(q, [vals["tx"], vals["ty"], vals["tz"]])
        images = {}
        for c in cam_cols:
            rel = row[col[c]].strip()
            if not rel:
                continue
            p = resolve_image(survey_root, rel, f"{where}: field '{c}'", allow_outside)
            if check_images:
                if p.is_dir():
                    raise VatError(f"{where}: field '{c}'", f"image {p} is a folder, not an image file")
                if not p.is_file():
                    raise VatError(f"{where}: field '{c}'", f"image {p} not found")
                size = header_size(p)  # a bomb's claimed size fails the rig comparison, nothing decoded
                if size is None:
                    raise VatError(f"{where}: field '{c}'", f"image {p} cannot be read as an image")
                cam = cameras[c].camera
                if size != (cam.width, cam.height):
                    raise VatError(f"{where}: field '{c}'",
                                   f"image {p} is {size[0]}x{size[1]}, the rig says {cam.width}x{cam.height}")
            images[c] = rel
        frames.append(Frame(index, vals["timestamp"], T, images))
    if not frames:
        raise VatError(path, "empty survey: no frames")
    if not any(f.images for f in frames):
        raise VatError(path, "empty survey: no frame has an image")
    return frames


def load_survey(workspace, check_images: bool = True) -> Survey:
    """Load and validate ``WORKSPACE/survey``; raises VatError on any problem."""
    root = Path(workspace) / "survey"
    if not root.is_dir():
        raise VatError(root, "no survey folder (expected rig.yaml, frames.csv and images/)")
    rig_path = root / "rig.yaml"
    doc = read_yaml(rig_path, "rig file")
    cameras = _rig_cameras(rig_path, doc)
    outside = doc.get("allow_outside_images", False)
    if not isinstance(outside, bool):
        raise VatError(f"{rig_path}: field 'allow_outside_images'", f"must be true or false, got {outside!r}")
    frames = load_frames(root / "frames.csv", cameras, root, check_images=check_images, allow_outside=outside)
    return Survey(root, cameras, frames, pose_sigma_m=_pose_sigma(rig_path, doc))


def read_image(survey: Survey, frame: Frame, cam: str, flags=None) -> np.ndarray:
    """Read one survey image (BGR uint8), with a clear error for an unreadable file."""
    import cv2

    from .images import read_image as read_image_file
    p = survey.image_path(frame, cam)
    if p is None:
        raise VatError(f"frame {frame.index}", f"camera {cam} has no image")
    return read_image_file(p, cv2.IMREAD_COLOR if flags is None else flags, where=f"frame {frame.index}, camera {cam}")


def decode_all(survey: Survey, log=print) -> int:
    """Decode every image of the survey (``vat check --full``): a truncated or corrupt file
    is a VatError naming its frame and camera.  Returns the number of images decoded."""
    import time
    total, done, t0 = survey.n_images, 0, time.time()
    for frame in survey.frames:
        for cam in sorted(frame.images):
            read_image(survey, frame, cam)
            done += 1
            if done == total or done % max(1, total // 10) == 0:
                el = time.time() - t0
                log(f"check: decoded {done}/{total} images, {el:.0f} s elapsed, about {el / done * (total - done):.0f} s left")
    return done


def image_id(frame_index: int, cam: str) -> int:
    """The COCO image id of one survey image (frame index, camera): the same number in
    ``truth/boxes.json`` and in ``detections/``, so the two can be scored together."""
    return frame_index * len(CAMERA_NAMES) + CAMERA_NAMES.index(cam) + 1
