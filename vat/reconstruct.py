"""Reconstruction: masked SIFT features of each track, matched with the known rig poses,
triangulated and refined (structure only) in pycolmap.

in:  ``WORKSPACE/survey`` (rig, frames with ``T_vision_body``, images) and per-camera tracks
     ``WORKSPACE/tracks/cN.txt`` (MOTChallenge; frame = survey frame index + 1), or any
     folder of such files (``truth/mot`` for the ground-truth tracks, as the thesis did).
out: ``WORKSPACE/sparse/``  a COLMAP model (cameras, images, points3D, rigs, frames) with
     the survey's poses untouched: one rig (the ring cameras, reference sensor c2 when the
     rig has it), one frame per capture; plus ``track_links.json`` (which tracks, of which
     cameras, share points) and ``point_tracks.json`` (the tracks that observed each point).
     ``WORKSPACE/clouds/``  one PLY per track (``c1_3.ply``: x y z, colour, point3D_id,
     error, n_tracks) and ``all.ply``; ``index.json`` lists them.

Steps (each timed, see ``tools/bench_reconstruct.py``):

1. features: OpenCV SIFT (RootSIFT descriptors) on the crop of every (enlarged) track box,
   not on the whole image; overlapping boxes share one crop.  Each keypoint belongs to
   every track whose enlarged box holds it.
2. matching: the same track over the next ``frame_window - 1`` frames (the thesis' triples)
   and at a few farther offsets (baseline); brute force, Lowe ratio ``cfg.ratio``, mutual
   nearest neighbours; then the epipolar constraint from the known poses: a match is kept
   when it lies within ``cfg.epipolar_px`` of its epipolar line in both images (fisheye:
   the angle to the epipolar plane times the focal length, i.e. the distance on the
   undistorted tangent plane in pixels; pinhole: the exact pixel distance).
   Across cameras (and between different tracks of one camera), track pairs are found
   from a first triangulation: track A's points projected into camera B's images at the
   survey poses must fall inside track B's boxes; the views of B are matched against the
   view of A that looks at those points from the most similar direction.
3. triangulation: matches are joined into feature tracks (union-find); each is triangulated
   with ``pycolmap.estimate_triangulation`` (LO-RANSAC, reprojection residual, fixed poses)
   and kept when its largest triangulation angle reaches ``cfg.min_tri_angle_deg``.
4. bundle adjustment: structure only (poses, rig and intrinsics constant), Cauchy loss;
   then ``cfg.ba_refine`` frees intrinsics, rig and frame poses (under survey position
   priors; by default unless rig.yaml declares the poses exact, see
   :func:`resolve_ba_refine` and :func:`bundle_adjust`);
   then points with a large reprojection error are dropped, and per track the occluder
   test drops points that lie in front of the plane of the track's dominant face (see
   ``_occluder_votes``).
"""
from __future__ import annotations

import math
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import ReconstructConfig
from .errors import VatError
from .geometry import PinholeCamera, camera_model_name, invert_T
from .io import atomic_dir, write_json
from .mot import read_mot
from .survey import Survey, load_survey

# Settings that are not (yet) in ReconstructConfig; keyword arguments of reconstruct().
DEFAULTS = dict(
    box_margin=0.10,          # track boxes are enlarged by this fraction (each side) for features
    max_crop_side=2000,       # crops larger than this are downscaled for SIFT (Strecha: 3072 px)
    max_features=4000,        # strongest SIFT keypoints kept per crop
    far_offsets=(4, 8),       # extra pairs within a track, in track positions, for baseline
    cross_views=2,            # views of track A matched against each view of a linked track B
    cross_min_frac=0.25,      # share of A's projected points inside B's box to link A and B
    cross_max_angle_deg=35.0,  # viewing directions of two cross-track views must agree
    tri_max_error_px=2.0,     # RANSAC reprojection threshold of the triangulation
    ba_loss_scale_px=1.0,     # Cauchy scale
    max_error_px=3.0,         # points with a larger mean reprojection error after BA are dropped
    max_depth_m=80.0,         # points farther than this from every observing camera are dropped
    occluder_filter=True,
    occluder_rel_tol=0.05,    # a point nearer than its track's dominant face plane by this share of its range is an occluder
    refine_points_only=True,  # legacy: False = ba_refine "focal,extra" (the BA itself: ReconstructConfig.ba_refine)
    ba_min_frame_obs=30,      # pose refinement: frames observing fewer points stay constant
    ba_min_camera_obs=200,    # intrinsics refinement: cameras with fewer observations stay constant
    ba_max_rotation_change_deg=3.0,  # a refining BA that turns a frame more than this is rejected (flip guard)
    ba_max_position_change_m=1.0,    # ... or moves a camera centre more than this
    ref_sensor="c2",
)


# ----------------------------------------------------------------------------- data


@dataclass
class ImageData:
    image_id: int
    frame_index: int
    cam: str
    path: Path
    boxes: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)  # track -> x0,y0,x1,y1
    xy: np.ndarray = None           # (N, 2) keypoints, OpenCV pixel convention (centre of pixel 0 = 0)
    desc: np.ndarray = None         # (N, 128) float32 RootSIFT
    members: dict[tuple[str, int], np.ndarray] = field(default_factory=dict)  # track -> feature indices
    rays: np.ndarray = None         # (N, 3) unit rays in the camera frame
    cfw: np.ndarray = None          # 4x4 cam_from_world
    area: float = 1.0               # image width * height, pixels


def _track_name(key) -> str:
    return f"{key[0]}:{key[1]}"


def load_tracks(survey: Survey, tracks_dir: Path, log=print) -> dict[str, np.ndarray]:
    """Per camera the MOT rows (frame, id, x, y, w, h, ...) of ``tracks_dir/<cam>.txt``."""
    tracks_dir = Path(tracks_dir)
    if not tracks_dir.is_dir():
        raise VatError(tracks_dir, "tracks folder not found (expected one MOTChallenge file per camera, c0.txt ...)")
    out = {}
    for cam in survey.cameras:
        p = tracks_dir / f"{cam}.txt"
        if p.is_file():
            out[cam] = read_mot(p)
    if not out:
        raise VatError(tracks_dir, f"no track files for the rig's cameras ({', '.join(f'{c}.txt' for c in survey.cameras)})")
    return out


def _enlarge(box, margin, w, h):
    x0, y0, x1, y1 = box
    mx, my = margin * (x1 - x0) + 2, margin * (y1 - y0) + 2
    return np.array([max(0.0, x0 - mx), max(0.0, y0 - my), min(w - 1.0, x1 + mx), min(h - 1.0, y1 + my)])


