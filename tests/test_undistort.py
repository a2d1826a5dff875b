"""Fisheye undistortion against cv2.fisheye, and the workspace stage."""
import json
import shutil

import cv2
import numpy as np
import pytest
import yaml

from vat.config import UndistortConfig
from vat.errors import VatError
from vat.geometry import FisheyeCamera, PinholeCamera
from vat.simulate.route import spot_cam_rig
from vat.undistort import (fisheye_to_undistorted_boxes, fisheye_to_undistorted_points, load_undistorted_cameras,
                           new_camera_matrix, undistort_workspace, undistorted_to_fisheye_boxes,
                           undistorted_to_fisheye_points, undistorter)


@pytest.fixture(params=[0.0, 0.5, 1.0])
def cam_and_K(request):
    cam = spot_cam_rig(0.5)["c1"].camera
    return cam, new_camera_matrix(cam, UndistortConfig(balance=request.param))


def _grid(cam, margin=0.08, n=25):
    us = np.linspace(cam.width * margin, cam.width * (1 - margin), n)
    vs = np.linspace(cam.height * margin, cam.height * (1 - margin), n)
    U, V = np.meshgrid(us, vs)
    return np.stack([U.ravel(), V.ravel()], 1)


def test_points_match_cv2_fisheye_and_round_trip(cam_and_K):
    cam, K_new = cam_and_K
    uv = _grid(cam)
    ours = fisheye_to_undistorted_points(uv, cam, K_new)
    ref = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.D, R=np.eye(3), P=K_new).reshape(-1, 2)
    ok = np.isfinite(ours).all(1)
    assert ok.mean() > 0.95
    assert np.abs(ours[ok] - ref[ok]).max() < 0.5
    back = undistorted_to_fisheye_points(ours[ok], cam, K_new)
    assert np.abs(back - uv[ok]).max() < 0.5
    # ... and the inverse against cv2.fisheye.distortPoints (normalised pinhole coordinates in).
    norm = np.stack([(ours[ok, 0] - K_new[0, 2]) / K_new[0, 0], (ours[ok, 1] - K_new[1, 2]) / K_new[1, 1]], 1)
    ref_back = cv2.fisheye.distortPoints(norm.reshape(-1, 1, 2), cam.K, cam.D).reshape(-1, 2)
    assert np.abs(back - ref_back).max() < 0.5


def test_points_behind_the_pinhole_are_nan():
    cam = FisheyeCamera(400, 400, 100, 100, 200, 200)  # equidistant: 100 px per radian
    K = np.array([[100.0, 0, 200], [0, 100, 200], [0, 0, 1]])
    uv = np.array([[200 + 100 * np.radians(100), 200.0], [200.0, 200.0]])  # 100 degrees off axis; the centre
    out = fisheye_to_undistorted_points(uv, cam, K)
    assert np.isnan(out[0]).all() and np.allclose(out[1], [200, 200])


def test_image_matches_cv2_undistort_image_and_maps_are_cached():
    cam = spot_cam_rig(0.25)["c2"].camera
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 255, (cam.height, cam.width, 3), dtype=np.uint8), (0, 0), 3)
    u = undistorter(cam, UndistortConfig())
    assert undistorter(cam, UndistortConfig()) is u
    maps = u.maps
    assert u.maps is maps  # computed once, reused
    ours = u.image(img).astype(float)
    ref = cv2.fisheye.undistortImage(img, cam.K, cam.D, Knew=u.K_new).astype(float)
    inner = np.s_[5:-5, 5:-5]
    assert np.abs(ours[inner] - ref[inner]).mean() < 1.0
    with pytest.raises(VatError, match="image is"):
        u.image(img[:10])


def test_balance_widens_the_view():
    cam = spot_cam_rig(0.5)["c0"].camera
    f0 = new_camera_matrix(cam, UndistortConfig(balance=0.0))[0, 0]
    f1 = new_camera_matrix(cam, UndistortConfig(balance=1.0))[0, 0]
    f2 = new_camera_matrix(cam, UndistortConfig(balance=0.0, fov_scale=2.0))[0, 0]
    assert f1 < f0 and f2 == pytest.approx(f0 / 2, rel=1e-6)
    with pytest.raises(VatError, match="balance"):
        new_camera_matrix(cam, UndistortConfig(balance=1.5))


