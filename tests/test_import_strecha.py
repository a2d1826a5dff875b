"""Strecha import: camera files, the workspace it writes, and its errors (synthetic scene)."""
import numpy as np
import pytest

from vat.errors import VatError
from vat.geometry import PinholeCamera, rot_z, rot_x
from vat.import_strecha import import_strecha, read_strecha_camera
from vat.mot import read_mot
from vat.survey import load_survey


def _scene(tmp_path, n=3, W=96, H=64):
    import cv2
    scene = tmp_path / "scene"
    (scene / "images").mkdir(parents=True)
    (scene / "gt_dense_cameras").mkdir()
    rng = np.random.default_rng(1)
    poses = []
    for i in range(n):
        cv2.imwrite(str(scene / "images" / f"{i:04d}.jpg"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        R = rot_z(0.2 * i) @ rot_x(-1.5)
        t = np.array([i * 0.5, -3.0, 1.0])
        poses.append((R, t))
        K = "100 0 47.5\n0 101 31.5\n0 0 1\n"
        txt = K + "0 0 0\n" + "".join(" ".join(f"{v:.9f}" for v in r) + "\n" for r in R) \
            + " ".join(f"{v}" for v in t) + f"\n{W} {H}\n"
        (scene / "gt_dense_cameras" / f"{i:04d}.jpg.camera").write_text(txt)
    return scene, poses


def test_import_writes_a_pinhole_survey_with_true_poses(tmp_path):
    scene, poses = _scene(tmp_path)
    ws = tmp_path / "ws"
    s = import_strecha(scene, ws, log=lambda m: None)
    assert s["images"] == 3
    survey = load_survey(ws)
    cam = survey.cameras["c0"].camera
    assert isinstance(cam, PinholeCamera) and cam.params == [100, 101, 47.5, 31.5]
    np.testing.assert_allclose(survey.cameras["c0"].T_body_camera, np.eye(4))
    assert survey.pose_sigma_m == 0.0  # ground-truth poses: declared exact
    for f, (R, t) in zip(survey.frames, poses):
        np.testing.assert_allclose(f.T_vision_body[:3, :3], R, atol=1e-9)
        np.testing.assert_allclose(f.T_vision_body[:3, 3], t, atol=1e-9)
        cfw = survey.cam_from_world(f, "c0")
        np.testing.assert_allclose(cfw[:3, :3], R.T, atol=1e-9)
        np.testing.assert_allclose(cfw[:3, 3], -R.T @ t, atol=1e-9)
    rows = read_mot(ws / "tracks" / "c0.txt")
    np.testing.assert_array_equal(rows[:, 0], [1, 2, 3])
    np.testing.assert_array_equal(rows[:, 1:6], [[1, 0, 0, 96, 64]] * 3)


def test_import_scaled(tmp_path):
    scene, _ = _scene(tmp_path)
    ws = tmp_path / "ws"
    import_strecha(scene, ws, scale=0.5, log=lambda m: None)
    survey = load_survey(ws)  # checks the image sizes against the rig
    cam = survey.cameras["c0"].camera
    assert (cam.width, cam.height, cam.fx) == (48, 32, 50.0)


def test_read_camera_and_errors(tmp_path):
    scene, poses = _scene(tmp_path, n=2)
    K, R, t, size = read_strecha_camera(scene / "gt_dense_cameras" / "0001.jpg.camera")
    assert size == (96, 64) and K[1, 1] == 101
    np.testing.assert_allclose(R, poses[1][0], atol=1e-8)
    (scene / "gt_dense_cameras" / "0001.jpg.camera").write_text("1 2 3\n")
    with pytest.raises(VatError, match="expected 3 lines K"):
        import_strecha(scene, tmp_path / "ws", log=lambda m: None)
    (scene / "gt_dense_cameras" / "0001.jpg.camera").unlink()
    with pytest.raises(VatError, match="camera file for image 0001.jpg not found"):
        import_strecha(scene, tmp_path / "ws", log=lambda m: None)
    with pytest.raises(VatError, match="not a Strecha scene"):
        import_strecha(tmp_path / "nothing", tmp_path / "ws", log=lambda m: None)
