"""The simulated robot: the Spot CAM+ ring rig, the walk along the route, the capture times,
and the pose and calibration errors a real survey carries."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import R_BODY_CVCAM, FisheyeCamera, make_T, rot_x, rot_y, rot_z, so3_exp
from ..survey import CAMERA_NAMES, RigCamera

BODY_HEIGHT = 0.52  # m, Spot's body frame above the ground when walking
RING_HEIGHT = 0.23  # m, ring cameras above the body origin (Spot CAM+ on the back)
RING_RADIUS = 0.11  # m
RING_X = 0.10  # m, the payload sits slightly forward of the body origin

# Published Spot CAM+ ring calibrations (1920x1080, Kannala-Brandt); the other three ring
# cameras get values of the same kind, varied by a few pixels as real units are.
_SPOT_C1 = (732.680668, 732.483949, 991.069162, 555.717526, -0.0423058809, -0.0172994588, 0.0112229483, -0.0019479573)
_SPOT_C2 = (729.390015, 733.512451, 985.229675, 543.890869, -0.0470598862, -0.0034390844, 0.0035446882, -0.0004189369)
_SPOT_INTRINSICS = {
    "c0": (731.2, 731.9, 968.4, 548.1) + _SPOT_C2[4:],
    "c1": _SPOT_C1,
    "c2": _SPOT_C2,
    "c3": (730.5, 732.1, 951.7, 539.5) + _SPOT_C1[4:],
    "c4": (733.9, 734.6, 972.8, 551.3) + _SPOT_C2[4:],
}


def camera_yaw(name: str) -> float:
    """Yaw (radians, body frame, counter-clockwise from forward) of a ring camera: c2 looks
    forward, c1 and c0 to the left, c3 and c4 to the right, 72 degrees apart."""
    return np.radians((2 - CAMERA_NAMES.index(name)) * 72.0)


def spot_cam_rig(scale: float = 1.0, intrinsics: dict | None = None) -> dict[str, RigCamera]:
    """The five-camera ring rig, images of 1920x1080 times ``scale``; ``intrinsics``
    (camera -> (fx, fy, cx, cy, k1..k4) at 1920x1080) replaces the Spot CAM+ values of the
    cameras it names."""
    rig = {}
    for name in CAMERA_NAMES:
        cam = FisheyeCamera(1920, 1080, *(intrinsics or {}).get(name, _SPOT_INTRINSICS[name]))
        if scale != 1.0:
            cam = cam.scaled(scale)
        yaw = camera_yaw(name)
        R = rot_z(yaw) @ R_BODY_CVCAM
        t = [RING_X + RING_RADIUS * np.cos(yaw), RING_RADIUS * np.sin(yaw), RING_HEIGHT]
        rig[name] = RigCamera(name, cam, make_T(R, t))
    return rig


@dataclass
class Trajectory:
    """Piecewise motion: walk each route segment, turn in place at each waypoint."""
    times: np.ndarray  # knot times (s)
    xy: np.ndarray  # (K, 2)
    yaw: np.ndarray  # (K,), unwrapped

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def pose(self, t: float) -> np.ndarray:
        """T_vision_body at time t (with a small gait bob and sway)."""
        x = np.interp(t, self.times, self.xy[:, 0])
        y = np.interp(t, self.times, self.xy[:, 1])
        yaw = np.interp(t, self.times, self.yaw)
        # Trot at about 1.8 Hz: the body bobs a centimetre and sways under a degree.
        z = BODY_HEIGHT + 0.01 * np.sin(2 * np.pi * 1.8 * t)
        roll = np.radians(0.6) * np.sin(2 * np.pi * 0.9 * t)
        pitch = np.radians(0.5) * np.sin(2 * np.pi * 1.8 * t + 0.7)
        return make_T(rot_z(yaw) @ rot_y(pitch) @ rot_x(roll), [x, y, z])

    def distance_walked(self, t: float) -> float:
        seg = np.linalg.norm(np.diff(self.xy, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        return float(np.interp(t, self.times, cum))


def plan_trajectory(route: np.ndarray, speed: float, yaw_rate: float) -> Trajectory:
    times, xys, yaws = [0.0], [route[0]], []
    heading = np.arctan2(*(route[1] - route[0])[::-1])
    yaws.append(heading)
    t = 0.0
    for i in range(len(route) - 1):
        d = route[i + 1] - route[i]
        h = np.arctan2(d[1], d[0])
        turn = (h - heading + np.pi) % (2 * np.pi) - np.pi
        if abs(turn) > 1e-9:
            t += abs(turn) / yaw_rate
            heading = heading + turn
            times.append(t)
            xys.append(route[i])
            yaws.append(heading)
        t += np.linalg.norm(d) / speed
        times.append(t)
        xys.append(route[i + 1])
        yaws.append(heading)
    return Trajectory(np.array(times), np.array(xys, dtype=float), np.array(yaws))


def capture_times(duration: float, fps: float, drop_prob: float, rng: np.random.Generator) -> np.ndarray:
    """Log points at up to ``fps`` with a little jitter; some fail and leave irregular gaps,
    as the thesis' Spot CAM+ logging did."""
    n = int(np.floor(duration * fps)) + 1
    t = np.arange(n) / fps + rng.uniform(-0.04, 0.04, n) / fps
    t = np.clip(t, 0.0, duration)
    keep = rng.random(n) >= drop_prob
    keep[0] = True
    t = t[keep]
    return np.maximum.accumulate(t + np.arange(len(t)) * 1e-6)


def noisy_poses(T_true: list[np.ndarray], walked: np.ndarray, noise: dict, rng) -> list[np.ndarray]:
    """Poses as a real odometry reports them: random-walk drift growing with the distance
    walked, plus white noise.  Exact copies when the noise is off."""
    drift_xy = np.zeros(2)
    drift_yaw = 0.0
    out = []
    prev = 0.0
    for T, w in zip(T_true, walked):
        step = max(w - prev, 0.0)
        prev = w
        drift_xy += rng.normal(0, noise["drift_per_m"] * np.sqrt(step) + 1e-12, 2) if noise["drift_per_m"] else 0
        if noise["yaw_drift_deg_per_m"]:
            drift_yaw += np.radians(rng.normal(0, noise["yaw_drift_deg_per_m"] * np.sqrt(step) + 1e-12))
        T_err = make_T(rot_z(drift_yaw), [drift_xy[0], drift_xy[1], 0.0])
        Tn = T_err @ T
        if noise["position_sigma"]:
            Tn = Tn.copy()
            Tn[:3, 3] += rng.normal(0, noise["position_sigma"], 3)
        out.append(Tn)
    return out


def noisy_rig(rig: dict[str, RigCamera], noise: dict, rng) -> dict[str, RigCamera]:
    """The rig calibration the survey carries: focal lengths and mounting rotations off by
    the configured amounts (the factory calibration the thesis had to live with)."""
    out = {}
    for name, rc in rig.items():
        cam = rc.camera
        T = rc.T_body_camera.copy()
        if noise["calib_focal_rel"]:
            f = 1 + rng.normal(0, noise["calib_focal_rel"])
            cam = FisheyeCamera(cam.width, cam.height, cam.fx * f, cam.fy * f, cam.cx, cam.cy,
                                cam.k1, cam.k2, cam.k3, cam.k4)
        if noise["calib_rot_deg"]:
            T[:3, :3] = T[:3, :3] @ so3_exp(np.radians(rng.normal(0, noise["calib_rot_deg"], 3)))
        out[name] = RigCamera(name, cam, T)
    return out