def test_boxes_round_trip_and_contain_their_points(cam_and_K):
    cam, K_new = cam_and_K
    boxes = np.array([[300.0, 200, 420, 300], [100, 150, 260, 330], [700, 240, 900, 480]])
    ub = fisheye_to_undistorted_boxes(boxes, cam, K_new)
    # Every point inside a fisheye box maps inside its undistorted box (the boundary is
    # sampled, so an extreme between two samples may be missed by a hair).
    for b, u in zip(boxes, ub):
        xs, ys = np.meshgrid(np.linspace(b[0], b[2], 15), np.linspace(b[1], b[3], 15))
        p = fisheye_to_undistorted_points(np.stack([xs.ravel(), ys.ravel()], 1), cam, K_new)
        assert (p[:, 0] >= u[0] - 0.01).all() and (p[:, 0] <= u[2] + 0.01).all()
        assert (p[:, 1] >= u[1] - 0.01).all() and (p[:, 1] <= u[3] + 0.01).all()
    back = undistorted_to_fisheye_boxes(ub, cam, K_new)
    # Mapping a box's bounding box back can only grow it: a little near the centre, a lot
    # at the border, where the fisheye bends the undistorted box's straight edges.
    assert (back[:, :2] <= boxes[:, :2] + 0.5).all() and (back[:, 2:] >= boxes[:, 2:] - 0.5).all()
    assert np.abs(back[0] - boxes[0]).max() < 12


def test_box_outside_the_undistorted_view_is_nan():
    cam = spot_cam_rig(0.5)["c0"].camera
    K_new = new_camera_matrix(cam, UndistortConfig(balance=0.0))
    out = fisheye_to_undistorted_boxes([[0, 0, 8, 8]], cam, K_new, size=(cam.width, cam.height))
    assert np.isnan(out).all()


def test_pinhole_camera_passes_through():
    cam = PinholeCamera(64, 48, 50, 50, 32, 24)
    u = undistorter(cam)
    img = np.zeros((48, 64, 3), np.uint8)
    assert u.image(img) is img and np.allclose(u.K_new, cam.K)
    assert np.allclose(u.to_undistorted([[10, 20]]), [[10, 20]])


def test_undistort_workspace(tiny_workspace, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(tiny_workspace / "survey", ws / "survey")
    lines = []
    res = undistort_workspace(ws, UndistortConfig(), log=lines.append)
    assert res["images"] == 30 and lines
    cams = load_undistorted_cameras(ws)
    doc = yaml.safe_load((ws / "undistorted" / "cameras.yaml").read_text())
    assert set(cams) == {"c0", "c1", "c2", "c3", "c4"} and doc["balance"] == 0.0
    rig = spot_cam_rig(0.25)
    for name, pin in cams.items():
        K_new = new_camera_matrix(rig[name].camera, UndistortConfig())
        assert np.allclose(pin.K, K_new, atol=1e-6) and (pin.width, pin.height) == (480, 270)
    files = sorted((ws / "undistorted" / "c1").glob("*.jpg"))
    assert [f.name for f in files] == sorted(p.name for p in (ws / "survey" / "images" / "c1").glob("*.jpg"))
    img = cv2.imread(str(files[0]))
    assert img.shape == (270, 480, 3)
    # The point mapping and the remapped image agree: a truth box centre, mapped, shows
    # the same colour in the undistorted image as in the fisheye one.
    coco = json.loads((tiny_workspace / "truth" / "boxes.json").read_text())
    checked = 0
    for a in coco["annotations"][:20]:
        im = next(i for i in coco["images"] if i["id"] == a["image_id"])
        x, y, w, h = a["bbox"]
        c = np.array([[x + w / 2, y + h / 2]])
        pu = undistorter(rig[im["camera"]].camera).to_undistorted(c)[0]
        if not (np.isfinite(pu).all() and 2 <= pu[0] < 478 and 2 <= pu[1] < 268):
            continue
        src = cv2.imread(str(ws / "survey" / im["file_name"])).astype(float)
        und = cv2.imread(str(ws / "undistorted" / im["camera"] / im["file_name"].split("/")[-1])).astype(float)
        a_src = src[int(c[0, 1]) - 1:int(c[0, 1]) + 2, int(c[0, 0]) - 1:int(c[0, 0]) + 2].mean((0, 1))
        a_und = und[int(pu[1]) - 1:int(pu[1]) + 2, int(pu[0]) - 1:int(pu[0]) + 2].mean((0, 1))
        assert np.abs(a_src - a_und).max() < 30
        checked += 1
    assert checked >= 5


def test_missing_survey_is_a_vat_error(tmp_path):
    with pytest.raises(VatError):
        undistort_workspace(tmp_path / "nothing", UndistortConfig(), log=lambda *a: None)
    with pytest.raises(VatError, match="cameras.yaml|not found"):
        load_undistorted_cameras(tmp_path)
