import cv2
import numpy as np
import pycolmap
import pytest

from vat.geometry import (FisheyeCamera, T_from_quat_t, cam_from_world, invert_T, is_rotation, make_T,
                          project_points, pycolmap_camera, quat_t_from_T, quat_to_rotmat, rigid3d_from_T,
                          rotmat_to_quat, so3_exp, transform_points, heading_error_deg, box_corners)
from vat.simulate.route import spot_cam_rig

SPOT_C2 = FisheyeCamera(1920, 1080, 729.390015, 733.512451, 985.229675, 543.890869,
                        -0.0470598862, -0.0034390844, 0.0035446882, -0.0004189369)


def random_points(n=200, seed=0):
    rng = np.random.default_rng(seed)
    P = rng.uniform([-4, -3, 0.5], [4, 3, 12], (n, 3))
    return P


def test_quaternion_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(50):
        R = so3_exp(rng.normal(size=3) * 2)
        assert is_rotation(R)
        q = rotmat_to_quat(R)
        assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1)
        assert np.allclose(quat_to_rotmat(q), R, atol=1e-12)


def test_quaternion_matches_pycolmap():
    rng = np.random.default_rng(2)
    R = so3_exp(rng.normal(size=3))
    q_wxyz = rotmat_to_quat(R)
    xyzw = pycolmap.Rotation3d(R).quat
    assert np.allclose(np.abs(np.r_[xyzw[3], xyzw[:3]]), np.abs(q_wxyz), atol=1e-12)


def test_invert_and_compose():
    rng = np.random.default_rng(3)
    T = make_T(so3_exp(rng.normal(size=3)), rng.normal(size=3))
    assert np.allclose(invert_T(T) @ T, np.eye(4), atol=1e-12)
    q, t = quat_t_from_T(T)
    assert np.allclose(T_from_quat_t(q, t), T, atol=1e-12)
    P = random_points(10)
    assert np.allclose(transform_points(invert_T(T), transform_points(T, P)), P)


def test_fisheye_projection_matches_opencv():
    P = random_points()
    uv, valid = SPOT_C2.project(P)
    assert valid.all()
    cv_uv, _ = cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), SPOT_C2.K, SPOT_C2.D)
    assert np.abs(uv - cv_uv.reshape(-1, 2)).max() < 1e-6


def test_fisheye_projection_matches_pycolmap():
    P = random_points()
    uv, _ = SPOT_C2.project(P)
    cam = pycolmap_camera(SPOT_C2)
    assert np.abs(uv - cam.img_from_cam(P)).max() < 1e-6
    # and unprojection: pycolmap returns normalized image coordinates
    rays = SPOT_C2.unproject(uv)
    xy = cam.cam_from_img(uv)
    assert np.abs(rays[:, :2] / rays[:, 2:] - xy).max() < 1e-6


def test_unproject_inverts_project_and_opencv_undistort():
    P = random_points()
    uv, _ = SPOT_C2.project(P)
    rays = SPOT_C2.unproject(uv)
    assert np.allclose(rays, P / np.linalg.norm(P, axis=1, keepdims=True), atol=1e-9)
    und = cv2.fisheye.undistortPoints(uv.reshape(-1, 1, 2), SPOT_C2.K, SPOT_C2.D).reshape(-1, 2)
    assert np.abs(und - rays[:, :2] / rays[:, 2:]).max() < 1e-5


def test_project_beyond_90_degrees():
    # The ring cameras' corners reach about 86 degrees; the model stays exact past 90.
    cam = SPOT_C2
    P = np.array([[1.0, 0.0, -0.2], [0.0, 1.0, -0.5]])
    uv, valid = cam.project(P)
    assert valid.all()
    rays = cam.unproject(uv)
    assert np.allclose(rays, P / np.linalg.norm(P, axis=1, keepdims=True), atol=1e-8)


def test_cam_from_world_matches_pycolmap_rig_composition():
    """COLMAP: cam_from_world = cam_from_rig * rig_from_world, with rig = body."""
    rig = spot_cam_rig()
    T_vision_body = make_T(so3_exp([0, 0, 0.7]), [3.0, -1.0, 0.52])
    for name, rc in rig.items():
        ours = cam_from_world(T_vision_body, rc.T_body_camera)
        rig_from_world = rigid3d_from_T(invert_T(T_vision_body))
        cam_from_rig = rigid3d_from_T(invert_T(rc.T_body_camera))
        theirs = (cam_from_rig * rig_from_world).matrix()
        assert np.allclose(ours[:3], theirs, atol=1e-12)
        # a point straight ahead of each camera projects near its principal point
        ahead = transform_points(invert_T(ours), np.array([[0, 0, 5.0]]))
        uv, valid = project_points(rc.camera, ours, ahead)
        assert valid.all() and np.allclose(uv[0], [rc.camera.cx, rc.camera.cy], atol=1e-6)


def test_ring_rig_layout():
    rig = spot_cam_rig()
    fwd = {n: rc.T_body_camera[:3, 2] for n, rc in rig.items()}  # optical axes in the body frame
    assert np.allclose(fwd["c2"], [1, 0, 0], atol=1e-12)
    yaws = [np.degrees(np.arctan2(fwd[n][1], fwd[n][0])) for n in ("c0", "c1", "c2", "c3", "c4")]
    assert np.allclose(np.diff(yaws), -72.0)


