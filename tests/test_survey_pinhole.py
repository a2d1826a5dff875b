"""The PINHOLE camera model: geometry and the survey's rig.yaml."""
import numpy as np
import pytest
import yaml

from vat.errors import VatError
from vat.geometry import FisheyeCamera, PinholeCamera, camera_model_name
from vat.survey import RigCamera, load_rig, write_rig


def test_pinhole_project_unproject_round_trip():
    cam = PinholeCamera(640, 480, 500.0, 510.0, 319.5, 239.5)
    rng = np.random.default_rng(0)
    P = rng.uniform([-2, -2, 1], [2, 2, 10], size=(100, 3))
    uv, ok = cam.project(P)
    assert ok.all()
    np.testing.assert_allclose(uv[:, 0], 500 * P[:, 0] / P[:, 2] + 319.5)
    rays = cam.unproject(uv)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0)
    np.testing.assert_allclose(rays, P / np.linalg.norm(P, axis=1, keepdims=True), atol=1e-12)
    _, ok = cam.project([[0, 0, -1.0], [1, 0, 0.0]])
    assert not ok.any()


def test_pinhole_interface_matches_fisheye():
    cam = PinholeCamera(64, 48, 50.0, 50.0, 31.5, 23.5)
    assert cam.params == [50.0, 50.0, 31.5, 23.5]
    np.testing.assert_allclose(cam.K, [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
    rays = cam.pixel_rays()
    assert rays.shape == (48, 64, 3) and rays.dtype == np.float32
    np.testing.assert_allclose(rays[23, 31], [-0.5 / 50, -0.5 / 50, 1] / np.linalg.norm([0.01, 0.01, 1]), atol=1e-6)
    assert cam.pixel_rays(step=4).shape == (12, 16, 3)
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (32, 24) and half.fx == 25.0
    assert half.cx == pytest.approx((31.5 + 0.5) * 0.5 - 0.5)
    assert camera_model_name(cam) == "PINHOLE"
    assert camera_model_name(FisheyeCamera(64, 48, 50, 50, 32, 24)) == "OPENCV_FISHEYE"


def _rig_doc(model="PINHOLE", params=(500.0, 500.0, 320.0, 240.0)):
    return {"cameras": [{"name": "c0", "model": model, "width": 640, "height": 480, "params": list(params),
                         "T_body_camera": {"rotation": [1, 0, 0, 0], "translation": [0, 0, 0]}}]}


def test_rig_yaml_accepts_pinhole_and_round_trips(tmp_path):
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(_rig_doc()))
    cams = load_rig(p)
    assert isinstance(cams["c0"].camera, PinholeCamera)
    assert cams["c0"].camera.params == [500.0, 500.0, 320.0, 240.0]
    out = tmp_path / "rig2.yaml"
    write_rig(out, cams)
    assert yaml.safe_load(out.read_text())["cameras"][0]["model"] == "PINHOLE"
    again = load_rig(out)
    assert again["c0"].camera == cams["c0"].camera
    # a mixed rig keeps each camera's model
    mixed = {"c0": cams["c0"], "c1": RigCamera("c1", FisheyeCamera(640, 480, 300, 300, 320, 240, 0.01), np.eye(4))}
    write_rig(out, mixed)
    back = load_rig(out)
    assert isinstance(back["c1"].camera, FisheyeCamera) and isinstance(back["c0"].camera, PinholeCamera)


@pytest.mark.parametrize("doc, msg", [
    (_rig_doc(params=(500, 500, 320, 240, 0, 0, 0, 0)), "params (fx fy cx cy) for PINHOLE"),
    (_rig_doc(params=(-5, 500, 320, 240)), "focal lengths must be positive"),
    (_rig_doc(params=(500, 500, 900, 240)), "principal point"),
    (_rig_doc(model="SIMPLE_RADIAL"), "OPENCV_FISHEYE or PINHOLE"),
])
def test_rig_yaml_pinhole_errors(tmp_path, doc, msg):
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(VatError, match=msg.replace("(", r"\(").replace(")", r"\)")):
        load_rig(p)
