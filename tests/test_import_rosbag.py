"""``vat import rosbag``: a simulated survey written as ROS 2 (MCAP, sqlite3) and ROS 1 bags
with rosbags' own writers, the way the Spot ROS 2 driver records it (images, camera infos,
TF at 50 Hz, one camera's stamps jittered, one image dropped), imported back; and bad bags."""
import shutil
from pathlib import Path

import numpy as np
import pytest

from vat.cli import main
from vat.errors import VatError
from vat.geometry import FisheyeCamera, invert_T, make_T, quat_t_from_T, rot_z, rotation_angle_deg
from vat.survey import CAMERA_NAMES, load_survey

pytest.importorskip("rosbags")
from rosbags.rosbag1 import Writer as Writer1  # noqa: E402
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

from vat.importers.common import SPOT_BODY_CAMERAS  # noqa: E402
from vat.importers.rosbag import import_rosbag  # noqa: E402

T0_NS = 1_760_000_000_000_000_000  # the bags' clock: a real-looking UNIX time
JITTER = {"c3": (0.008, -0.006)}  # camera c3's stamps off by +8 / -6 ms, alternating
DROP = (2, "c1")  # frame 2's c1 image is not in the bags
TF_RATE = 50.0  # Hz; the images come at about 1.7 Hz
T_BODY_HEAD = make_T(rot_z(0.1), [0.3, 0.0, 0.1])  # an intermediate frame, as Spot's TF has


class _Bag:
    """Builds messages for one ROS version and writes them, time-sorted, to a bag."""

    def __init__(self, path, kind):
        self.kind = kind
        self.ros1 = kind == "ros1"
        self.ts = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        if self.ros1:  # rosbags' Noetic store has no tf2_msgs; ROS 1's definition
            from rosbags.typesys import get_types_from_msg
            self.ts.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
        self.T = self.ts.types
        self.path = Path(path)
        self.msgs = []  # (t_ns, topic, msgtype, msg)

    def header(self, stamp_ns, frame_id):
        t = self.T["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
        if self.ros1:
            return self.T["std_msgs/msg/Header"](seq=0, stamp=t, frame_id=frame_id)
        return self.T["std_msgs/msg/Header"](stamp=t, frame_id=frame_id)

    def add(self, t_ns, topic, msgtype, msg):
        self.msgs.append((t_ns, topic, msgtype, msg))

    def image(self, t_ns, topic, frame_id, bgr, encoding="bgr8", stamp=None):
        img = bgr if encoding in ("bgr8", "mono8") else (bgr[:, :, ::-1] if encoding == "rgb8" else bgr)
        h, w = img.shape[:2]
        ch = 1 if img.ndim == 2 else img.shape[2]
        msg = self.T["sensor_msgs/msg/Image"](header=self.header(stamp or t_ns, frame_id), height=h, width=w, encoding=encoding,
                                              is_bigendian=0, step=w * ch,
                                              data=np.ascontiguousarray(img).reshape(-1).astype(np.uint8))
        self.add(t_ns, topic, "sensor_msgs/msg/Image", msg)

    def compressed(self, t_ns, topic, frame_id, data: bytes, fmt="jpeg", stamp=None):
        msg = self.T["sensor_msgs/msg/CompressedImage"](header=self.header(stamp or t_ns, frame_id), format=fmt,
                                                        data=np.frombuffer(data, np.uint8).copy())
        self.add(t_ns, topic, "sensor_msgs/msg/CompressedImage", msg)

    def camera_info(self, t_ns, topic, frame_id, cam, model="equidistant", D=None):
        K = np.array([cam.fx, 0, cam.cx, 0, cam.fy, cam.cy, 0, 0, 1.0])
        if D is None:
            D = [cam.k1, cam.k2, cam.k3, cam.k4] if model == "equidistant" else [0.0] * 5
        D = np.asarray(D, float)
        P = np.array([cam.fx, 0, cam.cx, 0, 0, cam.fy, cam.cy, 0, 0, 0, 1.0, 0])
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        kw = dict(D=D, K=K, R=np.eye(3).reshape(-1), P=P) if self.ros1 else dict(d=D, k=K, r=np.eye(3).reshape(-1), p=P)
        msg = self.T["sensor_msgs/msg/CameraInfo"](header=self.header(t_ns, frame_id), height=cam.height,
                                                   width=cam.width, distortion_model=model, binning_x=0, binning_y=0,
                                                   roi=roi, **kw)
        self.add(t_ns, topic, "sensor_msgs/msg/CameraInfo", msg)

    def tf(self, t_ns, edges, static=False):
        """edges: [(parent, child, T_parent_child)]."""
        T = self.T
        trs = []
        for parent, child, M in edges:
            q, t = quat_t_from_T(M)
            trs.append(T["geometry_msgs/msg/TransformStamped"](
                header=self.header(t_ns, parent), child_frame_id=child,
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]))))
        self.add(t_ns, "/tf_static" if static else "/tf", "tf2_msgs/msg/TFMessage",
                 T["tf2_msgs/msg/TFMessage"](transforms=trs))

    def write(self):
        if self.ros1:
            w = Writer1(self.path)
        else:
            plugin = StoragePlugin.MCAP if self.kind == "mcap" else StoragePlugin.SQLITE3
            w = Writer2(self.path, version=9, storage_plugin=plugin)
        conns = {}
        with w:
            for t_ns, topic, msgtype, msg in sorted(self.msgs, key=lambda m: m[0]):
                if topic not in conns:
                    conns[topic] = w.add_connection(topic, msgtype, typestore=self.ts)
                data = self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)
                w.write(conns[topic], t_ns, data)
        return self.path