def test_heading_error_symmetry():
    assert heading_error_deg(np.radians(10), np.radians(190)) == pytest.approx(0.0)
    assert heading_error_deg(np.radians(-5), np.radians(5)) == pytest.approx(10.0)
    assert heading_error_deg(np.radians(91), np.radians(0)) == pytest.approx(89.0)


def test_box_corners():
    C = box_corners([1, 2, 0], (6.0, 2.0, 3.0), np.radians(90))
    assert np.allclose(C.min(axis=0), [0, -1, 0]) and np.allclose(C.max(axis=0), [2, 5, 3])


def test_footprint_overlap_area():
    from vat.geometry import convex_overlap_area, footprint
    a = footprint([0, 0], 6.0, 2.0, 0.0)
    assert convex_overlap_area(a, a) == pytest.approx(12.0)
    assert convex_overlap_area(a, footprint([1, 0], 6.0, 2.0, 0.0)) == pytest.approx(10.0)
    assert convex_overlap_area(a, footprint([0, 0], 6.0, 2.0, np.pi / 2)) == pytest.approx(4.0)  # a cross
    assert convex_overlap_area(a, footprint([6.3, 0], 6.0, 2.0, 0.0)) == 0.0
    assert convex_overlap_area(a, footprint([0, 0], 1.0, 1.0, np.pi / 4)) == pytest.approx(1.0)  # inside


def test_footprints_of_many_centres_are_each_ones_footprint():
    from vat.geometry import footprint, footprints
    ctr = np.random.default_rng(2).uniform(-50, 50, (20, 2))
    many = footprints(ctr, 12.192, 2.438, 0.7321)
    assert all((many[i] == footprint(c, 12.192, 2.438, 0.7321)).all() for i, c in enumerate(ctr))  # the same floats


def test_convex_polygons_apart_only_where_they_share_no_area():
    from vat.geometry import convex_overlap_area, convex_polygons_apart, footprint
    rng = np.random.default_rng(11)
    a = footprint([0, 0], 12.19, 2.44, 0.3)
    bs = np.array([footprint(rng.uniform(-9, 9, 2), float(rng.choice([6.06, 12.19])), 2.44, rng.uniform(-np.pi, np.pi))
                   for _ in range(400)])
    apart = convex_polygons_apart(a, bs)
    areas = np.array([convex_overlap_area(a, b) for b in bs])
    assert (areas[apart] == 0).all()  # never apart where they overlap
    assert apart.sum() > 100 and (~apart & (areas == 0)).sum() < 0.1 * len(bs)  # and apart where they do not, mostly
    # either winding; touching is not apart
    assert not convex_polygons_apart(a, a[::-1][None])[0]
    assert not convex_polygons_apart(footprint([0, 0], 2, 2, 0), footprint([2, 0], 2, 2, 0)[None])[0]
    assert convex_polygons_apart(footprint([0, 0], 2, 2, 0), footprint([2.01, 0], 2, 2, 0)[None])[0]
    many = np.array([footprint(c, 6.06, 2.44, 0.2) for c in rng.uniform(-9, 9, (7, 2))])
    assert (convex_polygons_apart(many, bs) == np.array([convex_polygons_apart(m, bs) for m in many])).all()


def test_polygon_area():
    from vat.geometry import footprint, polygon_area
    assert polygon_area(footprint([3, -2], 6.058, 2.438, 0.7)) == pytest.approx(6.058 * 2.438)
    assert polygon_area([[0, 0], [2, 0], [0, 2]]) == pytest.approx(2.0)


def test_fisheye_projection_is_the_model_point_by_point_on_and_off_the_axis():
    """``FisheyeCamera.project`` computes each branch only where it is used; every point,
    on the optical axis, at the centre of projection, behind the camera or not finite,
    gets what the equidistant model gives it alone."""
    import math
    from vat.geometry import FisheyeCamera
    cam = FisheyeCamera(1920, 1080, 730.0, 731.0, 990.0, 550.0, -0.04, -0.017, 0.011, -0.002)
    rng = np.random.default_rng(5)
    P = np.concatenate([rng.normal(size=(500, 3)) * [3, 2, 4] + [0, 0, 2],
                        [[0, 0, 2.0], [0, 0, -2.0], [0, 0, 1e-13], [1e-13, 0, 0], [0, 0, 0], [8e-13, 0, 8e-13],
                         [0.5, -0.2, -1.0], [np.nan, 0, 1], [0, 0, np.nan], [0, np.inf, 1]]])
    with np.errstate(invalid="ignore", over="ignore"):
        uv, valid = cam.project(P)
    for (x, y, z), (u, v), ok in zip(P, uv, valid):
        r = math.hypot(x, y)
        th = math.nan if math.isnan(r) or math.isnan(z) else math.atan2(r, z)
        s = (cam.distort_theta(th) / r) if r > 1e-12 else 1.0 / max(z, 1e-12) if not math.isnan(z) else math.nan
        assert ok == (math.hypot(r, z) > 1e-12 and th < cam.max_theta())
        if ok:  # math's atan2 and hypot may differ from numpy's in the last bit
            with np.errstate(invalid="ignore"):
                want = (cam.fx * x * s + cam.cx, cam.fy * y * s + cam.cy)
            assert np.allclose((u, v), want, rtol=1e-12, atol=1e-9, equal_nan=True)
