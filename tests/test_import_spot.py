"""``vat import spot``: a simulated survey saved as Spot SDK ImageResponse protobufs (built
with bosdyn-api: Kannala-Brandt intrinsics, a transforms_snapshot per image, JPEG and RAW
images, one camera's acquisition times jittered, one image dropped), imported back; and
bad files."""
import json

import numpy as np
import pytest

from vat.cli import main
from vat.errors import VatError
from vat.geometry import FisheyeCamera, invert_T, make_T, quat_t_from_T, rot_z, rotation_angle_deg
from vat.survey import CAMERA_NAMES, load_survey

pytest.importorskip("bosdyn.api")
from bosdyn.api import geometry_pb2, image_pb2  # noqa: E402

from vat.importers.common import SPOT_BODY_CAMERAS  # noqa: E402
from vat.importers.spot import import_spot  # noqa: E402

T0_S = 1_760_000_000  # robot clock
JITTER = {"c3": (0.008, -0.006)}  # s, alternating per frame
DROP = (2, "c1")
T_BODY_HEAD = make_T(rot_z(0.1), [0.3, 0.0, 0.1])
T_ODOM_VISION = make_T(rot_z(0.3), [1.0, -2.0, 0.0])


def _se3(T):
    q, t = quat_t_from_T(T)
    return geometry_pb2.SE3Pose(position=geometry_pb2.Vec3(x=t[0], y=t[1], z=t[2]),
                                rotation=geometry_pb2.Quaternion(w=q[0], x=q[1], y=q[2], z=q[3]))


def _snapshot(T_vision_body, sensor=None, T_body_camera=None, body="body"):
    """Spot's tree: body is the root, vision / odom / head below it, the camera below head."""
    s = geometry_pb2.FrameTreeSnapshot()
    e = s.child_to_parent_edge_map
    e[body].CopyFrom(geometry_pb2.FrameTreeSnapshot.ParentEdge(parent_frame_name=""))
    e["vision"].CopyFrom(geometry_pb2.FrameTreeSnapshot.ParentEdge(parent_frame_name=body,
                                                                   parent_tform_child=_se3(invert_T(T_vision_body))))
    e["odom"].CopyFrom(geometry_pb2.FrameTreeSnapshot.ParentEdge(
        parent_frame_name=body, parent_tform_child=_se3(invert_T(T_ODOM_VISION @ T_vision_body))))
    e["head"].CopyFrom(geometry_pb2.FrameTreeSnapshot.ParentEdge(parent_frame_name=body,
                                                                 parent_tform_child=_se3(T_BODY_HEAD)))
    if sensor:
        e[sensor].CopyFrom(geometry_pb2.FrameTreeSnapshot.ParentEdge(
            parent_frame_name="head", parent_tform_child=_se3(invert_T(T_BODY_HEAD) @ T_body_camera)))
    return s


def response(cam: FisheyeCamera, source, sensor, stamp_ns: int, T_vision_body, T_body_camera, jpeg=None, bgr=None,
             body="body", pixel_format=None):
    r = image_pb2.ImageResponse(status=image_pb2.ImageResponse.STATUS_OK)
    r.source.name = source
    r.source.cols, r.source.rows = cam.width, cam.height
    kb = r.source.kannala_brandt.intrinsics
    kb.pinhole_intrinsics.focal_length.x, kb.pinhole_intrinsics.focal_length.y = cam.fx, cam.fy
    kb.pinhole_intrinsics.principal_point.x, kb.pinhole_intrinsics.principal_point.y = cam.cx, cam.cy
    kb.k1, kb.k2, kb.k3, kb.k4 = cam.k1, cam.k2, cam.k3, cam.k4
    sh = r.shot
    sh.acquisition_time.seconds, sh.acquisition_time.nanos = divmod(stamp_ns, 10**9)
    sh.frame_name_image_sensor = sensor
    sh.transforms_snapshot.CopyFrom(_snapshot(T_vision_body, sensor, T_body_camera, body=body))
    im = sh.image
    im.cols, im.rows = cam.width, cam.height
    if jpeg is not None:
        im.format, im.data = image_pb2.Image.FORMAT_JPEG, jpeg
    else:
        im.format = image_pb2.Image.FORMAT_RAW
        im.pixel_format = pixel_format or image_pb2.Image.PIXEL_FORMAT_RGB_U8
        im.data = np.ascontiguousarray(bgr[:, :, ::-1]).tobytes()
    return r