def _merge_rects(rects):
    """Union of overlapping rectangles, repeated until none overlap."""
    rects = [r.copy() for r in rects]
    merged = True
    while merged:
        merged = False
        out = []
        while rects:
            r = rects.pop()
            i = 0
            while i < len(rects):
                q = rects[i]
                if r[0] <= q[2] and q[0] <= r[2] and r[1] <= q[3] and q[1] <= r[3]:
                    r = np.array([min(r[0], q[0]), min(r[1], q[1]), max(r[2], q[2]), max(r[3], q[3])])
                    rects.pop(i)
                    merged = True
                else:
                    i += 1
            out.append(r)
        rects = out
    return rects


# ------------------------------------------------------------------------ features


def extract_features(images: list[ImageData], survey: Survey, opts: dict, log=print):
    """SIFT on the crops of the enlarged track boxes of every image (RootSIFT descriptors)."""
    import cv2
    sift = cv2.SIFT_create(nfeatures=int(opts["max_features"]))
    t0 = time.perf_counter()
    n_with = [im for im in images if im.boxes]
    for k, im in enumerate(n_with):
        cam = survey.cameras[im.cam].camera
        gray = cv2.imread(str(im.path), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise VatError(im.path, f"cannot be read as an image (frame {im.frame_index}, camera {im.cam})")
        H, W = gray.shape
        big = {key: _enlarge(b, opts["box_margin"], W, H) for key, b in im.boxes.items()}
        xy_all, desc_all = [], []
        for r in _merge_rects(list(big.values())):
            x0, y0 = int(math.floor(r[0])), int(math.floor(r[1]))
            x1, y1 = int(math.ceil(r[2])) + 1, int(math.ceil(r[3])) + 1
            crop = gray[y0:y1, x0:x1]
            if crop.shape[0] < 16 or crop.shape[1] < 16:
                continue
            s = min(1.0, opts["max_crop_side"] / max(crop.shape))
            if s < 1.0:
                crop = cv2.resize(crop, (max(1, round(crop.shape[1] * s)), max(1, round(crop.shape[0] * s))),
                                  interpolation=cv2.INTER_AREA)
            kps, desc = sift.detectAndCompute(crop, None)
            if desc is None or not kps:
                continue
            pts = np.array([kp.pt for kp in kps], dtype=np.float64)
            if s < 1.0:  # pixel centres stay consistent under the resize
                pts = (pts + 0.5) / s - 0.5
            xy_all.append(pts + [x0, y0])
            desc_all.append(desc)
        if xy_all:
            xy = np.concatenate(xy_all)
            desc = np.concatenate(desc_all).astype(np.float32)
            desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)   # RootSIFT
            desc = np.sqrt(desc)
        else:
            xy, desc = np.empty((0, 2)), np.empty((0, 128), np.float32)
        im.xy, im.desc = xy, desc
        for key, b in big.items():
            inside = (xy[:, 0] >= b[0]) & (xy[:, 0] <= b[2]) & (xy[:, 1] >= b[1]) & (xy[:, 1] <= b[3])
            idx = np.nonzero(inside)[0]
            if len(idx):
                im.members[key] = idx
        im.rays = cam.unproject(xy) if len(xy) else np.empty((0, 3))
        if (k + 1) % 25 == 0 or k + 1 == len(n_with):
            dt = time.perf_counter() - t0
            log(f"reconstruct: features {k + 1}/{len(n_with)} images, {dt:.1f} s ({(k + 1) / max(dt, 1e-9):.1f} images/s)")
    for im in images:
        if im.xy is None:
            im.xy, im.desc, im.rays = np.empty((0, 2)), np.empty((0, 128), np.float32), np.empty((0, 3))


# ------------------------------------------------------------------------ matching


