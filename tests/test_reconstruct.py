"""Reconstruction on the tiny simulated survey (ground-truth tracks) and on a Strecha set."""
import json
import os
from pathlib import Path

import numpy as np
import pytest

from vat.config import ReconstructConfig
from vat.errors import VatError
from vat.io import read_cloud_ply
from vat.reconstruct import distance_to_box_surface, reconstruct
from vat.survey import load_survey

ROOT = Path(__file__).resolve().parents[1]
FOUNTAIN = ROOT.parent / "shared" / "data" / "strecha" / "fountain-P11"
slow = pytest.mark.skipif(not os.environ.get("VAT_SLOW"), reason="slow: set VAT_SLOW=1")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    from vat.simulate import simulate
    ws = tmp_path_factory.mktemp("recon") / "tiny"
    simulate(str(ROOT / "configs" / "scenes" / "tiny.yaml"), str(ws))
    logs = []
    summary = reconstruct(ws, tracks_dir=ws / "truth" / "mot", log=logs.append)
    return ws, summary, logs


def test_box_surface_distance():
    from vat.geometry import box_corners
    C = box_corners([0, 0, 0], (4.0, 2.0, 2.0), 0.3)
    R = np.array([[np.cos(0.3), -np.sin(0.3), 0], [np.sin(0.3), np.cos(0.3), 0], [0, 0, 1]])
    local = np.array([[0, 0, 1.0], [2.5, 0, 1.0], [0, 0, 2.0], [0, 0, 3.0], [2.0, 1.0, 2.0], [3, 2, 3]])
    d = distance_to_box_surface(local @ R.T, C)
    np.testing.assert_allclose(d, [1.0, 0.5, 0.0, 1.0, 0.0, np.sqrt(3)], atol=1e-12)


def test_occluder_votes_hit_what_stands_in_front_of_the_dominant_face():
    """A container's long wall (y = 10) and its end face (x = 3, behind the wall's plane as
    seen from the cameras), a car in front of the wall and ground before it: in every image
    the car and the ground are voted occluders, both faces of the container never."""
    from vat.reconstruct.occluders import _occluder_votes
    rng = np.random.default_rng(3)
    wall = np.c_[rng.uniform(-3, 3, 200), np.full(200, 10.0), rng.uniform(0.2, 2.6, 200)]
    end = np.c_[np.full(40, 3.0), rng.uniform(10.2, 12.0, 40), rng.uniform(0.2, 2.6, 40)]
    car = np.c_[rng.uniform(-1.5, 0.5, 40), np.full(40, 7.5), rng.uniform(0.3, 1.4, 40)]
    ground = np.c_[rng.uniform(-3, 3, 20), rng.uniform(8.0, 9.5, 20), np.zeros(20)]
    X = np.vstack([wall, end, car, ground])
    kind = ["wall"] * 200 + ["end"] * 40 + ["car"] * 40 + ["ground"] * 20
    centres = [np.array([x, 0.0, 0.7]) for x in (-2.0, 0.0, 2.0)]
    rows = {li: (np.arange(len(X)), X) for li in range(len(centres))}
    votes, seen = _occluder_votes(rows, centres)
    for i, k in enumerate(kind):
        assert seen[i] == 3
        assert (votes.get(i, 0) == 3) if k in ("car", "ground") else (votes.get(i, 0) == 0), (i, k)


def test_the_occluder_planes_are_drawn_from_three_distinct_points_uniformly():
    from collections import Counter
    from vat.reconstruct.occluders import _distinct_triples
    t = _distinct_triples(np.random.default_rng(0), 4, 24000)
    assert ((t[:, 0] != t[:, 1]) & (t[:, 0] != t[:, 2]) & (t[:, 1] != t[:, 2])).all() and t.min() == 0 and t.max() == 3
    counts = Counter(map(tuple, t.tolist()))
    assert len(counts) == 24 and min(counts.values()) > 850 and max(counts.values()) < 1150  # 1000 each expected
    assert sorted(_distinct_triples(np.random.default_rng(1), 3, 1)[0]) == [0, 1, 2]