def _pose_track(survey):
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, RotationSpline
    ts = np.array([f.timestamp for f in survey.frames])
    pos = CubicSpline(ts, np.array([f.T_vision_body[:3, 3] for f in survey.frames]))
    rot = RotationSpline(ts, Rotation.from_matrix(np.array([f.T_vision_body[:3, :3] for f in survey.frames])))
    return lambda t: make_T(rot(t).as_matrix(), pos(t))


def spot_folder(survey, out, raw=True):
    """Frames 0-2 as one GetImageResponse file each, the rest one ImageResponse per file;
    cameras c1 and c3 as RAW RGB (``raw``), the others JPEG; each image's snapshot at its
    own time."""
    import cv2
    out.mkdir(parents=True)
    pose = _pose_track(survey)
    for f in survey.frames:
        rs = []
        for k, cam in enumerate(CAMERA_NAMES):
            if (f.index, cam) == DROP:
                continue
            spot = SPOT_BODY_CAMERAS[k]
            t = f.timestamp + JITTER.get(cam, (0.0, 0.0))[f.index % 2]
            src = survey.image_path(f, cam)
            rc = survey.cameras[cam]
            img = dict(bgr=cv2.imread(str(src))) if raw and k % 2 else dict(jpeg=src.read_bytes())
            rs.append(response(rc.camera, f"{spot}_fisheye_image", f"{spot}_fisheye", T0_S * 10**9 + round(t * 1e9), pose(t),
                               rc.T_body_camera, **img))
        if f.index < 3:
            (out / f"{f.index:04d}.pb").write_bytes(image_pb2.GetImageResponse(image_responses=rs).SerializeToString())
        else:
            for r in rs:
                (out / f"{f.index:04d}_{r.source.name}.pb").write_bytes(r.SerializeToString())
    return out


@pytest.fixture(scope="module")
def orig(tiny_workspace):
    return load_survey(tiny_workspace)


def test_round_trip(orig, tmp_path):
    import cv2
    d = spot_folder(orig, tmp_path / "capture")
    logs = []
    s = import_spot(d, tmp_path / "ws", log=logs.append)
    assert s["frames"] == len(orig.frames)
    got = load_survey(tmp_path / "ws")
    for c in CAMERA_NAMES:
        a, g = orig.cameras[c], got.cameras[c]
        assert isinstance(g.camera, FisheyeCamera)
        np.testing.assert_allclose(g.camera.params[:4], a.camera.params[:4], rtol=0, atol=1e-9)
        # the SDK's KannalaBrandtIntrinsics holds k1..k4 as 32-bit floats: exact to that
        np.testing.assert_array_equal(g.camera.params[4:], np.float32(a.camera.params[4:]).astype(float))
        np.testing.assert_allclose(g.camera.params[4:], a.camera.params[4:], rtol=1e-7, atol=0)
        np.testing.assert_allclose(g.T_body_camera, a.T_body_camera, atol=1e-9)
    for fa, fg in zip(orig.frames, got.frames):
        expect = {c for c in fa.images if (fa.index, c) != DROP}
        assert set(fg.images) == expect
        assert abs(fg.timestamp - (T0_S + fa.timestamp)) < 2e-6
        assert np.linalg.norm(fg.T_vision_body[:3, 3] - fa.T_vision_body[:3, 3]) < 1e-3
        assert rotation_angle_deg(fg.T_vision_body[:3, :3].T @ fa.T_vision_body[:3, :3]) < 0.01
        for c in expect:
            a, g = orig.image_path(fa, c), got.image_path(fg, c)
            if g.suffix == ".jpg":
                assert g.read_bytes() == a.read_bytes()
            else:
                np.testing.assert_array_equal(cv2.imread(str(g)), cv2.imread(str(a)))
    meta = json.loads((got.root / "import.json").read_text())
    f1 = meta["frames"][1]
    assert f1["images"]["c3"] - f1["images"]["c0"] == -6_000_000  # c3's own acquisition time is kept
    assert main(["check", str(tmp_path / "ws")]) == 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_odom_and_other_sources_skipped(orig, tmp_path):
    d = spot_folder(orig, tmp_path / "capture")
    rc = orig.cameras["c2"]
    depth = response(rc.camera, "frontleft_depth", "frontleft", T0_S * 10**9, np.eye(4), rc.T_body_camera, jpeg=b"")
    depth.shot.image.data = b"\xff\xd8\xff"
    (d / "depth.pb").write_bytes(depth.SerializeToString())
    logs = []
    assert main(["import", "spot", str(d), str(tmp_path / "ws"), "--pose-frame", "odom"]) == 0
    got = load_survey(tmp_path / "ws")
    for fa, fo in zip(orig.frames, got.frames):
        assert np.linalg.norm((T_ODOM_VISION @ fa.T_vision_body)[:3, 3] - fo.T_vision_body[:3, 3]) < 1e-3
    s = import_spot(d, tmp_path / "ws2", cameras=["back_fisheye_image"], log=logs.append)
    assert s["cameras"] == {"c0": "back_fisheye_image"}
    assert any("skipped (other source" in m for m in logs)


