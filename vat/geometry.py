"""All of vat's geometry: rigid transforms, quaternions, the fisheye camera model.

Conventions (the same as Spot's SDK and COLMAP):

* A transform ``T_a_b`` is a 4x4 matrix that maps points from frame ``b`` into frame ``a``:
  ``p_a = T_a_b @ p_b``.  Frames: ``vision`` (Spot's inertial frame, metres, z up),
  ``body`` (the robot, x forward, y left, z up), and one frame per camera (OpenCV axes:
  x right, y down, z forward).
* COLMAP's ``cam_from_world`` is ``T_camera_vision`` = inverse of ``T_vision_camera``.
* Quaternions are ``(w, x, y, z)``, unit norm, as in COLMAP's text format.
* The camera model is ``OPENCV_FISHEYE`` (Kannala-Brandt with k1..k4), the model of
  ``cv2.fisheye`` and of Spot CAM+'s published calibration.  Params ``fx fy cx cy k1 k2 k3 k4``.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

# ----------------------------------------------------------------------------- SE(3)


def quat_to_rotmat(q_wxyz) -> np.ndarray:
    """Unit quaternion (w, x, y, z) to a 3x3 rotation matrix."""
    w, x, y, z = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rotmat_to_quat(R) -> np.ndarray:
    """3x3 rotation matrix to a unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def make_T(R=None, t=None) -> np.ndarray:
    """4x4 transform from a rotation matrix and a translation (metres)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def T_from_quat_t(q_wxyz, t) -> np.ndarray:
    return make_T(quat_to_rotmat(q_wxyz), t)


def quat_t_from_T(T) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T, dtype=float)
    return rotmat_to_quat(T[:3, :3]), T[:3, 3].copy()


def invert_T(T) -> np.ndarray:
    """Inverse of a rigid transform, exactly (R^T, -R^T t)."""
    T = np.asarray(T, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    return make_T(R.T, -R.T @ t)


def transform_points(T_a_b, points_b) -> np.ndarray:
    """Apply ``T_a_b`` to an (N, 3) array of points given in frame b."""
    P = np.asarray(points_b, dtype=float)
    return P @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=float)


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


def yaw_of(R) -> float:
    """Heading (radians) of the x axis of a rotation matrix, projected on the ground plane."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def is_rotation(R, tol=1e-6) -> bool:
    R = np.asarray(R, dtype=float)
    return R.shape == (3, 3) and np.allclose(R.T @ R, np.eye(3), atol=tol) and np.linalg.det(R) > 0


def so3_exp(w) -> np.ndarray:
    """Rotation matrix of a rotation vector (axis * angle, radians)."""
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w)
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def rotation_angle_deg(R) -> float:
    """The angle (degrees) of a rotation matrix."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


# Rotation from the body frame (x fwd, y left, z up) to a forward-looking OpenCV camera
# (x right, y down, z fwd): columns are the camera axes expressed in the body frame.
R_BODY_CVCAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def cam_from_world(T_vision_body, T_body_camera) -> np.ndarray:
    """COLMAP's ``cam_from_world`` (4x4) for one camera of the rig at one robot pose."""
    return invert_T(T_vision_body @ T_body_camera)


# ---------------------------------------------------------------------- fisheye model


def pixel_rays(camera, step: int = 1) -> np.ndarray:
    """Unit rays (H/step, W/step, 3) through the pixel centres of any camera model with an
    ``unproject``, as float32."""
    us = np.arange(0, camera.width, step, dtype=float) + 0.5 * step - 0.5
    vs = np.arange(0, camera.height, step, dtype=float) + 0.5 * step - 0.5
    U, V = np.meshgrid(us, vs)
    rays = camera.unproject(np.stack([U.ravel(), V.ravel()], axis=1))
    return rays.reshape(len(vs), len(us), 3).astype(np.float32)


@lru_cache(maxsize=256)
def _max_theta(k1, k2, k3, k4) -> float:
    th = np.linspace(0, np.pi * 0.999, 4000)
    t2 = th * th
    d = np.diff(th * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))))
    bad = np.nonzero(d <= 0)[0]
    return float(th[bad[0]] if len(bad) else th[-1])