def test_sparse_model_opens_with_rig_and_survey_poses(tiny):
    import pycolmap
    ws, summary, _ = tiny
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    survey = load_survey(ws)
    assert rec.num_cameras() == 5 and rec.num_rigs() == 1
    rig = next(iter(rec.rigs.values()))
    assert rig.num_sensors() == 5
    assert rec.num_frames() == len(survey.frames) and rec.num_reg_frames() == len(survey.frames)
    assert rec.num_images() == survey.n_images
    by_name = {(f.images[c]): (f, c) for f in survey.frames for c in f.images}
    for im in rec.images.values():
        f, c = by_name[im.name]
        np.testing.assert_allclose(im.cam_from_world().matrix(), survey.cam_from_world(f, c)[:3, :], atol=1e-8)
        assert rec.camera(im.camera_id).model.name == "OPENCV_FISHEYE"
    assert summary["num_points3D"] == rec.num_points3D() > 200


def test_points_on_true_container_surfaces_and_small_error(tiny):
    import pycolmap
    ws, summary, _ = tiny
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() <= 1.0
    assert summary["mean_reprojection_error"] == pytest.approx(rec.compute_mean_reprojection_error(), abs=1e-6)
    truth = json.loads((ws / "truth" / "containers.json").read_text())["containers"]
    X = np.array([p.xyz for p in rec.points3D.values()])
    d = np.min([distance_to_box_surface(X, c["corners"]) for c in truth], axis=0)
    assert np.median(d) < 0.05
    assert np.mean(d < 0.25) > 0.8


def test_track_clouds_and_links(tiny):
    ws, summary, logs = tiny
    index = json.loads((ws / "clouds" / "index.json").read_text())
    truth = {c["index"]: c for c in json.loads((ws / "truth" / "containers.json").read_text())["containers"]}
    assert len(index["tracks"]) >= 4
    for name, entry in index["tracks"].items():
        cl = read_cloud_ply(ws / "clouds" / entry["file"])
        assert len(cl["xyz"]) == entry["points"] > 0
        d = distance_to_box_surface(cl["xyz"], truth[entry["track_id"]]["corners"])
        assert np.median(d) < 0.10, name
    links = json.loads((ws / "sparse" / "track_links.json").read_text())["links"]
    cross = [l for l in links if l["cross_camera"]]
    assert cross, "no track shares points across cameras"
    # with ground-truth tracks, a link joins two views of the same container (same id)
    strong = [l for l in cross if l["shared_points"] >= 10]
    assert strong and all(l["a"].split(":")[1] == l["b"].split(":")[1] for l in strong)
    point_tracks = json.loads((ws / "sparse" / "point_tracks.json").read_text())
    assert len(point_tracks) == summary["num_points3D"]
    assert any("features" in m for m in logs) and any("bundle adjustment" in m for m in logs)
    assert not [p for p in ws.iterdir() if p.name.startswith(".")]  # no temp folders left


def test_missing_tracks_folder_is_a_vat_error(tiny, tmp_path):
    ws, _, _ = tiny
    with pytest.raises(VatError, match="tracks folder not found"):
        reconstruct(ws, tracks_dir=tmp_path / "nope", log=lambda m: None)


def test_strict_angle_gives_fewer_points(tiny):
    ws, summary, _ = tiny
    import shutil
    ws2 = ws.parent / "tiny_angle"
    if not ws2.exists():
        shutil.copytree(ws / "survey", ws2 / "survey")
    s = reconstruct(ws2, ReconstructConfig(min_tri_angle_deg=15.0), tracks_dir=ws / "truth" / "mot",
                    log=lambda m: None)
    assert s["num_points3D"] < summary["num_points3D"]