def _pose_track(survey):
    """A smooth T_vision_body(t) through the survey's frame poses (cubic in position, a
    rotation spline): what the robot's 50 Hz TF would say between the captures."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, RotationSpline
    ts = np.array([f.timestamp for f in survey.frames])
    pos = CubicSpline(ts, np.array([f.T_vision_body[:3, 3] for f in survey.frames]))
    rot = RotationSpline(ts, Rotation.from_matrix(np.array([f.T_vision_body[:3, :3] for f in survey.frames])))

    def pose(t):
        return make_T(rot(t).as_matrix(), pos(t))
    return ts, pose


def spot_bag(survey, path, kind, prefix="Spot/", body_root=True, tf_from=None, compressed=True):
    """The simulated survey as a Spot ROS 2 driver bag."""
    import cv2
    b = _Bag(path, kind)
    ts, pose = _pose_track(survey)
    ns = f"/{prefix.rstrip('/')}" if prefix else ""
    body, vision, odom = f"{prefix}body", f"{prefix}vision", f"{prefix}odom"
    # static: body -> head -> <camera>_fisheye (what the driver puts on /tf_static)
    static = [(body, f"{prefix}head", T_BODY_HEAD)]
    for cam, spot in zip(CAMERA_NAMES, SPOT_BODY_CAMERAS):
        static.append((f"{prefix}head", f"{prefix}{spot}_fisheye",
                       invert_T(T_BODY_HEAD) @ survey.cameras[cam].T_body_camera))
    b.tf(T0_NS, static, static=True)
    # dynamic: vision and odom at 50 Hz, off the capture times, plus the span's two ends
    t_start = ts[0] if tf_from is None else tf_from
    grid = np.concatenate([[t_start], np.arange(t_start + 0.0137, ts[-1], 1 / TF_RATE), [ts[-1]]])
    T_odom_vision = make_T(rot_z(0.3), [1.0, -2.0, 0.0])
    for t in grid:
        T_vb = pose(t)
        T_ob = T_odom_vision @ T_vb
        stamp = T0_NS + int(round(t * 1e9))
        if body_root:  # Spot's own tree: vision and odom hang below body
            b.tf(stamp, [(body, vision, invert_T(T_vb)), (body, odom, invert_T(T_ob))])
        else:
            b.tf(stamp, [(vision, body, T_vb), (vision, odom, T_odom_vision)])
    for cam, spot in zip(CAMERA_NAMES, SPOT_BODY_CAMERAS):
        b.camera_info(T0_NS, f"{ns}/camera/{spot}/camera_info", f"{prefix}{spot}_fisheye", survey.cameras[cam].camera)
    for f in survey.frames:
        for k, cam in enumerate(CAMERA_NAMES):
            if (f.index, cam) == DROP:
                continue
            spot = SPOT_BODY_CAMERAS[k]
            dt = JITTER.get(cam, (0.0, 0.0))[f.index % 2]
            stamp = T0_NS + int(round((f.timestamp + dt) * 1e9))
            src = survey.image_path(f, cam)
            fid = f"{prefix}{spot}_fisheye"
            if compressed and (kind != "ros1" or k % 2 == 0):
                b.compressed(stamp + 3_000_000, f"{ns}/camera/{spot}/compressed", fid, src.read_bytes(), stamp=stamp)
            else:
                enc = "rgb8" if k % 2 else "bgr8"
                b.image(stamp + 3_000_000, f"{ns}/camera/{spot}/image", fid, cv2.imread(str(src)), encoding=enc,
                        stamp=stamp)
    return b.write()


def _assert_same_survey(orig, ws, compressed=True):
    import cv2
    got = load_survey(ws)
    assert len(got.frames) == len(orig.frames)
    for c in CAMERA_NAMES:
        a, g = orig.cameras[c], got.cameras[c]
        assert isinstance(g.camera, FisheyeCamera)
        np.testing.assert_allclose(g.camera.params, a.camera.params, rtol=0, atol=1e-9)
        np.testing.assert_allclose(g.T_body_camera, a.T_body_camera, atol=1e-9)
    for fa, fg in zip(orig.frames, got.frames):
        expect = {c for c in fa.images if (fa.index, c) != DROP}
        assert set(fg.images) == expect
        assert abs(fg.timestamp - (T0_NS / 1e9 + fa.timestamp)) < 2e-6
        assert np.linalg.norm(fg.T_vision_body[:3, 3] - fa.T_vision_body[:3, 3]) < 1e-3
        assert rotation_angle_deg(fg.T_vision_body[:3, :3].T @ fa.T_vision_body[:3, :3]) < 0.01
        for c in expect:
            a, g = orig.image_path(fa, c), got.image_path(fg, c)
            if g.suffix == ".jpg":
                assert g.read_bytes() == a.read_bytes()  # the robot's JPEG, untouched
            else:
                np.testing.assert_array_equal(cv2.imread(str(g)), cv2.imread(str(a)))
    return got


@pytest.fixture(scope="module")
def orig(tiny_workspace):
    return load_survey(tiny_workspace)


@pytest.mark.parametrize("kind", ["mcap", "sqlite3", "ros1"])
def test_round_trip(orig, tmp_path, kind):
    bag = spot_bag(orig, tmp_path / ("spot.bag" if kind == "ros1" else "spot_bag"), kind,
                   prefix="" if kind == "sqlite3" else "Spot/", body_root=kind != "ros1",
                   compressed=kind != "sqlite3")
    logs = []
    s = import_rosbag(bag, tmp_path / "ws", log=logs.append)
    assert s["frames"] == len(orig.frames) and s["dropped_outside_tf"] == 0
    got = _assert_same_survey(orig, tmp_path / "ws")
    meta = __import__("json").loads((got.root / "import.json").read_text())
    assert meta["format"] == ("ros1" if kind == "ros1" else "ros2")
    f3 = meta["frames"][1]  # frame 1: c3 came 6 ms early, its own stamp is kept
    assert f3["images"]["c3"] - f3["images"]["c0"] == -6_000_000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp folder left


def test_cli_check_accepts_the_import_and_pose_frame_odom(orig, tmp_path, capsys):
    bag = spot_bag(orig, tmp_path / "b", "mcap")
    assert main(["import", "rosbag", str(bag), str(tmp_path / "ws")]) == 0
    assert main(["check", str(tmp_path / "ws")]) == 0
    assert main(["import", "rosbag", str(bag), str(tmp_path / "ws_odom"), "--pose-frame", "odom"]) == 0
    odom = load_survey(tmp_path / "ws_odom")
    T_odom_vision = make_T(rot_z(0.3), [1.0, -2.0, 0.0])
    for fa, fo in zip(orig.frames, odom.frames):
        assert np.linalg.norm((T_odom_vision @ fa.T_vision_body)[:3, 3] - fo.T_vision_body[:3, 3]) < 1e-3


def test_frames_outside_tf_are_dropped_and_counted(orig, tmp_path):
    t1 = orig.frames[1].timestamp
    bag = spot_bag(orig, tmp_path / "b", "mcap", tf_from=t1 - 0.05)  # TF starts after frame 0
    logs = []
    s = import_rosbag(bag, tmp_path / "ws", log=logs.append)
    assert s["dropped_outside_tf"] == 1 and s["frames"] == len(orig.frames) - 1
    assert any("1 frame(s) dropped" in m for m in logs)
    got = load_survey(tmp_path / "ws")
    assert abs(got.frames[0].timestamp - (T0_NS / 1e9 + t1)) < 2e-6
    assert not list((got.root / "images" / "c0").glob(f"{T0_NS}.*"))  # frame 0's images not kept


def test_cameras_option_picks_topics(orig, tmp_path):
    bag = spot_bag(orig, tmp_path / "b", "mcap")
    topics = [f"/Spot/camera/{s}/compressed" for s in ("back", "left")]
    import_rosbag(bag, tmp_path / "ws", cameras=topics, log=lambda m: None)
    got = load_survey(tmp_path / "ws")
    assert sorted(got.cameras) == ["c0", "c1"]
    np.testing.assert_allclose(got.cameras["c0"].T_body_camera, orig.cameras["c4"].T_body_camera, atol=1e-9)


def test_plumb_bob_is_pinhole_undistorted_when_it_has_distortion(tmp_path):
    import cv2
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    import_rosbag(_mini(tmp_path / "b0", model="plumb_bob", img=img), tmp_path / "ws0", log=lambda m: None)
    s0 = load_survey(tmp_path / "ws0")
    assert s0.cameras["c0"].camera.params == [20.0, 20.0, 15.5, 11.5]  # zero distortion: PINHOLE as it is
    np.testing.assert_array_equal(cv2.imread(str(s0.image_path(s0.frames[0], "c0"))), img)
    D = [-0.2, 0.05, 0.001, -0.002, 0.0]
    import_rosbag(_mini(tmp_path / "b1", model="plumb_bob", D=D, img=img), tmp_path / "ws1", log=lambda m: None)
    s1 = load_survey(tmp_path / "ws1")
    assert type(s1.cameras["c0"].camera).__name__ == "PinholeCamera"
    K = np.array([[20.0, 0, 15.5], [0, 20.0, 11.5], [0, 0, 1]])
    got = cv2.imread(str(s1.image_path(s1.frames[0], "c0")))
    np.testing.assert_array_equal(got, cv2.undistort(img, K, np.array(D), None, K))
    meta = __import__("json").loads((s1.root / "import.json").read_text())
    assert meta["cameras"]["c0"]["undistorted"] is True


# ------------------------------------------------------------------- bad input


def _mini(path, kind="mcap", camera=True, tf=True, body=True, encoding="bgr8", model="equidistant", D=None, img=None):
    b = _Bag(path, kind)
    cam = FisheyeCamera(32, 24, 20.0, 20.0, 15.5, 11.5)
    img = np.full((24, 32, 3), 90, np.uint8) if img is None else img
    base = "body" if body else "base_link"
    if tf:
        b.tf(T0_NS, [(base, "left_fisheye", np.eye(4))], static=True)
        for k in range(5):
            b.tf(T0_NS + k * 10**8, [(base, "vision", make_T(None, [0.1 * k, 0, 0]))])
    if camera:
        b.camera_info(T0_NS, "/camera/left/camera_info", "left_fisheye", cam, model=model, D=D)
        for k in range(2):
            b.image(T0_NS + k * 3 * 10**8, "/camera/left/image", "left_fisheye", img, encoding=encoding)
    else:
        b.image(T0_NS, "/other/topic", "left_fisheye", img)
    return b.write()


@pytest.mark.parametrize("case, expect", [
    ("no_camera", "no camera topic"),
    ("no_tf", "no TF"),
    ("no_body", "TF has no 'body' frame"),
    ("encoding", "image encoding '32FC1' is not supported"),
    ("truncated_ros1", "cannot read the bag"),
    ("truncated_mcap", "cannot read the bag"),
    ("truncated_sqlite3", "cannot read the bag"),
])
def test_bad_bag_one_line_exit_2_no_workspace(tmp_path, capsys, case, expect):
    if case == "no_camera":
        bag = _mini(tmp_path / "b", camera=False)
    elif case == "no_tf":
        bag = _mini(tmp_path / "b", tf=False)
    elif case == "no_body":
        bag = _mini(tmp_path / "b", body=False)
    elif case == "encoding":
        bag = _mini(tmp_path / "b", encoding="32FC1")
    else:
        kind = case.split("_")[1]
        bag = _mini(tmp_path / ("b.bag" if kind == "ros1" else "b"), kind=kind)
        f = bag if kind == "ros1" else next(bag.glob("*.mcap" if kind == "mcap" else "*.db3"))
        data = f.read_bytes()
        f.write_bytes(data[: len(data) // 2])
    ws = tmp_path / "out" / "ws"
    capsys.readouterr()
    assert main(["import", "rosbag", str(bag), str(ws)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0], err
    assert not ws.exists() and not (tmp_path / "out").exists()


def test_bad_bag_leaves_an_existing_empty_folder_empty_and_refuses_a_full_one(tmp_path):
    bag = _mini(tmp_path / "b", tf=False)
    ws = tmp_path / "ws"
    ws.mkdir()
    with pytest.raises(VatError, match="no TF"):
        import_rosbag(bag, ws, log=lambda m: None)
    assert ws.is_dir() and not any(ws.iterdir())
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    (ws / "x").write_text("")
    with pytest.raises(VatError, match="not empty"):
        import_rosbag(_mini(tmp_path / "b2"), ws, log=lambda m: None)


# ------------------------------------------------------------------ the pipeline


def test_pipeline_gives_the_same_inventory(tiny_workspace, orig, tmp_path):
    """The whole pipeline on the imported survey and on the original (OCR off, to keep it
    short enough for every test run: codes come from the same image boxes either way)."""
    import json
    from vat.pipeline import run
    a = original_without_dropped_image(tiny_workspace, tmp_path / "orig")
    import_rosbag(spot_bag(orig, tmp_path / "b", "mcap"), tmp_path / "imp", log=lambda m: None)
    from vat.config import load_config
    cfg = load_config(overrides=["identify.read_codes=false"])
    run(a, cfg, log=lambda m: None)
    run(tmp_path / "imp", cfg, log=lambda m: None)
    _assert_same_inventory(json.loads((a / "inventory.json").read_text()),
                           json.loads((tmp_path / "imp" / "inventory.json").read_text()))


def original_without_dropped_image(tiny_workspace, dst):
    """A copy of the simulated workspace without the image the recordings leave out
    (DROP): the same input as the imported workspace, so the same inventory is expected."""
    import csv
    shutil.copytree(tiny_workspace, dst)
    path = dst / "survey" / "frames.csv"
    rows = list(csv.reader(path.open()))
    row = next(r for r in rows[1:] if r and int(r[0]) == DROP[0])
    row[rows[0].index(DROP[1])] = ""
    with path.open("w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    return dst


def _assert_same_inventory(ia, ib):
    """The same containers (tag, ISO code, size class), placed within 5 mm and 0.5 degree."""
    ca, cb = ia["containers"], ib["containers"]
    assert ia["count"] == ib["count"] == len(ca) == len(cb) > 0
    key = lambda c: (str(c.get("tag_id")), str(c.get("iso_code")), str(c.get("size_class")))  # noqa: E731
    for x, y in zip(sorted(ca, key=key), sorted(cb, key=key)):
        assert key(x) == key(y)
        assert np.linalg.norm(np.subtract(x["center"], y["center"])) < 0.005
        d = (x["heading_deg"] - y["heading_deg"]) % 180
        assert min(d, 180 - d) < 0.5
