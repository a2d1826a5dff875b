"""The ego-motion tracker, time steps, the workspace stage and track import.

The synthetic tests build their own geometry (a Spot CAM+-like fisheye, containers as
3D boxes, robot poses) and run in well under a second each; the workspace tests use the
tiny simulated survey with the noisy-truth stand-in detector of tools/compare_trackers.py
(test code, not the pipeline).
"""
import importlib.util
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from vat.config import TrackConfig
from vat.errors import VatError
from vat.geometry import (R_BODY_CVCAM, FisheyeCamera, box_corners, invert_T, make_T, rot_x,
                          rot_y, rot_z, transform_points)
from vat.mot import read_mot, write_mot
from vat.mot_metrics import OVERALL, score_mot_many
from vat.track import (EgoSortTracker, KalmanBoxTrack, SortTracker, box_plane, frame_steps,
                       import_tracks, iou_matrix, track_workspace, warp_boxes, warp_pixels)

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("compare_trackers", ROOT / "tools" / "compare_trackers.py")
compare_trackers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(compare_trackers)

# Spot CAM+ ring camera at full resolution (the published c0 calibration)
CAM = FisheyeCamera(1920, 1080, 731.2, 731.9, 968.4, 548.1,
                    -0.0470598862, -0.0034390844, 0.0035446882, -0.0004189369)
T_BODY_CAM = make_T(R_BODY_CVCAM, [0.21, 0.0, 0.23])  # forward camera, 0.75 m over the ground


def silhouette(points_world, T_world_cam, camera=CAM):
    """Truth box of world points (the outline of a 3D box, densely sampled) in the image,
    clipped; None when fewer than 20 % of the points are in the image."""
    P = transform_points(invert_T(T_world_cam), points_world)
    uv, ok = camera.project(P)
    ok &= P[:, 2] > -1e9  # the fisheye sees past 90 degrees; keep all valid points
    inside = ok & (uv[:, 0] >= 0) & (uv[:, 0] <= camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= camera.height)
    if inside.mean() < 0.2:
        return None
    p = uv[ok]
    return np.array([max(p[:, 0].min(), 0), max(p[:, 1].min(), 0),
                     min(p[:, 0].max(), camera.width), min(p[:, 1].max(), camera.height)])


def box_edge_points(center, size, yaw, n=25):
    """Points along the 12 edges of a yaw-oriented box standing on the ground."""
    c = box_corners(center, size, yaw)
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
             (0, 4), (1, 5), (2, 6), (3, 7)]
    s = np.linspace(0, 1, n)[:, None]
    return np.concatenate([c[a] + s * (c[b] - c[a]) for a, b in edges])


def body_pose(x, y, yaw_deg):
    return make_T(rot_z(np.radians(yaw_deg)), [x, y, 0.52])


# ------------------------------------------------------------------ the warp itself


def test_rotation_warp_moves_pixels_exactly_as_the_projected_truth():
    rng = np.random.default_rng(1)
    # points at known depths (3 to 30 m) spread over the field of view
    rays = rng.normal(size=(200, 3))
    rays[:, 2] = np.abs(rays[:, 2]) + 0.3
    X1 = rays / np.linalg.norm(rays, axis=1, keepdims=True) * rng.uniform(3, 30, (200, 1))
    R = rot_y(np.radians(-17.0)) @ rot_x(np.radians(2.0))  # a turn, with a little pitch
    X2 = X1 @ R.T
    uv1, ok1 = CAM.project(X1)
    uv2, ok2 = CAM.project(X2)
    ok = ok1 & ok2
    warped, valid = warp_pixels(CAM, uv1[ok], make_T(R))
    assert valid.all()
    np.testing.assert_allclose(warped, uv2[ok], atol=1e-6)