@pytest.mark.skipif(not FOUNTAIN.is_dir(), reason=f"Strecha data not found at {FOUNTAIN}")
def test_strecha_fountain_reduced(tmp_path):
    import pycolmap
    from vat.import_strecha import import_strecha, read_strecha_camera
    ws = tmp_path / "fountain"
    import_strecha(FOUNTAIN, ws, scale=0.25, log=lambda m: None)
    s = reconstruct(ws, log=lambda m: None)
    assert s["num_points3D"] > 1000
    assert s["mean_reprojection_error"] <= 1.0
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() <= 1.0
    for im in rec.images.values():
        _, R, t, _ = read_strecha_camera(FOUNTAIN / "gt_dense_cameras" / f"{Path(im.name).name}.camera")
        T = im.cam_from_world().matrix()
        np.testing.assert_allclose(T[:, :3], R.T, atol=1e-5)
        np.testing.assert_allclose(T[:, 3], -R.T @ t, atol=1e-4)


@slow
@pytest.mark.slow
@pytest.mark.skipif(not FOUNTAIN.is_dir(), reason=f"Strecha data not found at {FOUNTAIN}")
def test_strecha_fountain_full_resolution(tmp_path):
    from vat.import_strecha import import_strecha
    ws = tmp_path / "fountain"
    import_strecha(FOUNTAIN, ws, log=lambda m: None)
    s = reconstruct(ws, log=lambda m: None)
    assert s["num_points3D"] > 4000 and s["mean_reprojection_error"] <= 1.0


# ------------------------------------------------------------ BA options under noise

NOISE = {"position_sigma": 0.02, "drift_per_m": 0.01, "yaw_drift_deg_per_m": 0.05,
         "calib_focal_rel": 0.01, "calib_rot_deg": 0.5}


@pytest.fixture(scope="module")
def tiny_noisy(tmp_path_factory):
    """The tiny survey with pose and calibration noise, reconstructed with structure-only
    bundle adjustment."""
    import yaml
    from vat.simulate import simulate
    d = tmp_path_factory.mktemp("recon_noisy")
    doc = yaml.safe_load((ROOT / "configs" / "scenes" / "tiny.yaml").read_text())
    doc["noise"] = NOISE
    (d / "scene.yaml").write_text(yaml.safe_dump(doc))
    ws = d / "tiny"
    simulate(str(d / "scene.yaml"), str(ws), log=lambda m: None)
    summary = reconstruct(ws, ReconstructConfig(ba_refine="points"), tracks_dir=ws / "truth" / "mot",
                          log=lambda m: None)
    return ws, summary


def _poses(rec):
    return {im.name: im.cam_from_world().matrix() for im in rec.images.values()}


def _pose_change(rec, ref):
    """Largest camera centre change (m) and rotation change (deg) between rec and ref poses."""
    dc, dr = [], []
    for name, T in _poses(rec).items():
        R0, t0 = ref[name][:, :3], ref[name][:, 3]
        dc.append(np.linalg.norm(-T[:, :3].T @ T[:, 3] + R0.T @ t0))
        dr.append(np.degrees(np.arccos(np.clip((np.trace(T[:, :3] @ R0.T) - 1) / 2, -1, 1))))
    return max(dc), max(dr)


def _assert_survey_poses_and_intrinsics(ws):
    import pycolmap
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    survey = load_survey(ws)
    by_name = {f.images[c]: (f, c) for f in survey.frames for c in f.images}
    for im in rec.images.values():
        f, c = by_name[im.name]
        np.testing.assert_allclose(im.cam_from_world().matrix(), survey.cam_from_world(f, c)[:3, :], atol=1e-8)
    for cam in rec.cameras.values():  # intrinsics untouched too
        rc = survey.cameras[f"c{cam.camera_id - 1}"].camera
        np.testing.assert_allclose(cam.params[:2], [rc.fx, rc.fy], rtol=1e-12)


def test_structure_only_keeps_noisy_survey_poses(tiny_noisy):
    ws, summary = tiny_noisy
    assert summary["ba"]["refine"] == ["points"] and summary["config"]["ba_refine"] == "points"
    _assert_survey_poses_and_intrinsics(ws)


