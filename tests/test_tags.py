"""Tag detection and tag poses (vat/tags.py), against real photos with published truth and
against rendered tags whose corners and poses are exact."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from vat import tags as vtags
from vat.errors import VatError
from vat.geometry import rot_x, rot_y, rot_z, rotation_angle_deg

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
REF = DATA / "apriltag" / "apriltag-test"
ROT = DATA / "apriltag" / "pupil-rotation"
needs_ref = pytest.mark.skipif(not REF.is_dir(), reason=f"shared data not found: {REF}")
needs_rot = pytest.mark.skipif(not ROT.is_dir(), reason=f"shared data not found: {ROT}")

# Spot CAM+ ring camera c1 (shared/data/README.md): equidistant fisheye, 1920x1080.
K_SPOT = np.array([[732.680668, 0, 991.069162], [0, 732.483949, 555.717526], [0, 0, 1]])
D_SPOT = np.array([-0.0423058809, -0.0172994588, 0.0112229483, -0.0019479573])


# ----------------------------------------------------------------------------- helpers


def reference_truth(txt: Path):
    """``id, (x y) x4`` per line; the AprilTag library puts pixel centres at +0.5, vat at 0."""
    out = []
    for line in txt.read_text().splitlines():
        nums = [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", line)]
        if len(nums) == 9:
            out.append((int(nums[0]), np.array(nums[1:]).reshape(4, 2) - 0.5))
    return out


def match(truth, dets, gate_px=5.0):
    """(truth corners, detection) pairs, matched greedily by centre."""
    pairs, used = [], set()
    for tid, corners in truth:
        dist = [np.linalg.norm(d["corners"].mean(0) - corners.mean(0)) if j not in used else np.inf
                for j, d in enumerate(dets)]
        if dist and min(dist) < gate_px:
            j = int(np.argmin(dist))
            used.add(j)
            pairs.append(((tid, corners), dets[j]))
    return pairs


def _marker_source(marker_id=7, family=cv2.aruco.DICT_APRILTAG_36h11, n=320, margin=80):
    """An aruco-drawn marker of n px with a white margin, and the map from tag-frame
    coordinates (metres) to its pixels.  OpenCV 5.1 draws AprilTags rotated 180 degrees
    from AprilTag's upright, so the drawn top-right corner is AprilTag's p[0]."""
    dictionary = cv2.aruco.getPredefinedDictionary(family)
    src = np.full((n + 2 * margin, n + 2 * margin), 255, np.uint8)
    src[margin:margin + n, margin:margin + n] = cv2.aruco.generateImageMarker(dictionary, marker_id, n, borderBits=1)

    def to_src(X, Y, h):
        return (1 - X / h) * n / 2 - 0.5 + margin, (1 - Y / h) * n / 2 - 0.5 + margin

    return src, to_src


def render_tag(K, T_camera_tag, tag_size, shape, dist=None, fisheye=False, marker_id=7, ss=4):
    """A rendered tag36h11 tag seen by a camera (white background), 4x supersampled.

    Each output sample's ray is intersected with the tag plane (z = 0 of the tag frame) and
    the drawn marker is sampled there; only a window around the tag is computed."""
    h = tag_size / 2
    src, to_src = _marker_source(marker_id)
    obj = vtags.tag_object_points(tag_size) * 1.6  # the window covers the white margin too
    rvec = cv2.Rodrigues(T_camera_tag[:3, :3])[0]
    tvec = T_camera_tag[:3, 3]
    if fisheye:
        corners = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), rvec, tvec, K, dist)[0].reshape(-1, 2)
    else:
        corners = cv2.projectPoints(obj, rvec, tvec, K, dist)[0].reshape(-1, 2)
    x0, y0 = np.floor(corners.min(0)).astype(int) - 2
    x1, y1 = np.ceil(corners.max(0)).astype(int) + 2
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, shape[1]), min(y1, shape[0])
    # Sample points at 1/ss pixel, centred so that INTER_AREA averages back to pixel centres.
    us = x0 + (np.arange((x1 - x0) * ss) + 0.5) / ss - 0.5
    vs = y0 + (np.arange((y1 - y0) * ss) + 0.5) / ss - 0.5
    uu, vv = np.meshgrid(us, vs)
    pix = np.stack([uu.ravel(), vv.ravel()], axis=1)
    if fisheye:
        norm = cv2.fisheye.undistortPoints(pix.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    else:
        norm = cv2.undistortPoints(pix.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    # Normalized image point = H @ (X, Y, 1) with H = [r1 r2 t]; invert to reach the plane.
    H = np.column_stack([T_camera_tag[:3, 0], T_camera_tag[:3, 1], T_camera_tag[:3, 3]])
    plane = np.linalg.solve(H, np.column_stack([norm, np.ones(len(norm))]).T).T
    X, Y = plane[:, 0] / plane[:, 2], plane[:, 1] / plane[:, 2]
    mu, mv = to_src(X, Y, h)
    mu = mu.reshape(uu.shape).astype(np.float32)
    mv = mv.reshape(uu.shape).astype(np.float32)
    patch = cv2.remap(src, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=255)
    img = np.full(shape, 255, np.uint8)
    img[y0:y1, x0:x1] = cv2.resize(patch, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
    return img


def warp_tag(rng, marker_id=7, family=cv2.aruco.DICT_APRILTAG_36h11, size=400):
    """A marker under a random homography, slightly blurred; returns (image, true corners
    in AprilTag order, OpenCV pixels)."""
    n = 160
    dictionary = cv2.aruco.getPredefinedDictionary(family)
    src = np.full((n + 40, n + 40), 255, np.uint8)
    src[20:20 + n, 20:20 + n] = cv2.aruco.generateImageMarker(dictionary, marker_id, n, borderBits=1)
    # Outer corners of the black square in AprilTag order: drawn TR, TL, BL, BR.
    square = np.array([[19.5 + n, 19.5], [19.5, 19.5], [19.5, 19.5 + n], [19.5 + n, 19.5 + n]])
    side = rng.uniform(25, 120)
    angle = rng.uniform(0, 2 * np.pi)
    centre = rng.uniform(0.35 * size, 0.65 * size, 2)
    dst = np.array([[np.cos(a), np.sin(a)] for a in angle - np.arange(4) * np.pi / 2]) * side / np.sqrt(2) + centre
    dst += rng.normal(0, 0.05 * side, (4, 2))
    H = cv2.getPerspectiveTransform(square.astype(np.float32), dst.astype(np.float32))
    img = cv2.warpPerspective(src, H, (size, size), flags=cv2.INTER_LINEAR, borderValue=255)
    return cv2.GaussianBlur(img, (0, 0), 0.7), dst


# ----------------------------------------------------------------------------- real photos


@needs_ref
@pytest.mark.parametrize("backend", ["auto", "apriltag"])
def test_reference_photos_all_found_with_exact_corners(backend):
    """AprilTag's own regression photos: 12, 25 and 10 tags, all ID 0, every corner within
    1.5 px of the published one (measured: worst 0.14 px)."""
    expected = {"33369213973_9d9bb4cc96_c": 12, "34085369442_304b6bafd9_c": 25, "34139872896_defdb2f8d9_c": 10}
    for stem, n in expected.items():
        truth = reference_truth(REF / f"{stem}.txt")
        assert len(truth) == n
        gray = cv2.imread(str(REF / f"{stem}.jpg"), cv2.IMREAD_GRAYSCALE)
        dets = vtags.detect_tags(gray, family="tag36h11", backend=backend)
        assert all(d["backend"] == "apriltag" for d in dets)
        pairs = match(truth, dets)
        assert len(pairs) == n, f"{stem}: {len(pairs)} of {n} tags found"
        for (tid, corners), d in pairs:
            assert d["id"] == tid == 0
            assert d["hamming"] <= 2
            err = np.linalg.norm(d["corners"] - corners, axis=1)
            assert err.max() < 1.5, f"{stem}: corner {err.argmax()} off by {err.max():.2f} px"
            assert d["corners"].shape == (4, 2) and d["center"].shape == (2,)


@needs_ref
def test_reference_photos_aruco_backend():
    """cv2.aruco reads most of them, with the same corner order and about 1 px corner error
    (measured: 43 of 47, worst-corner median 0.99 px, max 1.94 px)."""
    found, worst = 0, []
    for txt in sorted(REF.glob("*.txt")):
        truth = reference_truth(txt)
        gray = cv2.imread(str(txt.with_suffix(".jpg")), cv2.IMREAD_GRAYSCALE)
        for (tid, corners), d in match(truth, vtags.detect_tags(gray, backend="aruco")):
            assert d["id"] == tid
            found += 1
            worst.append(np.linalg.norm(d["corners"] - corners, axis=1).max())
    assert found >= 43
    # A wrong corner order would put corners a tag side (12 px or more) away.
    assert max(worst) < 2.5 and np.median(worst) < 1.2


@needs_rot
@pytest.mark.parametrize("backend", ["apriltag", "aruco"])
def test_rotation_photos_relative_angles(backend):
    """Tag 76 turned about its vertical axis from -70 to +70 degrees: the rotation between
    the 0-degree pose and each other pose must match the stated angle.

    Tolerances come from measurement.  Near a frontal view a 100 px tag's tilt is weakly
    observed: these photos' corners fit a square only to 1.3-1.6 px RMS (residual lens
    distortion), and a Monte-Carlo with that noise gives a median rotation error of 4 degrees
    for one pose.  Measured errors are up to 5.5 degrees for |angle| <= 30 and 2.0 degrees
    beyond; hence 6 and 2.5 degrees (docs/identification.md lists every error).
    """
    import yaml

    info = yaml.safe_load((ROT / "test_info.yaml").read_text())["rotation_test"]
    K = np.array(info["K"], dtype=float).reshape(3, 3)
    poses = {}
    for png in ROT.glob("test_image_rotation_*.png"):
        angle = int(re.search(r"_(-?\d+)\.png$", png.name).group(1))
        dets = [d for d in vtags.detect_tags(cv2.imread(str(png), cv2.IMREAD_GRAYSCALE), backend=backend) if d["id"] == 76]
        assert len(dets) == 1, f"{png.name}: tag 76 not found"
        T_camera_tag, err_px = vtags.tag_pose(dets[0]["corners"], K, None, info["tag_size"])
        assert err_px < 3.5
        poses[angle] = T_camera_tag
    assert len(poses) == 15
    R0 = poses[0][:3, :3]
    for angle, T in poses.items():
        err = rotation_angle_deg(R0.T @ T[:3, :3]) - abs(angle)
        tol = 6.0 if abs(angle) <= 30 else 2.5
        assert abs(err) < tol, f"{angle} deg: relative rotation off by {err:+.2f} deg"


# ----------------------------------------------------------------------------- rendered tags


@pytest.mark.parametrize("backend,tol_px", [("apriltag", 0.5), ("aruco", 1.5)])
def test_rendered_tag_corners(backend, tol_px):
    """Markers under known homographies (25-120 px): corners within 0.5 px for AprilTag
    (measured max 0.41 px) and 1.5 px for aruco (measured max 0.88 px), in AprilTag order."""
    rng = np.random.default_rng(0)
    for _ in range(25):
        img, truth = warp_tag(rng)
        dets = vtags.detect_tags(img, backend=backend)
        assert [d["id"] for d in dets] == [7]
        err = np.linalg.norm(dets[0]["corners"] - truth, axis=1)
        assert err.max() < tol_px, f"corner error {err.max():.2f} px"
        assert np.linalg.norm(dets[0]["center"] - truth.mean(0)) < 0.1 * np.linalg.norm(truth[0] - truth[2])


@pytest.mark.parametrize("family,dict_id", [("tag36h11", cv2.aruco.DICT_APRILTAG_36h11),
                                            ("tag25h9", cv2.aruco.DICT_APRILTAG_25h9),
                                            ("tag16h5", cv2.aruco.DICT_APRILTAG_16h5)])
def test_both_backends_give_the_same_corner_order(family, dict_id):
    """For every quarter turn of the image, both backends name the same physical corner
    first (the corner permutation for aruco holds for each family it reads)."""
    rng = np.random.default_rng(3)
    img, truth = warp_tag(rng, marker_id=3, family=dict_id)
    for k in range(4):
        rot = np.ascontiguousarray(np.rot90(img, k))
        a = vtags.detect_tags(rot, family=family, backend="apriltag")
        b = vtags.detect_tags(rot, family=family, backend="aruco")
        assert [d["id"] for d in a] == [d["id"] for d in b] == [3]
        assert np.linalg.norm(a[0]["corners"] - b[0]["corners"], axis=1).max() < 1.5
        assert a[0]["hamming"] == b[0]["hamming"] == 0


def test_bgr_input_and_no_tag():
    rng = np.random.default_rng(1)
    img, _ = warp_tag(rng)
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    assert [d["id"] for d in vtags.detect_tags(bgr)] == [7]
    blank = np.full((200, 300), 128, np.uint8)
    assert vtags.detect_tags(blank, backend="apriltag") == []
    assert vtags.detect_tags(blank, backend="aruco") == []
    with pytest.raises(ValueError):
        vtags.detect_tags(blank.astype(np.float32))


def test_detectors_are_reused():
    a = vtags._detector("apriltag", "tag36h11")[0]
    b = vtags._detector("apriltag", "tag36h11")[0]
    assert a is b
    assert vtags._detector("aruco", "tag36h11")[0] is vtags._detector("aruco", "tag36h11")[0]


def test_unknown_backend_or_family():
    img = np.zeros((50, 50), np.uint8)
    with pytest.raises(VatError, match="backend"):
        vtags.detect_tags(img, backend="opencv")
    with pytest.raises(VatError, match="family"):
        vtags.detect_tags(img, family="tag36h10", backend="apriltag")
    with pytest.raises(VatError, match="family"):
        vtags.detect_tags(img, family="tagStandard41h12", backend="aruco")
    assert vtags.resolve_backend("auto", "tag36h11") == vtags.AUTO_BACKEND == "apriltag"


# ----------------------------------------------------------------------------- poses


def _T(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def test_pose_from_rendered_pinhole_image_matches_truth_and_apriltag():
    """A 0.167 m tag 1.5 m away, turned 35 and 20 degrees, rendered through a pinhole
    camera: the pose recovered from the detected corners is the true one, and it is the
    same as AprilTag's own estimate_tag_pose (same tag frame)."""
    K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
    T_true = _T(rot_y(np.radians(35)) @ rot_x(np.radians(-20)) @ rot_z(np.radians(10)), [0.1, -0.05, 1.5])
    img = render_tag(K, T_true, 0.167, (480, 640))
    dets = vtags.detect_tags(img)
    assert [d["id"] for d in dets] == [7]
    T, err = vtags.tag_pose(dets[0]["corners"], K, None, 0.167)
    assert err < 0.5
    assert rotation_angle_deg(T_true[:3, :3].T @ T[:3, :3]) < 1.0
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.01 * 1.5
    # AprilTag's estimator, on its own corners and pixel convention.
    det = vtags._detector("apriltag", "tag36h11")[0]
    own = det.detect(img, True, (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5), 0.167)
    assert rotation_angle_deg(own[0].pose_R.T @ T[:3, :3]) < 1.0
    assert np.linalg.norm(own[0].pose_t.ravel() - T[:3, 3]) < 0.01