def test_full_motion_warp_with_the_right_plane_is_exact():
    # a container face 6 m in front, camera moves 0.5 m forward-left and turns 10 degrees
    rng = np.random.default_rng(2)
    X1 = np.stack([rng.uniform(-3, 3, 50), rng.uniform(-2, 0.7, 50), np.full(50, 6.0)], axis=1)
    T21 = make_T(rot_y(np.radians(10.0)), [0.3, 0.0, -0.4])
    uv1, _ = CAM.project(X1)
    uv2, _ = CAM.project(transform_points(T21, X1))
    plane = np.tile([0.0, 0.0, 1.0, 6.0], (50, 1))  # z = 6
    warped, valid = warp_pixels(CAM, uv1, T21, plane)
    assert valid.all()
    np.testing.assert_allclose(warped, uv2, atol=1e-6)
    # rotation only is off by the parallax: tens of pixels
    rot_only, _ = warp_pixels(CAM, uv1, T21)
    assert np.abs(rot_only - uv2).max() > 20


def test_box_warp_follows_the_true_box_under_a_turn():
    # a 20 ft container 9 m away, seen by the forward camera; the robot turns in place
    pts = box_edge_points([9.0, 2.0, 0.0], (6.06, 2.44, 2.59), np.radians(80))
    T1 = body_pose(0, 0, 0) @ T_BODY_CAM
    b1 = silhouette(pts, T1)
    for yaw in (10.0, 20.0, 35.0):
        T2 = body_pose(0, 0, yaw) @ T_BODY_CAM
        b2 = silhouette(pts, T2)
        moved = warp_boxes(CAM, b1[None], invert_T(T2) @ T1)[0]
        assert iou_matrix(moved[None], b2[None])[0, 0] > 0.9, (yaw, moved, b2)
        # the plain box, where SORT would look, has lost it
        assert iou_matrix(b1[None], b2[None])[0, 0] < 0.3 or yaw < 30


def test_box_plane_distance_from_the_container_height():
    pts = box_edge_points([8.0, -1.0, 0.0], (6.06, 2.44, 2.59), np.radians(90))
    T = body_pose(0, 0, 0) @ T_BODY_CAM
    plane, cam_h = box_plane(CAM, silhouette(pts, T), T)
    # the near face is at x = 8 - 1.22; the plane faces the camera along the box centre
    dist = plane[3] - plane[:3] @ T[:3, 3]
    assert dist == pytest.approx(6.78 - 0.21, rel=0.08)
    assert cam_h == pytest.approx(0.75, abs=0.1)


def test_leaving_the_view_gives_nan():
    b = np.array([[1700.0, 400.0, 1900.0, 700.0]])
    T21 = make_T(rot_y(np.radians(80.0)))  # turned far away from it
    assert np.isnan(warp_boxes(CAM, b, T21)).all()
    assert np.isfinite(warp_boxes(CAM, b, np.eye(4))).all()


# ------------------------------------------------------------------ a turn in place


def turn_sequence():
    """The robot walks 3 frames, then turns clockwise in place 20 degrees a frame (one
    step 40: a failed log point), then walks on; one container ahead-right."""
    container = box_edge_points([11.0, -3.0, 0.0], (6.06, 2.44, 2.59), np.radians(90))
    poses, t = [], []
    x, yaw, time = 0.0, 20.0, 0.0
    plan = [("walk", 1)] * 3 + [("turn", 1), ("turn", 2), ("turn", 1), ("turn", 1)] + [("walk", 1)] * 3
    for kind, steps in plan:
        time += steps / 1.7
        if kind == "walk":
            x += 0.47 * steps
        else:
            yaw -= 20.0 * steps
        poses.append(body_pose(x * np.cos(np.radians(yaw)), x * np.sin(np.radians(yaw)), yaw))
        t.append(time)
    return container, poses, np.array(t)


def run_turn(tracker_kind):
    container, poses, t = turn_sequence()
    steps = frame_steps(t)
    if tracker_kind == "ego":
        tracker = EgoSortTracker(CAM, iou_min=0.3, min_hits=3, max_age=3)
    else:
        tracker = SortTracker(iou_min=0.3, min_hits=3, max_age=3)
    ids, n_visible = [], 0
    for T_wb, dt in zip(poses, steps):
        T = T_wb @ T_BODY_CAM
        box = silhouette(container, T)
        dets = np.empty((0, 5)) if box is None else np.append(box, 0.9)[None]
        n_visible += box is not None
        out = (tracker.update(dets, T, dt) if tracker_kind == "ego" else tracker.update(dets, dt=dt))
        ids += [int(i) for i in out[:, 4]]
    return ids, n_visible