def test_auto_refines_odometry_and_keeps_declared_exact_poses(tiny_noisy, tmp_path):
    """The default ``auto``: a survey that does not declare its poses exact (robot
    odometry) gets focal, distortion, rig and poses refined; one that declares
    ``pose_sigma_m: 0`` keeps its poses, rig and intrinsics."""
    import shutil
    import yaml
    from vat.reconstruct import AUTO_REFINE
    ws, _ = tiny_noisy
    assert ReconstructConfig().ba_refine == "auto"
    odo = tmp_path / "odometry"
    shutil.copytree(ws / "survey", odo / "survey")
    s = reconstruct(odo, tracks_dir=ws / "truth" / "mot", log=lambda m: None)
    assert s["ba"]["refine"] == sorted(AUTO_REFINE.split(",")) and s["config"]["ba_refine"] == "auto"
    assert s["mean_reprojection_error"] <= 1.0
    exact = tmp_path / "exact"
    shutil.copytree(ws / "survey", exact / "survey")
    rig = exact / "survey" / "rig.yaml"
    doc = yaml.safe_load(rig.read_text())
    doc["pose_sigma_m"] = 0
    rig.write_text(yaml.safe_dump(doc, sort_keys=False))
    s = reconstruct(exact, tracks_dir=ws / "truth" / "mot", log=lambda m: None)
    assert s["ba"]["refine"] == ["points"]
    _assert_survey_poses_and_intrinsics(exact)


@pytest.mark.parametrize("refine", ["focal,extra", "rig", "positions", "poses"])
def test_ba_refine_options_run_and_stay_sane(tiny_noisy, refine):
    import pycolmap
    from vat.reconstruct import DEFAULTS, bundle_adjust
    ws, summary = tiny_noisy
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    before = _poses(rec)
    f_before = {cid: np.array(c.params) for cid, c in rec.cameras.items()}
    logs = []
    out = bundle_adjust(rec, DEFAULTS, logs.append, refine=refine, prior_sigma_m=0.05)
    assert out["refine"] == sorted(refine.split(","))
    assert "accepted" in out and any(refine.split(",")[0] in m for m in logs)
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() <= 1.5
    dc, dr = _pose_change(rec, before)
    if refine in ("focal,extra", "positions"):
        assert dr < 1e-4                      # rotations stay the survey's
    if refine == "focal,extra":
        assert dc < 1e-6
        for cid, c in rec.cameras.items():    # focal lengths move by little (the noise is 1 %)
            assert abs(c.params[0] / f_before[cid][0] - 1) < 0.05
    assert dc < DEFAULTS["ba_max_position_change_m"] and dr < DEFAULTS["ba_max_rotation_change_deg"]
    if refine in ("positions", "poses"):      # no flip: every camera's view direction stays put
        for name, T in _poses(rec).items():
            assert T[2, :3] @ before[name][2, :3] > np.cos(np.radians(5))


def test_ba_refine_through_reconstruct_and_bad_value(tiny_noisy, tmp_path):
    ws, _ = tiny_noisy
    with pytest.raises(VatError, match="ba_refine"):
        reconstruct(ws, ReconstructConfig(ba_refine="focal,wings"), tracks_dir=ws / "truth" / "mot",
                    log=lambda m: None)
    import shutil
    ws2 = tmp_path / "tiny_refine"
    shutil.copytree(ws / "survey", ws2 / "survey")
    s = reconstruct(ws2, ReconstructConfig(ba_refine="focal,positions"), tracks_dir=ws / "truth" / "mot",
                    log=lambda m: None)
    assert s["ba"]["refine"] == ["focal", "positions"] and s["config"]["ba_refine"] == "focal,positions"
    assert s["num_points3D"] > 200 and s["mean_reprojection_error"] <= 1.0