def test_pose_pinhole_with_distortion_is_exact():
    K = np.array([[900.0, 0, 640], [0, 905.0, 360], [0, 0, 1]])
    dist = np.array([-0.25, 0.08, 0.001, -0.0005, -0.01])
    T_true = _T(rot_y(np.radians(-40)) @ rot_x(np.radians(15)), [-0.6, 0.3, 2.5])
    obj = vtags.tag_object_points(0.167)
    img = cv2.projectPoints(obj, cv2.Rodrigues(T_true[:3, :3])[0], T_true[:3, 3], K, dist)[0].reshape(-1, 2)
    T, err = vtags.tag_pose(img, K, dist, 0.167)
    assert err < 1e-6
    assert rotation_angle_deg(T_true[:3, :3].T @ T[:3, :3]) < 1e-4
    assert np.allclose(T[:3, 3], T_true[:3, 3], atol=1e-7)


def test_pose_fisheye_corners_are_exact_and_need_the_fisheye_model():
    """Corners projected through the Spot CAM+ fisheye model 55 degrees off axis: the
    fisheye path recovers the pose exactly; the same corners taken as pinhole pixels do
    not."""
    T_true = _T(rot_y(np.radians(50)) @ rot_x(np.radians(10)), [2.0, 0.3, 1.5])
    obj = vtags.tag_object_points(0.167)
    px = cv2.fisheye.projectPoints(obj.reshape(-1, 1, 3), cv2.Rodrigues(T_true[:3, :3])[0], T_true[:3, 3],
                                   K_SPOT, D_SPOT)[0].reshape(-1, 2)
    T, err = vtags.tag_pose(px, K_SPOT, D_SPOT, 0.167, fisheye=True)
    assert err < 1e-4
    assert rotation_angle_deg(T_true[:3, :3].T @ T[:3, :3]) < 1e-3
    assert np.allclose(T[:3, 3], T_true[:3, 3], atol=1e-5)
    T_wrong, err_wrong = vtags.tag_pose(px, K_SPOT, None, 0.167)
    assert np.linalg.norm(T_wrong[:3, 3] - T_true[:3, 3]) > 0.05
    with pytest.raises(ValueError):
        vtags.tag_pose(px, K_SPOT, D_SPOT[:3], 0.167, fisheye=True)
    with pytest.raises(ValueError):
        vtags.tag_pose(px[:3], K_SPOT, D_SPOT, 0.167, fisheye=True)