def _skew(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def epipolar_distance_px(im1: ImageData, im2: ImageData, i1, i2, cam1, cam2):
    """Distance (pixels) of matches to their epipolar lines, the larger of both images.

    Pinhole: the exact point-to-line distance in pixels.  Fisheye: the angle between the
    ray and the epipolar plane, times the mean focal length (the distance on the
    undistorted tangent plane, in pixels)."""
    T21 = im2.cfw @ invert_T(im1.cfw)
    R, t = T21[:3, :3], T21[:3, 3]
    if np.linalg.norm(t) < 1e-9:
        return np.full(len(i1), np.inf)
    E = _skew(t / np.linalg.norm(t)) @ R
    if isinstance(cam1, PinholeCamera) and isinstance(cam2, PinholeCamera):
        F = np.linalg.inv(cam2.K).T @ E @ np.linalg.inv(cam1.K)
        x1 = np.c_[im1.xy[i1], np.ones(len(i1))]
        x2 = np.c_[im2.xy[i2], np.ones(len(i2))]
        l2 = x1 @ F.T
        l1 = x2 @ F
        d2 = np.abs(np.sum(l2 * x2, axis=1)) / np.maximum(np.hypot(l2[:, 0], l2[:, 1]), 1e-12)
        d1 = np.abs(np.sum(l1 * x1, axis=1)) / np.maximum(np.hypot(l1[:, 0], l1[:, 1]), 1e-12)
        return np.maximum(d1, d2)
    r1, r2 = im1.rays[i1], im2.rays[i2]
    n2 = r1 @ E.T          # epipolar plane normals in camera 2
    n1 = r2 @ E            # and in camera 1
    s2 = np.abs(np.sum(n2 * r2, axis=1)) / np.maximum(np.linalg.norm(n2, axis=1), 1e-12)
    s1 = np.abs(np.sum(n1 * r1, axis=1)) / np.maximum(np.linalg.norm(n1, axis=1), 1e-12)
    f1 = 0.5 * (cam1.fx + cam1.fy)
    f2 = 0.5 * (cam2.fx + cam2.fy)
    return np.maximum(np.arcsin(np.clip(s1, 0, 1)) * f1, np.arcsin(np.clip(s2, 0, 1)) * f2)


def _cheirality(im1, im2, i1, i2, max_depth):
    """Midpoint triangulation of each match: True where the point lies in front of both
    cameras and within max_depth."""
    C1 = invert_T(im1.cfw)[:3, 3]
    C2 = invert_T(im2.cfw)[:3, 3]
    d1 = im1.rays[i1] @ invert_T(im1.cfw)[:3, :3].T
    d2 = im2.rays[i2] @ invert_T(im2.cfw)[:3, :3].T
    b = C2 - C1
    a11 = np.sum(d1 * d1, 1)
    a12 = -np.sum(d1 * d2, 1)
    a22 = np.sum(d2 * d2, 1)
    r1 = d1 @ b
    r2 = -(d2 @ b)
    det = a11 * a22 - a12 * a12
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    s = (r1 * a22 - a12 * r2) / det
    u = (a11 * r2 - a12 * r1) / det
    return ok & (s > 0) & (u > 0) & (s < max_depth) & (u < max_depth)


def match_pair(im1: ImageData, idx1, im2: ImageData, idx2, survey, cfg, opts, matcher):
    """Ratio-test, mutual, epipolar-verified matches between two feature subsets; (M, 2)
    array of feature indices (in im1, in im2)."""
    if len(idx1) < 2 or len(idx2) < 2:
        return np.empty((0, 2), int)
    d1, d2 = im1.desc[idx1], im2.desc[idx2]
    m12 = matcher.knnMatch(d1, d2, k=2)
    m21 = matcher.knnMatch(d2, d1, k=1)
    best21 = np.full(len(idx2), -1)
    for m in m21:
        if m:
            best21[m[0].queryIdx] = m[0].trainIdx
    pairs = []
    for m in m12:
        if len(m) == 2 and m[0].distance < cfg.ratio * m[1].distance and best21[m[0].trainIdx] == m[0].queryIdx:
            pairs.append((m[0].queryIdx, m[0].trainIdx))
    if not pairs:
        return np.empty((0, 2), int)
    p = np.array(pairs)
    i1, i2 = idx1[p[:, 0]], idx2[p[:, 1]]
    cam1, cam2 = survey.cameras[im1.cam].camera, survey.cameras[im2.cam].camera
    good = epipolar_distance_px(im1, im2, i1, i2, cam1, cam2) <= cfg.epipolar_px
    good &= _cheirality(im1, im2, i1, i2, opts["max_depth_m"])
    return np.stack([i1[good], i2[good]], axis=1)


def intra_track_pairs(images, tracks, cfg, opts):
    """(image_a, image_b, track, track) pairs: each track with its next frame_window-1
    views (the thesis' consecutive triples) and at far_offsets (baseline)."""
    offsets = sorted(set(range(1, max(2, cfg.frame_window))) | set(int(o) for o in opts["far_offsets"]))
    pairs = set()
    for key, ids in tracks.items():
        for a in range(len(ids)):
            for o in offsets:
                if a + o < len(ids):
                    pairs.add((ids[a], ids[a + o], key, key))
    return sorted(pairs)


# ---------------------------------------------------------------------- feature tracks


class _UnionFind:
    def __init__(self, n):
        self.p = np.arange(n)

    def find(self, a):
        p = self.p
        root = a
        while p[root] != root:
            root = p[root]
        while p[a] != root:
            p[a], a = root, p[a]
        return root

    def union(self, a, b):
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.p[max(ra, rb)] = min(ra, rb)


def build_feature_tracks(images, matches):
    """Connected components of the match graph: list of arrays of (image list index, feature)."""
    offs = np.cumsum([0] + [len(im.xy) for im in images])
    uf = _UnionFind(int(offs[-1]))
    used = set()
    for (a, b), m in matches.items():
        for f1, f2 in m:
            g1, g2 = offs[a] + f1, offs[b] + f2
            uf.union(g1, g2)
            used.add(g1)
            used.add(g2)
    comps = defaultdict(list)
    for g in used:
        comps[uf.find(g)].append(g)
    img_of = np.repeat(np.arange(len(images)), np.diff(offs))
    out = []
    for members in comps.values():
        if len(members) < 2:
            continue
        g = np.array(sorted(members))
        out.append(np.stack([img_of[g], g - offs[img_of[g]]], axis=1))
    return out


# ---------------------------------------------------------------------- triangulation


def _tri_angle_max(centres, X):
    """Largest angle (radians) between the rays from the camera centres to X."""
    v = centres - X
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    c = np.clip(v @ v.T, -1, 1)
    return float(np.arccos(c.min()))


def triangulate(images, comps, pc_cameras, rigid, centres, cfg, opts, log=print):
    """Triangulate every feature track; returns list of (xyz, obs array (k, 2))."""
    import pycolmap
    o = pycolmap.EstimateTriangulationOptions()
    o.min_tri_angle = math.radians(cfg.min_tri_angle_deg)
    o.residual_type = pycolmap.TriangulationResidualType.REPROJECTION_ERROR
    o.ransac.max_error = float(opts["tri_max_error_px"])
    o.ransac.random_seed = 0
    min_angle = math.radians(cfg.min_tri_angle_deg)
    out = []
    t0 = time.perf_counter()
    for k, obs in enumerate(comps):
        pts = np.array([images[i].xy[f] for i, f in obs]) + 0.5  # COLMAP pixel convention
        res = pycolmap.estimate_triangulation(pts, [rigid[i] for i, _ in obs],
                                              [pc_cameras[images[i].cam] for i, _ in obs], o)
        if (k + 1) % 20000 == 0:
            log(f"reconstruct: triangulated {k + 1}/{len(comps)} feature tracks, {time.perf_counter() - t0:.1f} s")
        if res is None:
            continue
        X = np.asarray(res["xyz"], float).reshape(3)
        inl = np.asarray(res["inliers"], bool)
        obs_in = obs[inl]
        if len(obs_in) < 2:
            continue
        # one observation per image: the closest to the projection of X
        best = {}
        for (i, f), p in zip(obs_in, pts[inl]):
            cam = pc_cameras[images[i].cam]
            uv = cam.img_from_cam(rigid[i] * X)
            e = float(np.linalg.norm(np.asarray(uv).reshape(2) - p))
            if i not in best or e < best[i][1]:
                best[i] = (f, e)
        if len(best) < 2:
            continue
        ids = np.array(sorted(best))
        if _tri_angle_max(centres[ids], X) < min_angle:
            continue
        if np.min(np.linalg.norm(centres[ids] - X, axis=1)) > opts["max_depth_m"]:
            continue
        out.append((X, np.array([(i, best[i][0]) for i in ids])))
    return out


# ------------------------------------------------------------------ occluder filter


def _occluder_votes(pt_rows, centres, rel_tol=0.05, iters=200, min_points=8):
    """Per track and image: the dominant plane of the track's points (RANSAC in inverse
    range, ``1 / r = w . ray``, residual ``|r (w . ray) - 1| < rel_tol``) is the container's
    largest visible face, since a container fills its box.  A container is convex, so all
    of its visible surface lies on or behind the plane of any of its visible faces; a
    point nearer than that plane by more than ``rel_tol`` of its range is in front of the
    container (a car, a pallet, the ground before it): an occluder vote.  ``pt_rows`` is
    {image: [(point, xyz), ...]}, ``centres`` the images' camera centres.  Returns ({point: votes}, {point: images
    tested}) for this track."""
    votes, seen = defaultdict(int), defaultdict(int)
    rng = np.random.default_rng(0)  # deterministic: the same model gives the same clouds
    for li, rows in sorted(pt_rows.items()):
        if len(rows) < min_points:
            continue
        pids = [r[0] for r in rows]
        V = np.array([r[1] for r in rows]) - centres[li]
        r = np.linalg.norm(V, axis=1)
        d = V / r[:, None]
        s = np.stack([rng.choice(len(rows), 3, replace=False) for _ in range(iters)])
        A, b = d[s], 1.0 / r[s]
        ok = np.abs(np.linalg.det(A)) > 1e-9
        if not ok.any():
            continue
        W = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]           # (k, 3) plane hypotheses
        inl = np.abs(r[None] * (W @ d.T) - 1.0) < rel_tol               # (k, N)
        best = inl[np.argmax(inl.sum(axis=1))]
        w, *_ = np.linalg.lstsq(d[best], 1.0 / r[best], rcond=None)      # refit on its inliers
        pred = d @ w                                                       # 1 / plane range per ray
        front = (pred > 0) & (r * pred < 1.0 - rel_tol)
        for k, p in enumerate(pids):
            seen[p] += 1
            if front[k]:
                votes[p] += 1
    return votes, seen