@dataclass(frozen=True)
class FisheyeCamera:
    """An ``OPENCV_FISHEYE`` camera: equidistant projection with the polynomial
    theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8), in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0

    @property
    def params(self) -> list[float]:
        """Parameters in COLMAP's order: fx, fy, cx, cy, k1, k2, k3, k4."""
        return [self.fx, self.fy, self.cx, self.cy, self.k1, self.k2, self.k3, self.k4]

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def D(self) -> np.ndarray:
        """Distortion vector in ``cv2.fisheye``'s layout (4, 1)."""
        return np.array([self.k1, self.k2, self.k3, self.k4], dtype=float).reshape(4, 1)

    def distort_theta(self, theta):
        t2 = theta * theta
        return theta * (1 + t2 * (self.k1 + t2 * (self.k2 + t2 * (self.k3 + t2 * self.k4))))

    def max_theta(self) -> float:
        """Largest incidence angle (radians) where theta_d(theta) is still increasing, capped
        just below 180 degrees: beyond it the model is not invertible."""
        return _max_theta(self.k1, self.k2, self.k3, self.k4)

    def project(self, points_cam) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) points in the camera frame to (N, 2) pixels.

        Returns ``(uv, valid)``; ``valid`` is False for points at the centre of projection
        or beyond the model's invertible field of view.  Unlike ``cv2.fisheye.projectPoints``
        this also handles points with z <= 0 (theta over 90 degrees) correctly."""
        P = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        x, y, z = P[:, 0], P[:, 1], P[:, 2]
        rxy = np.hypot(x, y)
        theta = np.arctan2(rxy, z)
        theta_d = self.distort_theta(theta)
        # the same operations as theta_d / rxy off the axis and 1 / max(z, 1e-12) on it,
        # each computed only where it is used (the model stage projects millions of points)
        near = rxy > 1e-12
        scale = np.maximum(z, 1e-12)
        with np.errstate(invalid="ignore", divide="ignore"):
            np.divide(1.0, scale, out=scale)
            np.divide(theta_d, rxy, out=scale, where=near)
        uv = np.empty((len(P), 2))
        for col, a, f, c in ((0, x, self.fx, self.cx), (1, y, self.fy, self.cy)):
            out = uv[:, col]
            np.multiply(a, f, out=out)
            out *= scale
            out += c
        # a point away from the centre of projection: |(x, y, z)| > 1e-12, which holds
        # wherever rxy or |z| does; the hypotenuse is needed only where neither does
        valid = near | (np.abs(z) > 1e-12)
        if not valid.all():
            rest = ~valid
            valid[rest] = np.hypot(rxy[rest], z[rest]) > 1e-12
        valid &= theta < self.max_theta()
        return uv, valid

    def unproject(self, uv) -> np.ndarray:
        """Unit rays (N, 3) in the camera frame for (N, 2) pixels (inverse of ``project``).

        theta_d -> theta by Newton's method; pixels beyond the invertible field of view get
        NaN rays."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        mx = (uv[:, 0] - self.cx) / self.fx
        my = (uv[:, 1] - self.cy) / self.fy
        theta_d = np.hypot(mx, my)
        theta = theta_d.copy()
        for _ in range(12):
            t2 = theta * theta
            f = self.distort_theta(theta) - theta_d
            df = 1 + t2 * (3 * self.k1 + t2 * (5 * self.k2 + t2 * (7 * self.k3 + t2 * 9 * self.k4)))
            theta = theta - f / df
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(theta_d > 1e-12, np.sin(theta) / theta_d, 1.0)
        rays = np.stack([mx * s, my * s, np.cos(theta)], axis=1)
        bad = (theta < 0) | (theta > self.max_theta()) | (np.abs(self.distort_theta(theta) - theta_d) > 1e-6)
        rays[bad] = np.nan
        return rays

    def pixel_rays(self, step: int = 1) -> np.ndarray:
        """Unit rays (H/step, W/step, 3) through pixel centres, as float32."""
        return pixel_rays(self, step)

    def scaled(self, factor: float) -> "FisheyeCamera":
        """The same lens at another image resolution (pixel centres kept consistent)."""
        return FisheyeCamera(
            int(round(self.width * factor)), int(round(self.height * factor)),
            self.fx * factor, self.fy * factor,
            (self.cx + 0.5) * factor - 0.5, (self.cy + 0.5) * factor - 0.5,
            self.k1, self.k2, self.k3, self.k4)


def project_points(camera: FisheyeCamera, cam_from_world_T, points_world):
    """Project world points through a camera pose; returns (uv, valid) where valid also
    requires the point to be in front of the camera's principal plane (z > 0)."""
    P = transform_points(cam_from_world_T, points_world)
    uv, valid = camera.project(P)
    return uv, valid & (P[:, 2] > 0)