# ------------------------------------------------------------------- bad input


def _mini(out, body="body", pixel_format=None, garbage=False):
    out.mkdir(parents=True, exist_ok=True)
    cam = FisheyeCamera(32, 24, 20.0, 20.0, 15.5, 11.5)
    img = np.full((24, 32, 3), 90, np.uint8)
    if garbage:
        (out / "0.pb").write_bytes(b"this is not a protobuf \x00\x01\x02" * 8)
        return out
    r = response(cam, "left_fisheye_image", "left_fisheye", T0_S * 10**9, np.eye(4), np.eye(4), bgr=img, body=body,
                 pixel_format=pixel_format)
    if pixel_format == image_pb2.Image.PIXEL_FORMAT_DEPTH_U16:
        r.shot.image.data = np.zeros((24, 32), np.uint16).tobytes()
    (out / "0.pb").write_bytes(r.SerializeToString())
    return out


@pytest.mark.parametrize("case, expect", [
    ("garbage", "not a serialized bosdyn.api ImageResponse"),
    ("no_body", "transforms_snapshot has no 'body' frame"),
    ("depth", "pixel format PIXEL_FORMAT_DEPTH_U16 is not supported"),
    ("empty", "no ImageResponse files"),
])
def test_bad_input_one_line_exit_2_no_workspace(tmp_path, capsys, case, expect):
    d = tmp_path / "capture"
    if case == "garbage":
        _mini(d, garbage=True)
    elif case == "no_body":
        _mini(d, body="base")
    elif case == "depth":
        _mini(d, pixel_format=image_pb2.Image.PIXEL_FORMAT_DEPTH_U16)
    else:
        d.mkdir()
    ws = tmp_path / "out" / "ws"
    capsys.readouterr()
    assert main(["import", "spot", str(d), str(ws)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0], err
    assert not ws.exists() and not (tmp_path / "out").exists()


def test_good_file_then_bad_file_leaves_nothing(tmp_path):
    d = _mini(tmp_path / "capture")
    (d / "1.pb").write_bytes(b"\x08\x96\x01garbage")
    with pytest.raises(VatError, match="not a serialized"):
        import_spot(d, tmp_path / "ws", log=lambda m: None)
    assert not (tmp_path / "ws").exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_pipeline_gives_the_same_inventory(tiny_workspace, orig, tmp_path):
    """The whole pipeline on the imported survey and on the original (OCR off, to keep it
    short enough for every test run: codes come from the same image boxes either way)."""
    from test_import_rosbag import DROP as BAG_DROP, _assert_same_inventory, original_without_dropped_image
    from vat.pipeline import run
    assert BAG_DROP == DROP
    a = original_without_dropped_image(tiny_workspace, tmp_path / "orig")
    # JPEG only: the original's own bytes (a RAW image saved as PNG is the same pixels, but the
    # pipeline's greyscale reads of a JPEG and of a PNG differ by a grey level here and there)
    import_spot(spot_folder(orig, tmp_path / "capture", raw=False), tmp_path / "imp", log=lambda m: None)
    from vat.config import load_config
    cfg = load_config(overrides=["identify.read_codes=false"])
    run(a, cfg, log=lambda m: None)
    run(tmp_path / "imp", cfg, log=lambda m: None)
    _assert_same_inventory(json.loads((a / "inventory.json").read_text()),
                           json.loads((tmp_path / "imp" / "inventory.json").read_text()))