def test_a_track_survives_a_turn_in_place_with_ego_and_is_lost_with_sort():
    ego_ids, n = run_turn("ego")
    assert n == 10  # the container stays in view throughout
    assert set(ego_ids) == {1} and len(ego_ids) == n  # one track, reported in every frame
    sort_ids, _ = run_turn("sort")
    assert len(set(sort_ids)) >= 2  # SORT loses it in the turn and starts again


def test_time_steps_follow_the_timestamps():
    t = np.array([0.0, 0.59, 1.18, 2.35, 2.94, 4.70])  # 1.7 fps, two failed log points
    np.testing.assert_allclose(frame_steps(t), [1, 1, 1, 1.983, 1, 2.983], atol=0.01)
    track = KalmanBoxTrack(np.array([100.0, 100.0, 140.0, 180.0]), 1)
    track.kf.x[4, 0] = 5.0  # 5 px a frame to the right
    before = track.kf.x[0, 0]
    track.predict(dt=2.0)
    assert track.kf.x[0, 0] - before == pytest.approx(10.0)
    assert track.time_since_update == 1  # one frame, however long


# ------------------------------------------------------------------ the workspace stage


def _survey_copy(src: Path, dst: Path, drop=()):
    """A copy of a workspace's survey (images linked), with ``drop`` (frame, camera) images
    removed from frames.csv."""
    (dst / "survey").mkdir(parents=True)
    # the images stay where they are: the rig says so (vat refuses images outside survey/ otherwise)
    (dst / "survey" / "rig.yaml").write_text((src / "survey" / "rig.yaml").read_text() + "allow_outside_images: true\n")
    (dst / "survey" / "images").symlink_to(src / "survey" / "images")
    lines = (src / "survey" / "frames.csv").read_text().splitlines()
    head = lines[0].split(",")
    out = [lines[0]]
    for line in lines[1:]:
        cells = line.split(",")
        for frame, cam in drop:
            if int(cells[0]) == frame:
                cells[head.index(cam)] = ""
        out.append(",".join(cells))
    (dst / "survey" / "frames.csv").write_text("\n".join(out) + "\n")
    (dst / "truth").symlink_to(src / "truth")
    return dst


@pytest.mark.parametrize("tracker", ["ego", "sort"])
def test_track_workspace_on_the_tiny_survey(tiny_workspace, tmp_path, tracker):
    ws = _survey_copy(tiny_workspace, tmp_path / "ws")
    det = tmp_path / "det"
    compare_trackers.noisy_truth_detections(ws, det, seed=3)
    logs = []
    summary = track_workspace(ws, TrackConfig(tracker=tracker), log=logs.append, detections_dir=det)
    assert summary["tracker"] == tracker and "ms per frame" in logs[0]
    files = sorted((ws / "tracks").glob("c*.txt"))
    assert [f.stem for f in files] == ["c0", "c1", "c2", "c3", "c4"]
    n_frames = summary["frames"]
    owner = {}
    for f in files:
        rows = read_mot(f)
        assert set(rows[:, 0]) <= set(range(1, n_frames + 1))
        assert np.all(rows[:, 7:] == -1) and np.all((rows[:, 6] > 0) & (rows[:, 6] <= 1))
        for tid in set(rows[:, 1].astype(int)):
            assert owner.setdefault(tid, f.stem) == f.stem  # IDs unique across cameras
    assert len(owner) >= 3
    meta = json.loads((ws / "tracks" / "tracking.json").read_text())
    assert meta["max_age"] == 3 and meta["time_scaled"] is True
    seqs = {f.stem: (ws / "truth" / "mot" / f.name, f) for f in files}
    assert score_mot_many(seqs)[OVERALL]["mota"] > 0.6