# ------------------------------------------------------------------------ writing


def _write_ply(path, xyz, rgb, ids, err, ntr):
    n = len(xyz)
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {n}\n"
              "property double x\nproperty double y\nproperty double z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              "property int point3D_id\nproperty float error\nproperty int n_tracks\nend_header\n")
    dt = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("r", "u1"), ("g", "u1"), ("b", "u1"),
                   ("id", "<i4"), ("e", "<f4"), ("n", "<i4")])
    a = np.empty(n, dt)
    if n:
        a["x"], a["y"], a["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        a["r"], a["g"], a["b"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        a["id"], a["e"], a["n"] = ids, err, ntr
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(a.tobytes())


def read_cloud_ply(path) -> dict:
    """Reads a cloud written by reconstruct: {'xyz', 'rgb', 'point3D_id', 'error', 'n_tracks'}."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int([l for l in data[:end].decode().splitlines() if l.startswith("element vertex")][0].split()[-1])
    dt = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("r", "u1"), ("g", "u1"), ("b", "u1"),
                   ("id", "<i4"), ("e", "<f4"), ("n", "<i4")])
    a = np.frombuffer(data[end:end + n * dt.itemsize], dt)
    return {"xyz": np.stack([a["x"], a["y"], a["z"]], 1), "rgb": np.stack([a["r"], a["g"], a["b"]], 1),
            "point3D_id": a["id"].astype(int), "error": a["e"].astype(float), "n_tracks": a["n"].astype(int)}


# ------------------------------------------------------------------------ the stage


def build_rig_reconstruction(survey: Survey, ref_sensor: str = "c2"):
    """A pycolmap Reconstruction holding the survey's rig, cameras, frames and images (no
    points); returns (reconstruction, {(frame index, cam): image_id}, {cam: camera_id})."""
    import pycolmap
    rec = pycolmap.Reconstruction()
    names = list(survey.cameras)
    ref = ref_sensor if ref_sensor in survey.cameras else names[0]
    cam_ids = {}
    for k, name in enumerate(names, start=1):
        c = survey.cameras[name].camera
        params = list(c.params)
        params[2] += 0.5  # COLMAP: pixel centres at +0.5 (vat/OpenCV: at integers)
        params[3] += 0.5
        rec.add_camera(pycolmap.Camera(model=camera_model_name(c), width=c.width, height=c.height,
                                       params=params, camera_id=k))
        cam_ids[name] = k
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cam_ids[ref]))
    T_body_ref = survey.cameras[ref].T_body_camera
    for name in names:
        if name == ref:
            continue
        s_from_r = invert_T(survey.cameras[name].T_body_camera) @ T_body_ref
        rig.add_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cam_ids[name]),
                       pycolmap.Rigid3d(s_from_r[:3, :]))
    rec.add_rig(rig)
    image_ids = {}
    next_id = 1
    for fid, fr in enumerate(survey.frames, start=1):
        if not fr.images:
            continue
        frame = pycolmap.Frame(frame_id=fid, rig_id=1)
        frame.rig_from_world = pycolmap.Rigid3d(invert_T(fr.T_vision_body @ T_body_ref)[:3, :])
        cams_here = [c for c in names if c in fr.images]
        for c in cams_here:
            frame.add_data_id(pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, cam_ids[c]), next_id + cams_here.index(c)))
        rec.add_frame(frame)
        for c in cams_here:
            rec.add_image(pycolmap.Image(name=fr.images[c], camera_id=cam_ids[c], image_id=next_id, frame_id=fid))
            image_ids[(fr.index, c)] = next_id
            next_id += 1
        rec.register_frame(fid)
    return rec, image_ids, cam_ids


def reconstruct(workspace, cfg: ReconstructConfig | None = None, tracks_dir=None, log=print, **options) -> dict:
    """Runs the reconstruction stage on ``workspace`` (see the module docstring).

    in:  workspace with ``survey/`` and ``tracks/`` (or ``tracks_dir``); cfg (thesis
         defaults); ``options`` override :data:`DEFAULTS` (e.g. ``max_crop_side=1600``).
    out: ``sparse/`` and ``clouds/`` written atomically; returns a summary dict with
         ``num_points3D``, ``mean_reprojection_error``, ``timings`` (s per step),
         ``track_links`` and the paths.
    """
    import cv2
    import pycolmap
    cfg = cfg or ReconstructConfig()
    opts = dict(DEFAULTS)
    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise TypeError(f"reconstruct: unknown option(s) {', '.join(sorted(unknown))}")
    opts.update(options)
    ws = Path(workspace)
    timings = {}
    t_all = time.perf_counter()
    survey = load_survey(ws)
    refine, prior_sigma = resolve_ba_refine(cfg, survey)  # fails before the slow steps on a bad setting
    tdir = Path(tracks_dir) if tracks_dir is not None else ws / "tracks"
    mot = load_tracks(survey, tdir, log)

    rec, image_ids, cam_ids = build_rig_reconstruction(survey, opts["ref_sensor"])
    frames_by_index = {f.index: f for f in survey.frames}
    images: list[ImageData] = []
    lookup = {}
    for fr in survey.frames:
        for c in survey.cameras:
            if c in fr.images:
                im = ImageData(image_ids[(fr.index, c)], fr.index, c, survey.image_path(fr, c))
                im.cfw = survey.cam_from_world(fr, c)
                im.area = float(survey.cameras[c].camera.width * survey.cameras[c].camera.height)
                lookup[(fr.index, c)] = len(images)
                images.append(im)
    skipped = 0
    for c, rows in mot.items():
        cam = survey.cameras[c].camera
        for r in rows:
            fi = int(r[0]) - 1
            key = lookup.get((fi, c))
            if key is None or fi not in frames_by_index:
                skipped += 1
                continue
            x0, y0 = max(0.0, r[2]), max(0.0, r[3])
            x1, y1 = min(cam.width - 1.0, r[2] + r[4]), min(cam.height - 1.0, r[3] + r[5])
            if x1 - x0 < 4 or y1 - y0 < 4:
                continue
            images[key].boxes[(c, int(r[1]))] = np.array([x0, y0, x1, y1])
    if skipped:
        log(f"reconstruct: {skipped} track boxes name frames or images the survey lacks; ignored")
    n_boxes = sum(len(im.boxes) for im in images)
    log(f"reconstruct: {len(survey.frames)} frames, {len(images)} images, {n_boxes} track boxes "
        f"from {tdir}")

    # 1. features
    t0 = time.perf_counter()
    extract_features(images, survey, opts, log)
    timings["features"] = time.perf_counter() - t0
    n_feat = sum(len(im.xy) for im in images)
    log(f"reconstruct: {n_feat} features in {timings['features']:.1f} s")

    tracks = defaultdict(list)  # track -> image list indices, in frame order
    for li, im in enumerate(images):
        for key in im.members:
            tracks[key].append(li)
    for key in tracks:
        tracks[key].sort(key=lambda li: images[li].frame_index)

    pc_cameras = {c: rec.camera(cid) for c, cid in cam_ids.items()}
    rigid = [pycolmap.Rigid3d(im.cfw[:3, :]) for im in images]
    centres = np.array([invert_T(im.cfw)[:3, 3] for im in images])
    matcher = cv2.BFMatcher(cv2.NORM_L2)

    def run_matching(pairs, matches, label):
        t = time.perf_counter()
        n = 0
        for k, (a, b, ka, kb) in enumerate(pairs):
            m = match_pair(images[a], images[a].members[ka], images[b], images[b].members[kb],
                           survey, cfg, opts, matcher)
            if len(m):
                key = (a, b) if a < b else (b, a)
                if a > b:
                    m = m[:, ::-1]
                matches[key] = np.unique(np.concatenate([matches[key], m]), axis=0) if key in matches else m
                n += len(m)
            if (k + 1) % 200 == 0:
                log(f"reconstruct: {label} {k + 1}/{len(pairs)} pairs, {time.perf_counter() - t:.1f} s")
        return n

    # 2a. matching within tracks
    t0 = time.perf_counter()
    matches: dict[tuple[int, int], np.ndarray] = {}
    pairs = intra_track_pairs(images, tracks, cfg, opts)
    n_m = run_matching(pairs, matches, "matching within tracks")
    timings["matching"] = time.perf_counter() - t0
    log(f"reconstruct: {len(pairs)} pairs within {len(tracks)} tracks, {n_m} verified matches")

    # 3a. first triangulation (also what the cross-track pairs are found from)
    t0 = time.perf_counter()
    pts = triangulate(images, build_feature_tracks(images, matches), pc_cameras, rigid, centres, cfg, opts, log)
    timings["triangulation"] = time.perf_counter() - t0

    # 2b. cross-camera (and cross-track) pairs
    t0 = time.perf_counter()
    cross = _cross_track_pairs(images, tracks, pts, survey, opts)
    n_c = run_matching(cross, matches, "matching across tracks")
    timings["matching"] += time.perf_counter() - t0
    log(f"reconstruct: {len(cross)} cross-track pairs, {n_c} verified matches")

    # 3b. triangulate everything
    t0 = time.perf_counter()
    comps = build_feature_tracks(images, matches)
    pts = triangulate(images, comps, pc_cameras, rigid, centres, cfg, opts, log)
    timings["triangulation"] += time.perf_counter() - t0
    log(f"reconstruct: {len(comps)} feature tracks, {len(pts)} points triangulated "
        f"(min angle {cfg.min_tri_angle_deg:g} deg)")

    # fill the reconstruction
    for im in images:  # keypoints in COLMAP's pixel convention (+0.5)
        rec.image(im.image_id).points2D = pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in im.xy + 0.5])
    for X, obs in pts:
        t = pycolmap.Track()
        for i, f in obs:
            t.add_element(images[i].image_id, int(f))
        rec.add_point3D(X, t)

    # 4. bundle adjustment (structure only unless cfg.ba_refine says more)
    t0 = time.perf_counter()
    ba_summary = bundle_adjust(rec, opts, log, refine=refine, prior_sigma_m=prior_sigma)
    timings["bundle_adjustment"] = time.perf_counter() - t0

    # filtering: reprojection error, depth, occluders
    img_index = {im.image_id: li for li, im in enumerate(images)}
    rec.update_point_3d_errors()
    dropped_err = [pid for pid, p in rec.points3D.items() if p.error > opts["max_error_px"]]
    for pid in dropped_err:
        rec.delete_point3D(pid)
    point_tracks = _point_tracks(rec, images, img_index)
    dropped_occ = 0
    if opts["occluder_filter"]:
        dropped_occ = _filter_occluders(rec, images, img_index, centres, point_tracks, opts["occluder_rel_tol"])
        point_tracks = _point_tracks(rec, images, img_index)
    rec.update_point_3d_errors()
    mre = float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("nan")
    log(f"reconstruct: {rec.num_points3D()} points after BA ({len(dropped_err)} dropped for error > "
        f"{opts['max_error_px']:g} px, {dropped_occ} track assignments dropped as occluders), "
        f"mean reprojection error {mre:.3f} px")

    # links between tracks
    shared = defaultdict(int)
    per_track = defaultdict(int)
    for pid, tr in point_tracks.items():
        ks = sorted(tr)
        for k in ks:
            per_track[k] += 1
        for a in range(len(ks)):
            for b in range(a + 1, len(ks)):
                shared[(ks[a], ks[b])] += 1
    links = [{"a": _track_name(a), "b": _track_name(b), "shared_points": n,
              "cross_camera": a[0] != b[0]} for (a, b), n in sorted(shared.items(), key=lambda kv: -kv[1])]

    # write
    try:
        rec.extract_colors_for_all_images(str(survey.root))
    except Exception:  # colours are cosmetic
        pass
    timings["total"] = time.perf_counter() - t_all
    summary = {
        "num_images": len(images), "num_tracks": len(tracks), "num_features": n_feat,
        "num_matches": int(sum(len(m) for m in matches.values())),
        "num_points3D": int(rec.num_points3D()), "mean_reprojection_error": mre,
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "camera_model": sorted({camera_model_name(rc.camera) for rc in survey.cameras.values()}),
        "ref_sensor": opts["ref_sensor"] if opts["ref_sensor"] in survey.cameras else next(iter(survey.cameras)),
        "tracks_dir": str(tdir), "timings": {k: round(v, 3) for k, v in timings.items()},
        "ba": ba_summary, "config": {**{k: getattr(cfg, k) for k in ("ratio", "frame_window", "epipolar_px", "min_tri_angle_deg",
                                                                      "ba_refine", "ba_prior_sigma_m")},
                                     **{k: (list(v) if isinstance(v, tuple) else v) for k, v in opts.items()}},
        "points_per_track": {_track_name(k): n for k, n in sorted(per_track.items())},
    }
    with atomic_dir(ws / "sparse") as tmp:
        rec.write(str(tmp))
        write_json(tmp / "track_links.json", {"links": links, "points_per_track": summary["points_per_track"]})
        write_json(tmp / "point_tracks.json", {str(pid): sorted([_track_name(k), n] for k, n in tr.items())
                                               for pid, tr in sorted(point_tracks.items())}, indent=None)
        write_json(tmp / "summary.json", summary)
    with atomic_dir(ws / "clouds") as tmp:
        index = {}
        by_track = defaultdict(list)
        for pid, tr in point_tracks.items():
            for k in tr:
                by_track[k].append(pid)

        def arrays(pids):
            pids = sorted(pids)
            P = [rec.point3D(p) for p in pids]
            xyz = np.array([p.xyz for p in P]).reshape(-1, 3)
            rgb = np.array([p.color for p in P], dtype=np.uint8).reshape(-1, 3)
            err = np.array([p.error for p in P], dtype=float)
            ntr = np.array([len(point_tracks[p]) for p in pids], dtype=int)
            return xyz, rgb, np.array(pids, dtype=int), err, ntr

        for k, pids in sorted(by_track.items()):
            name = f"{k[0]}_{k[1]}.ply"
            _write_ply(tmp / name, *arrays(pids))
            index[_track_name(k)] = {"file": name, "camera": k[0], "track_id": k[1], "points": len(pids)}
        _write_ply(tmp / "all.ply", *arrays(list(point_tracks)))
        write_json(tmp / "index.json", {"tracks": index, "all": "all.ply"})
    summary["sparse"] = str(ws / "sparse")
    summary["clouds"] = str(ws / "clouds")
    summary["track_links"] = links
    log(f"reconstruct: wrote {ws / 'sparse'} and {ws / 'clouds'} ({len(by_track)} track clouds, "
        f"{sum(1 for l in links if l['cross_camera'])} cross-camera links) in {timings['total']:.1f} s")
    return summary


def _point_tracks(rec, images, img_index):
    """point3D_id -> {track: number of observations inside that track's box}."""
    out = {}
    for pid, p in rec.points3D.items():
        tr = defaultdict(int)
        for el in p.track.elements:
            im = images[img_index[el.image_id]]
            for key, idx in im.members.items():
                if _in_sorted(idx, el.point2D_idx):
                    tr[key] += 1
        out[pid] = dict(tr)
    return out


def _in_sorted(arr, v):
    j = np.searchsorted(arr, v)
    return j < len(arr) and arr[j] == v


def _filter_occluders(rec, images, img_index, centres, point_tracks, rel_tol=0.05):
    """Drops a point's assignment to a track when, in most of the track's images that test
    it, it lies in front of the plane of the track's dominant face (``_occluder_votes``);
    deletes points left with no track."""
    by_track = defaultdict(lambda: defaultdict(list))
    for pid, tr in point_tracks.items():
        p = rec.point3D(pid)
        for el in p.track.elements:
            li = img_index[el.image_id]
            im = images[li]
            for key in tr:
                if key in im.members and _in_sorted(im.members[key], el.point2D_idx):
                    by_track[key][li].append((pid, p.xyz))
    dropped = 0
    for key, pt_rows in by_track.items():
        # a whole-image "track" (Strecha photographs) has no container filling its box
        cover = [np.prod(images[li].boxes[key][2:] - images[li].boxes[key][:2]) / images[li].area
                 for li in pt_rows]
        if np.median(cover) > 0.9:
            continue
        votes, seen = _occluder_votes(pt_rows, centres, rel_tol=rel_tol)
        for pid, n in votes.items():
            if n * 2 > seen[pid] and key in point_tracks[pid]:
                del point_tracks[pid][key]
                dropped += 1
    for pid in [pid for pid, tr in point_tracks.items() if not tr]:
        rec.delete_point3D(pid)
        del point_tracks[pid]
    return dropped


BA_REFINE = ("points", "focal", "extra", "rig", "positions", "poses")
"""What ``ReconstructConfig.ba_refine`` may name (comma-separated): ``points`` structure
only (the default); ``focal`` / ``extra`` the focal lengths / distortion of every camera;
``rig`` the non-reference cameras' ``sensor_from_rig``; ``positions`` the frames'
positions (rotations kept) and ``poses`` the frames' whole poses, both under position
priors from the survey poses."""


AUTO_REFINE = "focal,extra,rig,poses"
"""What ``ba_refine: auto`` frees on a survey whose poses are not declared exact: the
setting that measured best under Spot-like odometry and calibration error
(docs/reconstruction.md)."""


def resolve_ba_refine(cfg: ReconstructConfig, survey) -> tuple[str, float]:
    """The refinement and the position prior's sigma for this survey: ``auto`` keeps
    everything fixed when rig.yaml declares the poses exact (``pose_sigma_m: 0``) and frees
    ``AUTO_REFINE`` otherwise; a declared ``pose_sigma_m`` > 0 is the prior's sigma.
    Raises VatError on a setting ``parse_ba_refine`` does not know."""
    declared = survey.pose_sigma_m
    refine = cfg.ba_refine
    if refine == "auto":
        refine = "points" if declared == 0 else AUTO_REFINE
    parse_ba_refine(refine)
    return refine, (declared if declared else cfg.ba_prior_sigma_m)


def parse_ba_refine(spec) -> set[str]:
    """``"focal,extra"`` -> {"focal", "extra"}; ``"points"`` or "" -> set() (structure only)."""
    items = spec if isinstance(spec, (list, tuple, set)) else str(spec).replace("+", ",").split(",")
    out = {str(i).strip().lower() for i in items if str(i).strip()}
    bad = out - set(BA_REFINE)
    if bad:
        raise VatError("reconstruct.ba_refine", f"unknown item(s) {', '.join(sorted(bad))} (known: {', '.join(BA_REFINE)})")
    if "positions" in out and "poses" in out:
        out.discard("positions")
    return out - {"points"}


def _ba_snapshot(rec):
    return ({fid: f.rig_from_world.matrix().copy() for fid, f in rec.frames.items() if f.has_pose()},
            {(rid, s): r.sensor_from_rig(s).matrix().copy() for rid, r in rec.rigs.items() for s in r.non_ref_sensors},
            {cid: np.array(c.params, float) for cid, c in rec.cameras.items()},
            {pid: np.array(p.xyz, float) for pid, p in rec.points3D.items()})


def _ba_restore(rec, snap):
    import pycolmap
    frames, sensors, cams, pts = snap
    for fid, M in frames.items():
        rec.frame(fid).rig_from_world = pycolmap.Rigid3d(M)
    for (rid, s), M in sensors.items():
        rec.rig(rid).set_sensor_from_rig(s, pycolmap.Rigid3d(M))
    for cid, prm in cams.items():
        rec.camera(cid).params = prm
    for pid, X in pts.items():
        rec.point3D(pid).xyz = X


def _image_centres(rec) -> dict[int, np.ndarray]:
    return {iid: np.asarray(im.projection_center(), float) for iid, im in rec.images.items() if im.has_pose}


def _rotation_change_deg(rec, frames_before) -> np.ndarray:
    out = []
    for fid, M in frames_before.items():
        R = rec.frame(fid).rig_from_world.matrix()[:, :3]
        c = (np.trace(R @ M[:, :3].T) - 1) / 2
        out.append(math.degrees(math.acos(max(-1.0, min(1.0, c)))))
    return np.array(out)


def _robust_error(errs, max_error):
    """(mean reprojection error of the points within max_error, number of points beyond)."""
    e = np.asarray(errs, float)
    ok = e <= max_error
    return (float(np.mean(e[ok])) if ok.any() else float("nan")), int(np.sum(~ok))


def bundle_adjust(rec, opts, log=print, refine="points", prior_sigma_m=0.05) -> dict:
    """Bundle adjustment with Cauchy loss.  Structure only by default (poses, rig and
    intrinsics constant).  ``refine`` (see :data:`BA_REFINE`) frees, after a first
    structure-only pass: intrinsics per camera (``focal``, ``extra``; cameras with fewer
    than ``ba_min_camera_obs`` observations stay constant), the rig (``rig``), the frames'
    positions or poses (``positions``, ``poses``; frames with fewer than
    ``ba_min_frame_obs`` observations stay constant) under position priors: every image's
    projection centre before BA (the survey's) with ``prior_sigma_m`` per axis.  The pose
    prior BA first aligns the model to the priors (a similarity, RANSAC).  A refinement is
    rejected, and everything restored to the structure-only result, when the mean error of
    the points within ``max_error_px`` grows by more than 20 %, more points than before
    (plus 1 %) exceed it (intrinsics that diverged), it turned a frame by more than
    ``ba_max_rotation_change_deg`` or moved a camera centre by more than
    ``ba_max_position_change_m`` (e.g. the roll flip about a straight route).  The legacy
    option ``refine_points_only=False`` means ``refine="focal,extra"``."""
    import pycolmap
    if rec.num_points3D() == 0:
        return {"skipped": True}
    free = parse_ba_refine(refine)
    if not free and not opts.get("refine_points_only", True):
        free = {"focal", "extra"}
    rec.update_point_3d_errors()
    before = rec.compute_mean_reprojection_error()

    def options(sel):
        o = pycolmap.BundleAdjustmentOptions()
        o.refine_rig_from_world = bool(sel & {"positions", "poses"})
        o.constant_rig_from_world_rotation = "positions" in sel
        o.refine_sensor_from_rig = "rig" in sel
        o.refine_focal_length = "focal" in sel
        o.refine_extra_params = "extra" in sel
        o.refine_principal_point = False
        o.print_summary = False
        o.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        o.ceres.loss_function_scale = float(opts["ba_loss_scale_px"])
        o.ceres.solver_options.max_num_iterations = 50 if not sel else 100
        return o

    def config(sel):
        c = pycolmap.BundleAdjustmentConfig()
        n_frame, n_cam = defaultdict(int), defaultdict(int)
        for iid, im in rec.images.items():
            if im.num_points3D > 0:
                c.add_image(iid)
                n_frame[im.frame_id] += im.num_points3D
                n_cam[im.camera_id] += im.num_points3D
        for fid in rec.frames:
            if not sel & {"positions", "poses"} or n_frame[fid] < opts["ba_min_frame_obs"]:
                c.set_constant_rig_from_world_pose(fid)
        if "rig" not in sel:
            for rig in rec.rigs.values():
                for s in rig.non_ref_sensors:
                    c.set_constant_sensor_from_rig_pose(s)
        for cid in rec.cameras:
            if not sel & {"focal", "extra"} or n_cam[cid] < opts["ba_min_camera_obs"]:
                c.set_constant_cam_intrinsics(cid)
        return c, sum(1 for fid in rec.frames if not c.has_constant_rig_from_world_pose(fid))

    # pass 1: structure only (also the start of any refinement)
    priors_xyz = _image_centres(rec)
    c, _ = config(set())
    s = pycolmap.create_default_bundle_adjuster(options(set()), c, rec).solve()
    rec.update_point_3d_errors()
    after = mid = rec.compute_mean_reprojection_error()
    out = {"refine": sorted(free) or ["points"], "mean_error_before": float(before),
           "mean_error_structure_only": float(mid), "termination": str(getattr(s, "termination_type", ""))}
    if free:
        errs_mid = [p.error for p in rec.points3D.values()]
        snap = _ba_snapshot(rec)
        c, n_free_frames = config(free)
        o = options(free)
        if free & {"positions", "poses"}:
            po = pycolmap.PosePriorBundleAdjustmentOptions()
            po.prior_position_fallback_stddev = float(prior_sigma_m)
            po.alignment_ransac.random_seed = 0
            cov = np.eye(3) * float(prior_sigma_m) ** 2
            priors = [pycolmap.PosePrior(corr_data_id=rec.image(iid).data_id, position=X, position_covariance=cov,
                                         coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN)
                      for iid, X in priors_xyz.items() if c.has_image(iid)]
            ba = pycolmap.create_pose_prior_bundle_adjuster(o, po, c, priors, rec)
        else:
            ba = pycolmap.create_default_bundle_adjuster(o, c, rec)
        s = ba.solve()
        rec.update_point_3d_errors()
        after = rec.compute_mean_reprojection_error()
        rot = _rotation_change_deg(rec, snap[0])
        moved = np.array([np.linalg.norm(np.asarray(rec.image(i).projection_center()) - X) for i, X in priors_xyz.items()])
        out.update(termination=str(getattr(s, "termination_type", "")), free_frames=n_free_frames,
                   max_rotation_change_deg=float(rot.max()) if len(rot) else 0.0,
                   median_position_change_m=float(np.median(moved)), max_position_change_m=float(moved.max()))
        # judged on the points that survive the max_error filter (one diverging point
        # dominates the plain mean) and on how many do not
        good_mid, bad_mid = _robust_error(errs_mid, opts["max_error_px"])
        good_after, bad_after = _robust_error([p.error for p in rec.points3D.values()], opts["max_error_px"])
        out.update(robust_error_structure_only=good_mid, robust_error_refined=good_after,
                   points_over_max_error_refined=bad_after)
        ok = bool(np.isfinite(good_after) and good_after <= good_mid * 1.2 + 1e-9
                  and bad_after <= bad_mid + max(5, 0.01 * len(errs_mid)))
        ok &= out["max_rotation_change_deg"] <= opts["ba_max_rotation_change_deg"]
        ok &= out["max_position_change_m"] <= opts["ba_max_position_change_m"]
        if free & {"focal", "extra"}:
            out["focal_change_rel"] = {int(cid): float(rec.camera(cid).params[0] / prm[0] - 1)
                                       for cid, prm in snap[2].items()}
        if not ok:
            log(f"reconstruct: bundle adjustment refining {','.join(sorted(free))} rejected (error {good_after:.3f} px "
                f"over {bad_after} points beyond {opts['max_error_px']:g} px, "
                f"rotation change up to {out['max_rotation_change_deg']:.2f} deg, camera centres moved up to "
                f"{out['max_position_change_m']:.3f} m); kept the structure-only result")
            _ba_restore(rec, snap)
            rec.update_point_3d_errors()
            after = rec.compute_mean_reprojection_error()
        out["accepted"] = bool(ok)
    rec.update_point_3d_errors()
    errs = np.array([p.error for p in rec.points3D.values()])
    n_bad = int(np.sum(~(errs <= opts["max_error_px"])))
    what = "structure only" if not free else "points + " + ",".join(sorted(free))
    log(f"reconstruct: bundle adjustment ({what}, Cauchy {opts['ba_loss_scale_px']:g} px): "
        f"mean reprojection error {before:.3f} -> {mid:.4g}" + (f" -> {after:.4g}" if free else "") +
        f" px ({n_bad} points over {opts['max_error_px']:g} px; "
        f"{np.mean(errs[errs <= opts['max_error_px']]) if n_bad < len(errs) else float('nan'):.3f} px without them)")
    out.update(mean_error_after=float(after), points_over_max_error=n_bad)
    return out


def _cross_track_pairs(images, tracks, pts, survey, opts):
    """Pairs of views of two different tracks that see the same points: track A's first-pass
    points projected into each view of track B (survey poses) must mostly fall inside B's
    box; each such view of B is paired with the views of A whose direction to those points
    is closest."""
    from .geometry import transform_points
    pts_of = defaultdict(list)
    for X, obs in pts:
        ks = set()
        for i, f in obs:
            for key, idx in images[i].members.items():
                if _in_sorted(idx, f):
                    ks.add(key)
        for k in ks:
            pts_of[k].append(X)
    pairs = set()
    max_ang = math.cos(math.radians(opts["cross_max_angle_deg"]))
    for ka, Xs in pts_of.items():
        if len(Xs) < 10:
            continue
        X = np.array(Xs)
        ca = np.median(X, axis=0)
        views_a = tracks[ka]
        dirs_a = np.array([ca - invert_T(images[i].cfw)[:3, 3] for i in views_a])
        dirs_a /= np.linalg.norm(dirs_a, axis=1, keepdims=True)
        for kb, views_b in tracks.items():
            if kb == ka:
                continue
            for j in views_b:
                im = images[j]
                cam = survey.cameras[im.cam].camera
                P = transform_points(im.cfw, X)
                uv, ok = cam.project(P)
                ok &= P[:, 2] > 0
                b = im.boxes.get(kb)
                if b is None:
                    continue
                inside = ok & (uv[:, 0] >= b[0]) & (uv[:, 0] <= b[2]) & (uv[:, 1] >= b[1]) & (uv[:, 1] <= b[3])
                if inside.mean() < opts["cross_min_frac"] or inside.sum() < 10:
                    continue
                d = ca - invert_T(im.cfw)[:3, 3]
                d /= np.linalg.norm(d)
                cosang = dirs_a @ d
                order = np.argsort(-cosang)
                for o in order[: int(opts["cross_views"])]:
                    i = views_a[o]
                    if cosang[o] < max_ang or i == j:
                        continue
                    pairs.add((i, j, ka, kb) if i < j else (j, i, kb, ka))
    return sorted(pairs)


# ------------------------------------------------------------------------ evaluation


def distance_to_box_surface(points, corners) -> np.ndarray:
    """Distance (metres) of (N, 3) points to the surface of a box given by its 8 corners in
    ``vat.geometry.box_corners`` order (truth ``containers.json``): outside the box the
    distance to the box, inside it the distance to the nearest face."""
    C = np.asarray(corners, dtype=float)
    o = C[0]
    axes = np.stack([C[1] - C[0], C[3] - C[0], C[4] - C[0]])
    size = np.linalg.norm(axes, axis=1)
    u = axes / size[:, None]
    q = (np.asarray(points, dtype=float).reshape(-1, 3) - o) @ u.T
    outside = np.maximum(np.maximum(-q, q - size), 0.0)
    d_out = np.linalg.norm(outside, axis=1)
    d_in = np.min(np.concatenate([q, size - q], axis=1), axis=1)
    return np.where(d_out > 0, d_out, np.maximum(d_in, 0.0))
