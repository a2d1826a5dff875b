"""Reconstruction on the tiny simulated survey (ground-truth tracks) and on a Strecha set."""
import json
import os
from pathlib import Path

import numpy as np
import pytest

from vat.config import ReconstructConfig
from vat.errors import VatError
from vat.reconstruct import distance_to_box_surface, read_cloud_ply, reconstruct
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