def test_pose_from_rendered_fisheye_image():
    """A tag rendered into a Spot CAM+ fisheye image, 40 degrees off axis and 2.5 m away
    (44 px wide): detected in the distorted image and its pose recovered (measured: corners
    within 0.33 px, pose within 1.1 degrees and 1.5 cm; asserted: 3 degrees, 3 cm)."""
    T_true = _T(rot_y(np.radians(-25)) @ rot_x(np.radians(5)), [-1.6, 0.2, 1.9])
    img = render_tag(K_SPOT, T_true, 0.167, (1080, 1920), dist=D_SPOT, fisheye=True)
    dets = vtags.detect_tags(img)
    assert [d["id"] for d in dets] == [7]
    T, err = vtags.tag_pose(dets[0]["corners"], K_SPOT, D_SPOT, 0.167, fisheye=True)
    assert err < 0.5
    assert rotation_angle_deg(T_true[:3, :3].T @ T[:3, :3]) < 3.0
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.03


# ----------------------------------------------------------------------------- folders


def test_tags_on_images_writes_json(tmp_path):
    rng = np.random.default_rng(2)
    img, truth = warp_tag(rng)
    d = tmp_path / "imgs"
    d.mkdir()
    cv2.imwrite(str(d / "b.png"), img)
    cv2.imwrite(str(d / "a.jpg"), np.full((60, 80, 3), 200, np.uint8))
    (d / "notes.txt").write_text("not an image")
    out = tmp_path / "out" / "tags.json"
    doc = vtags.tags_on_images(d, out)
    on_disk = json.loads(out.read_text())
    assert on_disk == json.loads(json.dumps(doc))
    assert on_disk["family"] == "tag36h11" and on_disk["backend"] == "apriltag"
    assert [im["file_name"] for im in on_disk["images"]] == ["a.jpg", "b.png"]
    a, b = on_disk["images"]
    assert (a["width"], a["height"], a["tags"]) == (80, 60, [])
    assert (b["width"], b["height"]) == (400, 400)
    assert [t["id"] for t in b["tags"]] == [7]
    assert np.abs(np.array(b["tags"][0]["corners"]) - truth).max() < 0.5
    assert not list(out.parent.glob(".*tmp*"))  # written atomically, nothing left behind


