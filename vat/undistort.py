"""Fisheye undistortion: ``WORKSPACE/survey`` images -> ``WORKSPACE/undistorted``.

::

    WORKSPACE/undistorted/cameras.yaml        per camera the pinhole fx fy cx cy, width, height
    WORKSPACE/undistorted/cN/<name>.jpg       one undistorted image per survey image

Each camera's ``OPENCV_FISHEYE`` image is resampled to a pinhole view of the same size by
``cv2.fisheye.initUndistortRectifyMap`` + ``cv2.remap`` (what the thesis did with
``cv2.fisheye.undistortImage``); the maps are computed once per camera and kept in memory.

The pinhole focal length comes from :func:`new_camera_matrix` (a robust version of
``cv2.fisheye.estimateNewCameraMatrixForUndistortRectify``) with
:class:`vat.config.UndistortConfig`:

* ``balance`` 0 (default) keeps only pixels that have fisheye data (a narrower view,
  no black corners); 1 keeps the whole fisheye field of view (up to 80 degrees off axis) in the
  pinhole image (black corners, the centre shrunk);
* ``fov_scale`` divides the new focal length: above 1 widens the view further.

A Spot CAM+ ring camera sees about 170 degrees across (87 degrees each side at mid
height); no pinhole image holds all of it: with balance 0 the pinhole view spans about
+-60 degrees across and +-45 degrees up and down, so containers seen at the fisheye's
sides are cut or lost after undistortion.

Points and boxes move between the two pixel frames with :func:`fisheye_to_undistorted_points`,
:func:`undistorted_to_fisheye_points` and the box versions (the box boundary is sampled
densely, mapped, and the bounding box of the result taken), so truth boxes (fisheye
pixels) can be scored in undistorted coordinates and back.  PINHOLE surveys (already
undistorted) pass through unchanged.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from .config import UndistortConfig
from .errors import VatError
from .geometry import FisheyeCamera, PinholeCamera
from .io import atomic_dir, write_text
from .survey import load_survey, read_image
from .workspace import workspace as _workspace

JPEG_QUALITY = 95


@dataclass
class Undistorter:
    """One camera's undistortion: the source camera, the pinhole ``K_new`` and the remap
    tables (computed once, on first use)."""
    camera: FisheyeCamera | PinholeCamera
    K_new: np.ndarray  # 3x3 pinhole intrinsics of the undistorted image
    width: int
    height: int
    _maps: tuple | None = None

    @property
    def identity(self) -> bool:
        return isinstance(self.camera, PinholeCamera)

    @property
    def maps(self):
        if self._maps is None and not self.identity:
            self._maps = cv2.fisheye.initUndistortRectifyMap(
                self.camera.K, self.camera.D, np.eye(3), self.K_new, (self.width, self.height), cv2.CV_16SC2)
        return self._maps

    def image(self, img: np.ndarray) -> np.ndarray:
        """The undistorted image (bilinear; outside the fisheye's data: black)."""
        if self.identity:
            return img
        if img.shape[0] != self.camera.height or img.shape[1] != self.camera.width:
            raise VatError("undistort", f"image is {img.shape[1]}x{img.shape[0]}, the camera "
                                        f"{self.camera.width}x{self.camera.height}")
        m1, m2 = self.maps
        return cv2.remap(img, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def to_undistorted(self, uv) -> np.ndarray:
        return fisheye_to_undistorted_points(uv, self.camera, self.K_new)

    def boxes_to_undistorted(self, boxes_xyxy, clip: bool = True) -> np.ndarray:
        return fisheye_to_undistorted_boxes(boxes_xyxy, self.camera, self.K_new,
                                            (self.width, self.height) if clip else None)

    def boxes_to_fisheye(self, boxes_xyxy, clip: bool = True) -> np.ndarray:
        return undistorted_to_fisheye_boxes(boxes_xyxy, self.camera, self.K_new,
                                            (self.camera.width, self.camera.height) if clip else None)

    def pinhole(self) -> PinholeCamera:
        K = self.K_new
        return PinholeCamera(self.width, self.height, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


THETA_CAP_DEG = 80.0
"""Rays further than this off the axis are left out of the pinhole view: a pinhole image
cannot hold 90 degrees, and the Spot ring cameras see up to about 107 degrees in the corners."""


def new_camera_matrix(camera, cfg: UndistortConfig | None = None) -> np.ndarray:
    """The pinhole K of the undistorted image (same size as the fisheye image).

    The principal point stays the fisheye's; the focal length is interpolated by
    ``balance`` between f_inner (0: every pinhole pixel has fisheye data) and f_outer (1:
    the whole fisheye image, up to THETA_CAP_DEG off axis, fits), then divided by
    ``fov_scale``.  This is what ``cv2.fisheye.estimateNewCameraMatrixForUndistortRectify``
    means to do; that function breaks down when the image corners lie beyond 90 degrees
    (as the Spot cameras' do: it returns a principal point outside the image)."""
    cfg = cfg or UndistortConfig()
    if isinstance(camera, PinholeCamera):
        return camera.K.copy()
    if not 0.0 <= cfg.balance <= 1.0:
        raise VatError("undistort.balance", f"must lie in [0, 1], got {cfg.balance}")
    if not cfg.fov_scale > 0:
        raise VatError("undistort.fov_scale", f"must be > 0, got {cfg.fov_scale}")
    w, h = camera.width, camera.height
    n = 65
    us, vs = np.linspace(-0.5, w - 0.5, n), np.linspace(-0.5, h - 0.5, n)
    sides = {"left": np.stack([np.full(n, -0.5), vs], 1), "right": np.stack([np.full(n, w - 0.5), vs], 1),
             "top": np.stack([us, np.full(n, -0.5)], 1), "bottom": np.stack([us, np.full(n, h - 0.5)], 1)}
    cap = np.radians(THETA_CAP_DEG)
    norm = {}
    for name, uv in sides.items():
        r = camera.unproject(uv)
        phi = np.arctan2((uv[:, 1] - camera.cy) / camera.fy, (uv[:, 0] - camera.cx) / camera.fx)
        theta = np.where(np.isfinite(r[:, 2]), np.arccos(np.clip(r[:, 2], -1, 1)), cap)
        t = np.tan(np.minimum(theta, cap))
        norm[name] = np.stack([t * np.cos(phi), t * np.sin(phi)], 1)
    cx, cy = camera.cx, camera.cy
    aspect = camera.fy / camera.fx
    # Normalised extents (x right, y down; y scaled to x's focal length).
    x_in = (norm["left"][:, 0].max(), norm["right"][:, 0].min())
    y_in = (norm["top"][:, 1].max() / aspect, norm["bottom"][:, 1].min() / aspect)
    allp = np.concatenate(list(norm.values()))
    x_out = (allp[:, 0].min(), allp[:, 0].max())
    y_out = (allp[:, 1].min() / aspect, allp[:, 1].max() / aspect)
    edges = (cx + 0.5, w - 0.5 - cx, cy + 0.5, h - 0.5 - cy)  # pixels from the principal point to each edge
    if min(edges) <= 0 or not (x_in[0] < 0 < x_in[1] and y_in[0] < 0 < y_in[1]):
        raise VatError("undistort", f"camera {camera}: principal point outside the image, cannot undistort")
    f_inner = max(edges[0] / -x_in[0], edges[1] / x_in[1], edges[2] / -y_in[0], edges[3] / y_in[1])
    f_outer = min(edges[0] / -x_out[0], edges[1] / x_out[1], edges[2] / -y_out[0], edges[3] / y_out[1])
    f = ((1 - cfg.balance) * f_inner + cfg.balance * f_outer) / cfg.fov_scale
    return np.array([[f, 0.0, cx], [0.0, f * aspect, cy], [0.0, 0.0, 1.0]])


_CACHE: dict = {}


def undistorter(camera, cfg: UndistortConfig | None = None) -> Undistorter:
    """The (cached) undistorter of a camera under ``cfg``: maps are built once per camera."""
    cfg = cfg or UndistortConfig()
    key = (type(camera).__name__, tuple(camera.params), camera.width, camera.height, cfg.balance, cfg.fov_scale)
    if key not in _CACHE:
        if len(_CACHE) > 32:
            _CACHE.clear()
        _CACHE[key] = Undistorter(camera, new_camera_matrix(camera, cfg), camera.width, camera.height)
    return _CACHE[key]


# ------------------------------------------------------------------ points and boxes


def fisheye_to_undistorted_points(uv, camera, K_new) -> np.ndarray:
    """(N, 2) fisheye pixels -> (N, 2) pixels of the pinhole image with intrinsics K_new.
    Pixels whose ray does not point in front of the pinhole (theta >= 90 degrees) or lies
    beyond the lens model come back NaN."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    rays = camera.unproject(uv)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = rays[:, 2]
        ok = z > 1e-6
        zs = np.where(ok, z, np.nan)
        out = np.stack([K_new[0, 0] * rays[:, 0] / zs + K_new[0, 2], K_new[1, 1] * rays[:, 1] / zs + K_new[1, 2]], axis=1)
    out[~ok] = np.nan
    return out


def undistorted_to_fisheye_points(uv, camera, K_new) -> np.ndarray:
    """(N, 2) pixels of the pinhole image with intrinsics K_new -> (N, 2) fisheye pixels."""
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    P = np.stack([(uv[:, 0] - K_new[0, 2]) / K_new[0, 0], (uv[:, 1] - K_new[1, 2]) / K_new[1, 1], np.ones(len(uv))], axis=1)
    out, valid = camera.project(P)
    out = out.astype(float)
    out[~valid] = np.nan
    return out


def _box_boundary(boxes_xyxy, n: int):
    """(B, 4n, 2) points along each box's four edges."""
    b = np.asarray(boxes_xyxy, dtype=float).reshape(-1, 4)
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    x0, y0, x1, y1 = (b[:, i:i + 1] for i in range(4))
    top = np.stack([x0 + (x1 - x0) * t, np.broadcast_to(y0, (len(b), n))], axis=-1)
    right = np.stack([np.broadcast_to(x1, (len(b), n)), y0 + (y1 - y0) * t], axis=-1)
    bottom = np.stack([x1 - (x1 - x0) * t, np.broadcast_to(y1, (len(b), n))], axis=-1)
    left = np.stack([np.broadcast_to(x0, (len(b), n)), y1 - (y1 - y0) * t], axis=-1)
    return np.concatenate([top, right, bottom, left], axis=1)


def _map_boxes(boxes_xyxy, fn, size, n):
    b = np.asarray(boxes_xyxy, dtype=float).reshape(-1, 4)
    if not len(b):
        return np.zeros((0, 4))
    pts = _box_boundary(b, n)
    m = fn(pts.reshape(-1, 2)).reshape(len(b), -1, 2)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows: boxes wholly outside
        x0, y0 = np.nanmin(m[..., 0], axis=1), np.nanmin(m[..., 1], axis=1)
        x1, y1 = np.nanmax(m[..., 0], axis=1), np.nanmax(m[..., 1], axis=1)
    out = np.stack([x0, y0, x1, y1], axis=1)
    if size is not None:
        w, h = size
        out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0, w)
        out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0, h)
        empty = (out[:, 2] <= out[:, 0]) | (out[:, 3] <= out[:, 1])
        out[empty] = np.nan
    return out


def fisheye_to_undistorted_boxes(boxes_xyxy, camera, K_new, size=None, n: int = 64) -> np.ndarray:
    """Boxes (B, 4) x0 y0 x1 y1 in fisheye pixels -> the bounding boxes of their mapped
    boundaries in the undistorted image (each edge sampled at ``n`` points).  With
    ``size=(w, h)`` boxes are clipped to the image; a box entirely outside is NaN."""
    return _map_boxes(boxes_xyxy, lambda p: fisheye_to_undistorted_points(p, camera, K_new), size, n)


def undistorted_to_fisheye_boxes(boxes_xyxy, camera, K_new, size=None, n: int = 64) -> np.ndarray:
    """The inverse of :func:`fisheye_to_undistorted_boxes` (undistorted -> fisheye pixels)."""
    return _map_boxes(boxes_xyxy, lambda p: undistorted_to_fisheye_points(p, camera, K_new), size, n)


# ------------------------------------------------------------------ workspace


def undistorted_name(rel: str) -> str:
    """File name of a survey image (path relative to survey/) in ``undistorted/cN/``."""
    return Path(rel).with_suffix(".jpg").name


def write_cameras_yaml(path, undistorters: dict[str, Undistorter], cfg: UndistortConfig) -> None:
    doc = {"balance": float(cfg.balance), "fov_scale": float(cfg.fov_scale), "cameras": {}}
    for name, u in undistorters.items():
        K = u.K_new
        doc["cameras"][name] = {"model": "PINHOLE", "fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]),
                                "cy": float(K[1, 2]), "width": int(u.width), "height": int(u.height),
                                "source_model": "PINHOLE" if u.identity else "OPENCV_FISHEYE"}
    write_text(path, yaml.safe_dump(doc, sort_keys=False))


def load_undistorted_cameras(workspace) -> dict[str, PinholeCamera]:
    """``WORKSPACE/undistorted/cameras.yaml`` as pinhole cameras by name."""
    path = _workspace(workspace).undistorted / "cameras.yaml"
    if not path.is_file():
        raise VatError(path, "not found (run `vat undistort WORKSPACE` first)")
    try:
        doc = yaml.safe_load(path.read_text())
        return {n: PinholeCamera(int(c["width"]), int(c["height"]), float(c["fx"]), float(c["fy"]), float(c["cx"]),
                                 float(c["cy"])) for n, c in doc["cameras"].items()}
    except (yaml.YAMLError, KeyError, TypeError, ValueError, AttributeError) as e:
        raise VatError(path, f"not a valid cameras.yaml ({type(e).__name__}: {e})") from None


def undistort_workspace(workspace, cfg: UndistortConfig | None = None, log=print) -> dict:
    """Undistort every survey image into ``WORKSPACE/undistorted/`` (replaced atomically);
    returns ``{"images": n, "seconds": s, "remap_ms": mean remap time per image}``."""
    cfg = cfg or UndistortConfig()
    workspace = Path(workspace)
    survey = load_survey(workspace)
    unds = {name: undistorter(rc.camera, cfg) for name, rc in survey.cameras.items()}
    total = survey.n_images
    t0 = time.time()
    t_remap = 0.0
    done = 0
    seen: dict[tuple, str] = {}
    with atomic_dir(_workspace(workspace).undistorted) as tmp:
        for name in survey.cameras:
            (tmp / name).mkdir()
        for frame in survey.frames:
            for cam, rel in sorted(frame.images.items()):
                out_name = undistorted_name(rel)
                if (cam, out_name) in seen:
                    raise VatError(survey.root / "frames.csv", f"frame {frame.index}, camera {cam}: image name "
                                   f"{out_name} is used twice ({seen[(cam, out_name)]} and {rel})")
                seen[(cam, out_name)] = rel
                img = read_image(survey, frame, cam)
                t = time.perf_counter()
                try:
                    und = unds[cam].image(img)
                except VatError as e:
                    raise VatError(survey.image_path(frame, cam), e.message) from None
                t_remap += time.perf_counter() - t
                ok, buf = cv2.imencode(".jpg", und, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
                (tmp / cam / out_name).write_bytes(buf.tobytes())
                done += 1
                if done == total or done % max(1, total // 10) == 0:
                    log(f"undistort: {done}/{total} images, {time.time() - t0:.0f} s")
        write_cameras_yaml(tmp / "cameras.yaml", unds, cfg)
    dt = time.time() - t0
    log(f"undistort: wrote {_workspace(workspace).undistorted} ({done} images, balance {cfg.balance}, "
        f"fov_scale {cfg.fov_scale}) in {dt:.1f} s, remap {1000 * t_remap / max(done, 1):.1f} ms per image")
    return {"images": done, "seconds": dt, "remap_ms": 1000 * t_remap / max(done, 1)}