def test_track_workspace_steps_frames_without_images(tiny_workspace, tmp_path):
    ws = _survey_copy(tiny_workspace, tmp_path / "ws", drop=[(2, "c1"), (3, "c1")])
    det = tmp_path / "det"
    compare_trackers.noisy_truth_detections(ws, det, seed=1, miss=0.0, fp=0.0)
    # the stand-in detector saw the images; the survey now says c1 has none in frames 2, 3
    dets = json.loads((det / "c1.json").read_text())
    (det / "c1.json").write_text(json.dumps([d for d in dets if d["frame"] not in (2, 3)]))
    track_workspace(ws, TrackConfig(max_age=3), log=lambda *a: None, detections_dir=det)
    rows = read_mot(ws / "tracks" / "c1.txt")
    assert not set(rows[:, 0]) & {3, 4}
    # two frames without images are bridged (max_age 3): the same IDs before and after
    # (reported again once the track has min_hits = 3 matches: frames 1, 2, 5 -> from 6)
    before, after = set(rows[rows[:, 0] == 2, 1]), set(rows[rows[:, 0] == 6, 1])
    assert before and before <= after
    # no detections folder at all is a clear error
    with pytest.raises(VatError, match="no detections folder"):
        track_workspace(ws, TrackConfig(), log=lambda *a: None, detections_dir=tmp_path / "none")
    with pytest.raises(VatError, match="unknown tracker"):
        track_workspace(ws, TrackConfig(tracker="deepsort"), log=lambda *a: None, detections_dir=det)
    bad = tmp_path / "bad"
    bad.mkdir()
    for cam in ("c0", "c1", "c2", "c3", "c4"):
        (bad / f"{cam}.json").write_text("[]")
    (bad / "c2.json").write_text(json.dumps([{"frame": 999, "camera": "c2", "bbox": [0, 0, 1, 1]}]))
    with pytest.raises(VatError, match="not a frame of the survey"):
        track_workspace(ws, TrackConfig(), log=lambda *a: None, detections_dir=bad)


# ------------------------------------------------------------------ import


def test_import_mot_tracks_renumbers_ids_across_cameras(tiny_workspace, tmp_path):
    ws = _survey_copy(tiny_workspace, tmp_path / "ws")
    src = tmp_path / "src"
    write_mot(src / "c0.txt", [[1, 1, 10, 20, 30, 40, 1], [2, 1, 12, 20, 30, 40, 1], [2, 2, 100, 20, 30, 40, 1]])
    write_mot(src / "c3" / "gt" / "gt.txt", [[1, 1, 50, 60, 70, 80, 0.5]])
    logs = []
    mapping = import_tracks(ws, src, fmt="mot", log=logs.append)
    c0, c3 = read_mot(ws / "tracks" / "c0.txt"), read_mot(ws / "tracks" / "c3.txt")
    assert c0[:, 1].tolist() == [1, 1, 2] and c3[:, 1].tolist() == [3]
    assert c3[0, 6] == 0.5 and np.all(c0[:, 7:] == -1)
    np.testing.assert_allclose(c0[0, 2:6], [10, 20, 30, 40])
    assert mapping["cameras"]["c3"]["ids"] == {"1": 3}
    assert read_mot(ws / "tracks" / "c1.txt").shape == (0, 10)  # cameras without tracks: empty
    assert json.loads((ws / "tracks" / "import.json").read_text())["format"] == "mot"
    # the thesis' way: the ground-truth tracks themselves
    import_tracks(ws, ws / "truth" / "mot", log=lambda *a: None)
    ids = [set(read_mot(f)[:, 1]) for f in sorted((ws / "tracks").glob("c*.txt"))]
    assert sum(len(s) for s in ids) == len(set().union(*ids))
    # frames outside the survey are refused
    write_mot(src / "c0.txt", [[500, 1, 10, 20, 30, 40, 1]])
    with pytest.raises(VatError, match="not a survey frame"):
        import_tracks(ws, src, log=lambda *a: None)
    with pytest.raises(VatError, match="no per-camera tracks"):
        import_tracks(ws, tmp_path, log=lambda *a: None)