@needs_ref
def test_tags_on_images_reference_folder(tmp_path):
    doc = vtags.tags_on_images(REF, tmp_path / "t.json", backend="aruco")
    assert doc["backend"] == "aruco"
    assert [len(im["tags"]) > 5 for im in doc["images"]] == [True] * 3


def test_tags_on_images_errors(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(VatError, match="no images"):
        vtags.tags_on_images(empty, tmp_path / "t.json")
    with pytest.raises(VatError, match="not found"):
        vtags.tags_on_images(tmp_path / "missing", tmp_path / "t.json")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "broken.jpg").write_bytes(b"\xff\xd8 this is not a jpeg")
    with pytest.raises(VatError, match="broken.jpg"):
        vtags.tags_on_images(bad, tmp_path / "t.json")
    assert not (tmp_path / "t.json").exists()


@needs_ref
def test_freeing_a_detector_does_not_crash():
    """pupil_apriltags 1.0.4 frees its tag family before its detector; freeing one after it
    read a real photo segfaulted (5 runs of 5 with the plain bindings).  vat's subclass
    frees them in order; the check runs in a subprocess so that a crash fails only this
    test."""
    code = ("import gc, cv2; from vat import tags\n"
            f"g = cv2.imread({str(REF / '34085369442_304b6bafd9_c.jpg')!r}, cv2.IMREAD_GRAYSCALE)\n"
            "for _ in range(2):\n"
            "    for _ in range(3): assert len(tags.detect_tags(g)) == 25\n"
            "    tags._DETECTORS.clear(); gc.collect()\n"
            "print('freed')\n")
    root = Path(__file__).resolve().parents[1]
    for _ in range(3):
        run = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120)
        assert run.returncode == 0 and run.stdout.strip() == "freed", run.stderr[-2000:]