def test_a_matching_task_reads_its_views_features_from_disk_and_matches_as_in_memory(tiny, tmp_path):
    """The matching tasks are sent views without descriptors, keypoints or rays (a task's
    arguments pass through the run's Dask scheduler); they read them from the features
    tasks' files and find the matches the in-memory views give."""
    import copy
    import pickle
    from vat.reconstruct import DEFAULTS
    from vat.reconstruct.features import extract_features, load_descriptors
    from vat.reconstruct.matching import intra_track_pairs, match_pair
    from vat.reconstruct.rig import build_rig_reconstruction
    from vat.reconstruct.stage import _images_with_boxes, _track_views, _views_for, load_tracks, match_chunk
    ws = tiny[0]
    quiet = lambda *a: None  # noqa: E731
    cfg, opts = ReconstructConfig(), dict(DEFAULTS)
    survey = load_survey(ws)
    _, image_ids, _ = build_rig_reconstruction(survey, opts["ref_sensor"])
    images = _images_with_boxes(survey, load_tracks(survey, ws / "truth" / "mot"), image_ids, quiet)
    extract_features(images, survey, opts, ws, tmp_path, quiet)
    pairs = intra_track_pairs(images, _track_views(images), cfg, opts)[:24]
    views = _views_for(images, pairs)
    assert views and all(v.xy is None and v.rays is None and v.desc is None for v in views.values())
    held = sum(images[li].xy.nbytes + images[li].rays.nbytes for li in views)
    assert len(pickle.dumps(views)) < held / 2  # the keypoints stay out of the task
    got = match_chunk(str(ws), pairs, views, cfg, opts)

    def in_memory(li):
        im = copy.copy(images[li])
        im.desc = np.asarray(load_descriptors(im.desc_file))
        return im
    want = [match_pair(in_memory(a), images[a].members[ka], in_memory(b), images[b].members[kb], survey, cfg, opts)
            for a, b, ka, kb in pairs]
    assert sum(len(m) for m in want) > 100
    assert all(np.array_equal(g, w) for g, w in zip(got, want))


def test_the_bundle_adjustment_line_gives_the_error_of_the_points_kept(tiny):
    """The error the bundle adjustment reports is that of the points within
    ``max_error_px`` (a few diverged points, dropped next, would make the plain mean
    meaningless), with how many lie beyond."""
    import re
    _, summary, logs = tiny
    line = next(m for m in logs if m.startswith("reconstruct: bundle adjustment (") and "mean reprojection" in m)
    m = re.search(r"points within 3 px ([0-9.]+) -> ([0-9.]+)(?: -> ([0-9.]+))? px; (\d+) points beyond it", line)
    assert m, line
    kept = [float(v) for v in m.groups()[:3] if v is not None]
    assert all(0 < v < 1.0 for v in kept) and int(m.group(4)) == summary["ba"]["points_over_max_error"]