def test_import_cvat_exports(tmp_path):
    ws = tmp_path / "ws"  # no survey: frames are not checked, the five ring cameras are assumed
    src = tmp_path / "cvat"
    src.mkdir()
    with zipfile.ZipFile(src / "c1.zip", "w") as zf:
        zf.writestr("gt/gt.txt", "1,4,10,20,30,40,1,1,1.0\n2,4,11,20,30,40,1,1,1.0\n"
                                 "2,5,200,20,30,40,0,1,1.0\n3,6,300,20,30,40,1,2,1.0\n")
        zf.writestr("gt/labels.txt", "container\ncar\n")
    (src / "c2" / "gt").mkdir(parents=True)
    (src / "c2" / "gt" / "gt.txt").write_text("1,4,5,5,10,10,1,1,1.0\n")
    (src / "c2" / "gt" / "labels.txt").write_text("container\ncar\n")
    import_tracks(ws, src, fmt="cvat", label="container", log=lambda *a: None)
    c1, c2 = read_mot(ws / "tracks" / "c1.txt"), read_mot(ws / "tracks" / "c2.txt")
    # the ignored box (not_ignored 0) and the car are left out; IDs renumbered
    assert c1[:, 0].tolist() == [1, 2] and c1[:, 1].tolist() == [1, 1]
    assert c2[:, 1].tolist() == [2] and np.all(c1[:, 6] == 1)
    with pytest.raises(VatError, match="unknown track format"):
        import_tracks(ws, src, fmt="kitti")


# ------------------------------------------------------------------ matching and revival


def test_confirmed_tracks_are_matched_before_tentative_ones():
    """A container the detector cut in two for a frame left a newborn track on one piece;
    the next frame's whole box overlaps that piece more than the confirmed track's
    (shrunken) box, and still goes to the confirmed track."""
    confirmed = KalmanBoxTrack(np.array([800.0, 300, 1200, 560]), 1)
    confirmed.hits = 5
    newborn = KalmanBoxTrack(np.array([800.0, 400, 1200, 700]), 2)
    whole = np.array([[800.0, 300, 1200, 700]])
    predicted = np.array([t.box for t in (confirmed, newborn)])
    assert iou_matrix(whole, predicted)[0].tolist() == pytest.approx([0.65, 0.75])
    tracker = EgoSortTracker(CAM)
    tracker.tracks = [confirmed, newborn]
    matches, unmatched = tracker.match(whole, predicted)
    assert matches.tolist() == [[0, 0]] and unmatched.size == 0
    tracker.confirmed_first = False  # SORT: one assignment for all, the newborn wins
    matches, _ = tracker.match(whole, predicted)
    assert matches.tolist() == [[0, 1]]


@pytest.mark.parametrize("lost_frames, same", [(None, True), (20, False)])
def test_a_container_seen_again_after_long_comes_back_as_itself(lost_frames, same):
    """Containers do not move: by default a lost track's outline waits for the rest of the
    survey (here 30 frames unseen, longer than a 20-frame limit would keep it)."""
    assert EgoSortTracker(CAM).lost_frames is None
    container = box_edge_points([9.0, 0.0, 0.0], (6.06, 2.44, 2.59), 0.0)
    T = body_pose(0.0, 0.0, 0.0) @ T_BODY_CAM
    box = np.append(silhouette(container, T), 0.9)[None]
    tracker = EgoSortTracker(CAM, iou_min=0.3, min_hits=3, max_age=3, lost_frames=lost_frames)
    ids = []
    for frame in range(40):
        out = tracker.update(box if frame < 6 or frame >= 36 else np.empty((0, 5)), T, 1.0)
        ids.append({int(i) for i in out[:, 4]})
    first, last = ids[5], ids[39]
    assert len(first) == 1 and len(last) == 1
    assert (first == last) == same