def box_corners(center, size_lwh, yaw) -> np.ndarray:
    """The 8 corners (8, 3) of a yaw-oriented box: ``center`` is the centre of its base
    footprint at ground height ``center[2]`` (the box spans z .. z + height)."""
    L, W, H = size_lwh
    cx, cy, cz = center
    xs = np.array([-1, 1, 1, -1, -1, 1, 1, -1]) * L / 2
    ys = np.array([-1, -1, 1, 1, -1, -1, 1, 1]) * W / 2
    zs = np.array([0, 0, 0, 0, 1, 1, 1, 1]) * H
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([cx + c * xs - s * ys, cy + s * xs + c * ys, cz + zs], axis=1)


def footprint(center_xy, length, width, yaw) -> np.ndarray:
    """Ground footprint polygon (4, 2), counter-clockwise, of a yaw-oriented box."""
    return box_corners([center_xy[0], center_xy[1], 0.0], (length, width, 0.0), yaw)[:4, :2]


def footprints(centres_xy, length, width, yaw) -> np.ndarray:
    """``footprint`` of a box at each of the centres (C, 2): (C, 4, 2), every corner the
    same float ``footprint`` gives for that centre alone."""
    ctr = np.asarray(centres_xy, float).reshape(-1, 2)
    xs = np.array([-1, 1, 1, -1]) * length / 2
    ys = np.array([-1, -1, 1, 1]) * width / 2
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([ctr[:, :1] + c * xs - s * ys, ctr[:, 1:] + s * xs + c * ys], axis=2)


def convex_overlap_area(a, b) -> float:
    """Area (m^2) of the intersection of two convex polygons ((N, 2) vertices,
    counter-clockwise, e.g. footprints): ``a`` clipped by each edge of ``b``."""
    out = [np.asarray(p, float) for p in a]
    b = np.asarray(b, float)
    for i in range(len(b)):
        if not out:
            return 0.0
        p0, p1 = b[i], b[(i + 1) % len(b)]
        e = p1 - p0

        def side(q):
            return e[0] * (q[1] - p0[1]) - e[1] * (q[0] - p0[0])  # > 0: left of the edge, inside
        inp, out = out, []
        for k in range(len(inp)):
            cur, nxt = inp[k], inp[(k + 1) % len(inp)]
            sc, sn = side(cur), side(nxt)
            if sc >= 0:
                out.append(cur)
            if (sc >= 0) != (sn >= 0):
                out.append(cur + (nxt - cur) * (sc / (sc - sn)))
    return polygon_area(np.array(out)) if len(out) >= 3 else 0.0


def convex_polygons_apart(a, bs, gap: float = 1e-9) -> np.ndarray:
    """Whether convex polygon ``a`` ((N, 2), or C of them (C, N, 2)) and each of ``bs``
    ((M, K, 2)) lie apart: (M,), or (C, M).  Apart: a line along an edge of one has every
    vertex of the other beyond it by more than ``gap`` (m; the separating axis theorem:
    two convex polygons are disjoint exactly when such an edge exists).  Polygons that
    touch or overlap are not apart, so their overlap is 0 wherever this says True.  Either
    winding."""
    a = np.asarray(a, float)
    one = a.ndim == 2
    A = a[None] if one else a
    B = np.asarray(bs, float).reshape(-1, *np.shape(bs)[-2:])

    def edges(P):  # (.., n, 2) edge vectors, their lengths, and +1 where inside is left (counter-clockwise)
        nxt = np.r_[1:P.shape[-2], 0]
        e = P[..., nxt, :] - P
        turn = np.sign(np.sum(P[..., 0] * P[..., nxt, 1] - P[..., 1] * P[..., nxt, 0], axis=-1))
        return e, np.linalg.norm(e, axis=-1), turn

    def beyond(P, eP, nP, tP, Q):  # some edge of each P (.., n) has every vertex of Q (.., k) outside it
        d = Q[..., None, :, :] - P[..., :, None, :]  # (.., n, k, 2)
        left = tP[..., None, None] * (eP[..., :, None, 0] * d[..., 1] - eP[..., :, None, 1] * d[..., 0])
        return (left < -gap * nP[..., None]).all(axis=-1).any(axis=-1)

    eA, nA, tA = edges(A)
    eB, nB, tB = edges(B)
    Ab, Bb = A[:, None], B[None]  # (C, 1, n, 2), (1, M, k, 2)
    out = (beyond(Ab, eA[:, None], nA[:, None], tA[:, None], Bb)
           | beyond(Bb, eB[None], nB[None], tB[None], Ab))
    return out[0] if one else out