def test_sift_contrast_threshold_reaches_the_detector_and_colmaps_finds_more_on_a_faint_face(tiny, tmp_path):
    """The option reaches the detector: on a view whose contrast is flattened (as overcast
    or distance does), COLMAP's threshold (its per-scale peak threshold times OpenCV's 3
    scales per octave) keeps more keypoints than OpenCV's own, the default."""
    import cv2
    import pycolmap
    from vat.reconstruct import DEFAULTS
    from vat.reconstruct.features import image_features
    colmap = pycolmap.SiftExtractionOptions()
    colmaps = colmap.peak_threshold * colmap.octave_resolution
    assert ReconstructConfig().sift_contrast_threshold == 0.04 and colmaps == pytest.approx(0.02)
    ws = tiny[0]
    survey = load_survey(ws)
    frame, cam = survey.frames[len(survey.frames) // 2], next(iter(survey.cameras))
    img = cv2.imread(str(survey.image_path(frame, cam))).astype(np.float32)
    faint = tmp_path / "faint.png"
    cv2.imwrite(str(faint), np.clip(128 + (img - 128) * 0.4, 0, 255).astype(np.uint8))
    h, w = img.shape[:2]
    box = {("c", 1): np.array([0.0, 0.0, w - 1.0, h - 1.0])}
    n = {t: len(image_features(faint, box, survey.cameras[cam].camera, {**DEFAULTS, "sift_contrast_threshold": t})[0])
         for t in (0.04, colmaps)}
    assert n[0.04] > 0
    assert n[colmaps] > 1.3 * n[0.04], n


def test_cross_track_pairs_pair_the_views_where_one_tracks_points_fall_in_the_others_box():
    """Track A's points projected into each view of track B: where most fall inside B's box,
    that view of B is paired with A's view looking most nearly the same way; a view of B
    whose box misses A's points, and a track with under ten points, pair nothing."""
    from types import SimpleNamespace
    from vat.geometry import FisheyeCamera, make_T, transform_points
    from vat.reconstruct.features import ImageData
    from vat.reconstruct.matching import _cross_track_pairs
    cam = FisheyeCamera(640, 480, 300.0, 300.0, 320.0, 240.0)
    survey = SimpleNamespace(cameras={"c1": SimpleNamespace(camera=cam), "c2": SimpleNamespace(camera=cam)})
    rng = np.random.default_rng(3)
    wall = np.c_[rng.uniform(-1, 1, 40), rng.uniform(-0.5, 0.5, 40), np.full(40, 6.0)]  # a face 6 m ahead
    images = []
    for li, (cam_name, x) in enumerate([("c1", 0.0), ("c1", 0.3), ("c2", 0.1), ("c2", 0.4), ("c2", 0.2)]):
        im = ImageData(li, li, cam_name, Path(f"{li}.png"))
        im.cfw = make_T(np.eye(3), [-x, 0.0, 0.0])  # camera at (x, 0, 0) looking along +z
        uv, _ = cam.project(transform_points(im.cfw, wall))
        lo, hi = uv.min(axis=0) - 5, uv.max(axis=0) + 5
        key = ("c1", 1) if cam_name == "c1" else ("c2", 7)
        im.boxes[key] = np.r_[lo, hi] if li != 4 else np.array([0.0, 0.0, 20.0, 20.0])  # view 4's box is elsewhere
        im.members[key] = np.arange(3)
        images.append(im)
    tracks = {("c1", 1): [0, 1], ("c2", 7): [2, 3, 4]}
    pts = [(X, np.array([[0, 0], [1, 1]])) for X in wall]  # every point seen by track A's views
    opts = {"cross_min_frac": 0.5, "cross_views": 1, "cross_max_angle_deg": 30.0}
    pairs = _cross_track_pairs(images, tracks, pts, survey, opts)
    # views 2 and 3 of B hold A's points; each pairs with A's view nearest in direction; view 4 does not
    assert pairs == [(0, 2, ("c1", 1), ("c2", 7)), (1, 3, ("c1", 1), ("c2", 7))]
    assert _cross_track_pairs(images, tracks, pts[:9], survey, opts) == []


def triangulation_toy():
    """Three pinhole views 1 m apart of a point 6 m away (seen twice in the middle view, the
    second time 3 px off) and one 18 m away: (images, feature tracks, cameras, rigid,
    centres)."""
    import pycolmap
    from vat.geometry import make_T
    from vat.reconstruct.features import ImageData
    cam = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[400.0, 400.0, 320.0, 240.0])
    near, far = np.array([0.2, -0.1, 6.0]), np.array([0.0, 0.5, 18.0])
    images, rigid, centres = [], [], []
    for li, x in enumerate((-1.0, 0.0, 1.0)):
        im = ImageData(li, li, "c1", Path(f"{li}.png"))
        im.cfw = make_T(np.eye(3), [-x, 0.0, 0.0])
        uv = [np.asarray(cam.img_from_cam(im.cfw[:3, :3] @ X + im.cfw[:3, 3])).reshape(2) - 0.5 for X in (near, far)]
        im.xy = np.array(uv + [uv[0] + [3.0, 0.0]])  # features: the near point, the far point, the near one 3 px off
        images.append(im)
        rigid.append(pycolmap.Rigid3d(im.cfw[:3, :]))
        centres.append([x, 0.0, 0.0])
    comps = [np.array([[0, 0], [1, 0], [1, 2], [2, 0]]), np.array([[0, 1], [1, 1], [2, 1]])]
    return images, comps, {"c1": cam}, rigid, np.array(centres)