def point_polygon_distance(p, poly) -> float:
    """Distance (m) from a 2D point to a convex polygon (0 inside)."""
    poly = np.asarray(poly, float)
    inside = True
    best = np.inf
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ab = b - a
        cross = ab[0] * (p[1] - a[1]) - ab[1] * (p[0] - a[0])
        if cross < 0:
            inside = False
        t = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0, 1)
        best = min(best, float(np.linalg.norm(p - (a + t * ab))))
    return 0.0 if inside else best


def polygon_area(P) -> float:
    """Area of a simple polygon ((N, 2) vertices in order), shoelace formula."""
    P = np.asarray(P, float)
    return float(0.5 * abs(np.dot(P[:, 0], np.roll(P[:, 1], -1)) - np.dot(P[:, 1], np.roll(P[:, 0], -1))))


def heading_error_deg(yaw_a, yaw_b, symmetry_deg=180.0) -> float:
    """Smallest angle between two headings, modulo the object's symmetry (a container
    looks the same turned by 180 degrees)."""
    d = (np.degrees(yaw_a - yaw_b)) % symmetry_deg
    return float(min(d, symmetry_deg - d))


# ---------------------------------------------------------------------- pinhole model


@dataclass(frozen=True)
class PinholeCamera:
    """A COLMAP ``PINHOLE`` camera (no distortion): params ``fx fy cx cy`` in pixels.  Used
    for already undistorted photographs (e.g. the Strecha sets); same interface as
    :class:`FisheyeCamera`."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @property
    def params(self) -> list[float]:
        """Parameters in COLMAP's order: fx, fy, cx, cy."""
        return [self.fx, self.fy, self.cx, self.cy]

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def D(self) -> np.ndarray:
        """No distortion: zeros (4, 1), so code written for ``cv2.fisheye`` still runs."""
        return np.zeros((4, 1))

    def max_theta(self) -> float:
        """A pinhole sees strictly less than 90 degrees off its axis."""
        return float(np.pi / 2)

    def project(self, points_cam) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) camera-frame points to (N, 2) pixels; ``valid`` is False for
        points on or behind the principal plane (z <= 0), whose pixels are meaningless."""
        P = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        z = P[:, 2]
        valid = z > 1e-12
        zs = np.where(valid, z, 1.0)
        uv = np.stack([self.fx * P[:, 0] / zs + self.cx, self.fy * P[:, 1] / zs + self.cy], axis=1)
        return uv, valid

    def unproject(self, uv) -> np.ndarray:
        """Unit rays (N, 3) in the camera frame for (N, 2) pixels."""
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        rays = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy,
                         np.ones(len(uv))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def pixel_rays(self, step: int = 1) -> np.ndarray:
        """Unit rays (H/step, W/step, 3) through pixel centres, as float32."""
        return pixel_rays(self, step)

    def scaled(self, factor: float) -> "PinholeCamera":
        """The same camera at another image resolution (pixel centres kept consistent)."""
        return PinholeCamera(
            int(round(self.width * factor)), int(round(self.height * factor)),
            self.fx * factor, self.fy * factor,
            (self.cx + 0.5) * factor - 0.5, (self.cy + 0.5) * factor - 0.5)


def camera_model_name(camera) -> str:
    """COLMAP's model name of a vat camera: ``OPENCV_FISHEYE`` or ``PINHOLE``."""
    return "PINHOLE" if isinstance(camera, PinholeCamera) else "OPENCV_FISHEYE"


def rigid3d_from_T(T):
    """A 4x4 transform as a ``pycolmap.Rigid3d`` (pycolmap's quaternions are x, y, z, w)."""
    import pycolmap
    T = np.asarray(T, dtype=float)
    return pycolmap.Rigid3d(pycolmap.Rotation3d(T[:3, :3]), T[:3, 3].copy())


def pycolmap_camera(camera: FisheyeCamera, camera_id: int = 1):
    """The same camera as a ``pycolmap.Camera`` (model OPENCV_FISHEYE)."""
    import pycolmap
    cam = pycolmap.Camera(model="OPENCV_FISHEYE", width=camera.width, height=camera.height, params=camera.params)
    cam.camera_id = camera_id
    return cam