def test_triangulation_keeps_one_observation_per_image_and_drops_far_points():
    """Each feature track: the point from pycolmap's RANSAC under the fixed poses, then in
    each image only the observation closest to the point's projection (a second feature
    3 px off is dropped), and a point farther than ``max_depth_m`` from every camera is
    left out."""
    from vat.reconstruct.triangulate import triangulate
    images, comps, cams, rigid, centres = triangulation_toy()
    near = np.array([0.2, -0.1, 6.0])
    opts = {"tri_max_error_px": 4.0, "max_depth_m": 15.0}
    pts = triangulate(images, comps, cams, rigid, centres, ReconstructConfig(), opts, log=lambda *a: None)
    assert len(pts) == 1
    X, obs = pts[0]
    assert np.allclose(X, near, atol=0.05) and obs.tolist() == [[0, 0], [1, 0], [2, 0]]
    opts["max_depth_m"] = 25.0
    assert len(triangulate(images, comps, cams, rigid, centres, ReconstructConfig(), opts, log=lambda *a: None)) == 2


def test_triangulation_runs_hold_a_budget_of_observations_or_one_longer_track():
    from vat.reconstruct.triangulate import _runs
    runs = _runs([3, 4, 2, 50, 1, 1, 6], 8)
    assert [list(r) for r in runs] == [[0, 1], [2], [3], [4, 5, 6]]
    assert _runs([], 8) == [] and [list(r) for r in _runs([9], 8)] == [[0]]


def test_triangulation_in_runs_of_any_length_gives_the_same_points(monkeypatch):
    import importlib
    T = importlib.import_module("vat.reconstruct.triangulate")  # the package exports the function by that name
    images, comps, cams, rigid, centres = triangulation_toy()
    comps = comps * 3  # six tracks
    opts = {"tri_max_error_px": 4.0, "max_depth_m": 25.0}
    whole = T.triangulate(images, comps, cams, rigid, centres, ReconstructConfig(), opts, log=lambda *a: None)
    monkeypatch.setattr(T, "OBSERVATIONS_PER_TASK", 1)  # a task per track
    one = T.triangulate(images, comps, cams, rigid, centres, ReconstructConfig(), opts, log=lambda *a: None)
    assert len(whole) == 6 and all((a[0] == b[0]).all() and (a[1] == b[1]).all() for a, b in zip(whole, one))


def test_feature_tracks_are_the_match_graphs_connected_components():
    """Matches a-b and b-c chain one feature over three images into one track; a pair
    matched alone is a track of two; each track lists (image, feature) by image."""
    from types import SimpleNamespace
    from vat.reconstruct.triangulate import build_feature_tracks
    images = [SimpleNamespace(xy=np.zeros((n, 2))) for n in (4, 3, 5)]
    matches = {(0, 1): np.array([[2, 0], [3, 2]]), (1, 2): np.array([[0, 4]]), (0, 2): np.array([[1, 1]])}
    tracks = sorted(t.tolist() for t in build_feature_tracks(images, matches))
    assert tracks == [[[0, 1], [2, 1]], [[0, 2], [1, 0], [2, 4]], [[0, 3], [1, 2]]]
    assert build_feature_tracks(images, {}) == []


def test_a_crop_scale_out_of_range_is_named_before_any_work(tmp_path):
    with pytest.raises(VatError, match="reconstruct.crop_scale"):
        reconstruct(tmp_path, crop_scale=0.0)
