"""The simulator against its own exact truth."""
import json

import cv2
import numpy as np
import pytest
import yaml

from vat.errors import VatError
from vat.geometry import invert_T, project_points, transform_points
from vat.simulate import build_world
from vat.simulate.render import render
from vat.simulate.route import plan_trajectory, spot_cam_rig
from vat.simulate.scene import load_scene, parse_scene
from vat.survey import load_survey

from conftest import SCENES


def edge_samples(corners, n=60):
    """Points along the 12 edges of a box given its 8 corners (box_corners order)."""
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    s = np.linspace(0, 1, n)[:, None]
    return np.concatenate([corners[a] * (1 - s) + corners[b] * s for a, b in edges])


def test_truth_files(tiny_workspace):
    truth = tiny_workspace / "truth"
    containers = json.loads((truth / "containers.json").read_text())["containers"]
    assert [c["id"] for c in containers] == ["B1", "R1"]
    coco = json.loads((truth / "boxes.json").read_text())
    assert coco["categories"][0]["name"] == "container"
    assert len(coco["images"]) == 30 and len(coco["annotations"]) > 20
    assert all(a["visibility"] >= 0.2 for a in coco["annotations"])
    mot = (truth / "mot" / "c1.txt").read_text().splitlines()
    assert all(len(line.split(",")) == 9 for line in mot)
    assert {int(line.split(",")[1]) for line in mot} <= {1, 2}


def test_projected_corners_land_on_truth_boxes(tiny_workspace):
    """Every container's true 3D box, projected through the exact rig and pose, bounds its
    2D truth box; where the container is fully visible the two agree to the pixel."""
    truth = tiny_workspace / "truth"
    containers = json.loads((truth / "containers.json").read_text())["containers"]
    coco = json.loads((truth / "boxes.json").read_text())
    survey = load_survey(tiny_workspace)
    from vat.survey import load_frames, load_rig
    rig = load_rig(truth / "rig.yaml")
    frames = {f.index: f for f in load_frames(truth / "frames.csv", rig, survey.root)}
    images = {im["id"]: im for im in coco["images"]}
    full_checked = 0
    for a in coco["annotations"]:
        im = images[a["image_id"]]
        cam = rig[im["camera"]]
        f = frames[im["frame"]]
        c = containers[a["track_id"] - 1]
        pts = edge_samples(np.array(c["corners"]))
        cfw = invert_T(f.T_vision_body @ cam.T_body_camera)
        # the fisheye model stays exact past 90 degrees, so parts beside the camera count too
        uv, valid = cam.camera.project(transform_points(cfw, pts))
        W, H = cam.camera.width, cam.camera.height
        inside = valid & (uv[:, 0] > -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] > -0.5) & (uv[:, 1] < H - 0.5)
        x, y, w, h = a["bbox"]
        # pixel-centre extent of the visible box
        vx0, vy0, vx1, vy1 = x, y, x + w - 1, y + h - 1
        lo = np.clip(uv[valid].min(axis=0), 0, [W - 1, H - 1])
        hi = np.clip(uv[valid].max(axis=0), 0, [W - 1, H - 1])
        assert vx0 >= lo[0] - 1.5 and vy0 >= lo[1] - 1.5 and vx1 <= hi[0] + 1.5 and vy1 <= hi[1] + 1.5
        if a["visibility"] > 0.999 and inside.all():
            corners_uv, _ = project_points(cam.camera, cfw, np.array(c["corners"]))
            assert np.all(corners_uv >= [vx0 - 1.5, vy0 - 1.5]) and np.all(corners_uv <= [vx1 + 1.5, vy1 + 1.5])
            assert np.allclose([vx0, vy0, vx1, vy1], [*uv.min(axis=0), *uv.max(axis=0)], atol=1.5)
            full_checked += 1
    assert full_checked >= 3


@pytest.fixture(scope="module")
def full_res():
    """The tiny yard rendered at full 1920x1080 resolution for a few views."""
    doc = yaml.safe_load((SCENES / "tiny.yaml").read_text())
    doc["image_scale"] = 1.0
    scene = parse_scene(doc, "tiny-full")
    world = build_world(scene)
    rig = spot_cam_rig(1.0)
    traj = plan_trajectory(scene.route, scene.speed, scene.yaw_rate)
    cache = {}

    def view(cam, t):
        if (cam, t) not in cache:
            rc = rig[cam]
            T_vision_camera = traj.pose(t) @ rc.T_body_camera
            img, owner, stats = render(world, rc.camera, rc.camera.pixel_rays(), T_vision_camera,
                                       np.random.default_rng(0))
            cache[(cam, t)] = (img, owner, rc.camera, T_vision_camera)
        return cache[(cam, t)]
    return scene, view


def _true_tag_corners(scene, tag_id):
    from vat.simulate import _tag_truth
    c = next(c for c in scene.containers if c.tag and c.tag.id == tag_id)
    return np.array(_tag_truth(c)["corners"])


@pytest.mark.parametrize("cam, tag_id, at_end", [("c1", 1, False), ("c3", 2, True)])
def test_rendered_tags_are_detected_at_their_true_corners(full_res, cam, tag_id, at_end):
    """Tags 3.8 m (B1) and 4.1 m (R1) away, about 30 px wide, as the thesis' tags were."""
    scene, view = full_res
    t = plan_trajectory(scene.route, scene.speed, scene.yaw_rate).duration if at_end else 0.0
    img, _, camera, T_vision_camera = view(cam, t)
    from vat.tags import detect_tags
    found = {t["id"]: t["corners"] for t in detect_tags(img, "tag36h11", backend="apriltag")}
    assert tag_id in found, f"tag {tag_id} not detected in {cam}"
    found = found[tag_id]
    uv, valid = project_points(camera, invert_T(T_vision_camera), _true_tag_corners(scene, tag_id))
    assert valid.all()
    err = np.linalg.norm(found - uv, axis=1)
    assert err.max() < 1.5, err


def test_sift_matches_container_walls_between_frames(full_res):
    """SIFT on a container wall matches between consecutive frames, and the matches agree
    with the exact geometry (triangulated points reproject within 2 px)."""
    scene, view = full_res
    dt = 1 / scene.fps
    img1, own1, camera, T1 = view("c1", 0.0)
    img2, own2, _, T2 = view("c1", dt)
    sift = cv2.SIFT_create()

    def feats(img, own):
        mask = (own == 0).astype(np.uint8) * 255  # container B1 only
        return sift.detectAndCompute(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), mask)
    k1, d1 = feats(img1, own1)
    k2, d2 = feats(img2, own2)
    assert len(k1) > 200 and len(k2) > 200
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m for m, n in pairs if m.distance < 0.8 * n.distance]
    assert len(good) > 100
    p1 = np.array([k1[m.queryIdx].pt for m in good])
    p2 = np.array([k2[m.trainIdx].pt for m in good])
    r1 = camera.unproject(p1) @ T1[:3, :3].T
    r2 = camera.unproject(p2) @ T2[:3, :3].T
    o1, o2 = T1[:3, 3], T2[:3, 3]
    # midpoint triangulation of each match
    w0 = o1 - o2
    a, b, c = (r1 * r1).sum(1), (r1 * r2).sum(1), (r2 * r2).sum(1)
    d, e = (r1 * w0).sum(1), (r2 * w0).sum(1)
    den = a * c - b * b
    s = (b * e - c * d) / den
    t = (a * e - b * d) / den
    X = 0.5 * ((o1 + s[:, None] * r1) + (o2 + t[:, None] * r2))
    e1 = np.linalg.norm(project_points(camera, invert_T(T1), X)[0] - p1, axis=1)
    e2 = np.linalg.norm(project_points(camera, invert_T(T2), X)[0] - p2, axis=1)
    consistent = (e1 < 2) & (e2 < 2)
    assert consistent.sum() > 80 and consistent.mean() > 0.7, (consistent.sum(), consistent.mean())


def test_scene_errors_are_clear(tmp_path):
    bad = {"route": [[0, 0], [1, 0]], "containers": [{"id": "A", "center": [1, 2], "code": "MSKU9070324"}]}
    with pytest.raises(VatError, match="check digit"):
        parse_scene(bad, "bad.yaml")
    bad["containers"][0]["code"] = "MSKU907032"  # 10 characters: the check digit is added
    assert parse_scene(bad, "ok.yaml").containers[0].code == "MSKU9070323"
    bad["containers"][0]["size"] = "30ft"
    with pytest.raises(VatError, match="'size'"):
        parse_scene(bad, "bad.yaml")
    bad["containers"][0]["size"] = "20ft"
    bad["containers"].append({"id": "B", "center": [3, 2.5], "size": "20ft"})
    with pytest.raises(VatError, match="containers A and B overlap"):
        parse_scene(bad, "bad.yaml")
    bad["containers"][1]["center"] = [1, -0.5]
    with pytest.raises(VatError, match="route's segment 1 runs through container B"):
        parse_scene(bad, "bad.yaml")
    with pytest.raises(VatError, match="scene file not found"):
        load_scene(tmp_path / "nope.yaml")


def test_bundled_scenes_parse():
    for name in ("thesis_sunny", "thesis_overcast", "yard_rows", "tiny"):
        s = load_scene(SCENES / f"{name}.yaml")
        assert s.containers
    sunny = load_scene(SCENES / "thesis_sunny.yaml")
    assert [c.id for c in sunny.containers] == ["B1", "R1", "G1", "B2", "Y1"]
    assert {c.id: c.tag.id for c in sunny.containers if c.tag} == {"B1": 1, "R1": 2, "B2": 8, "Y1": 10}
    over = load_scene(SCENES / "thesis_overcast.yaml")
    assert {c.id: c.tag.id for c in over.containers if c.tag} == {"B1": 1, "R1": 3, "B2": 4, "Y1": 18}
    rows = load_scene(SCENES / "yard_rows.yaml")
    assert len(rows.containers) >= 20 and {c.size_class for c in rows.containers} >= {"20ft", "40ft"}


# tiny.yaml's render as the simulator made it before the randomised-yard fields (issue #21):
# the new fields default to the old look, so every truth and survey file must stay
# byte-identical and every image within a quarter of a grey level of its mean.  The means
# depend on OpenCV's JPEG encoder and NumPy's generators too: after an upgrade of either,
# re-record them (and check the truth files did not change).
TINY_IMAGE_MEANS = [158.98, 157.8, 156.43, 153.35, 151.84, 149.68, 149.92, 148.57, 147.93, 146.86, 147.09, 146.68,
                    138.18, 138.86, 139.28, 140.53, 142.06, 143.72, 136.14, 134.78, 133.73, 133.78, 133.1, 133.97,
                    149.73, 148.38, 146.98, 145.53, 144.4, 144.05]
"""Each image's mean decoded value, in name order.  The images' bytes are not compared: the
same code renders them a few values apart on other processors (SIMD paths of the
rasteriser and JPEG encoder), where the truth files stay byte-identical."""
TINY_FILES_SHA256 = {  # first 16 hex digits of each file's SHA-256
    "survey/frames.csv": "62e15031eb8a6744", "survey/rig.yaml": "6fa2e5a737a82cf8",
    "truth/boxes.json": "a3b448c4ca78dd11", "truth/changes.json": "3255caf18b28ca59",
    "truth/containers.json": "3a27db8226220432", "truth/frames.csv": "62e15031eb8a6744",
    "truth/mot/c0.txt": "d5ce7078a7bb8599", "truth/mot/c1.txt": "3056dcb9941a3512",
    "truth/mot/c2.txt": "d5e636f3195c8e40", "truth/mot/c3.txt": "849d5b8b2580c934",
    "truth/mot/c4.txt": "ee53108b3d2e138f", "truth/rig.yaml": "6fa2e5a737a82cf8",
    "truth/scene.yaml": "26e68768630f6e47", "truth/tags.json": "87ed27d2eeb97dda",
}


def test_tiny_renders_as_before(tiny_workspace):
    import hashlib
    files = sorted(p.relative_to(tiny_workspace) for p in tiny_workspace.rglob("*") if p.is_file())
    images = [p for p in files if p.parts[:2] == ("survey", "images")]
    others = {str(p): hashlib.sha256((tiny_workspace / p).read_bytes()).hexdigest()[:16] for p in files
              if p not in images}
    assert others == TINY_FILES_SHA256
    import cv2
    means = [float(cv2.imread(str(tiny_workspace / p)).mean()) for p in images]
    assert len(images) == 30 and np.allclose(means, TINY_IMAGE_MEANS, atol=0.25), means


def test_bundled_scenes_keep_the_default_look():
    """No bundled scene uses the randomised-yard fields: defaults everywhere."""
    from vat.simulate.scene import Markings
    for p in sorted(SCENES.glob("*.yaml")):
        s = load_scene(p)
        assert s.intrinsics == {}
        for c in s.containers:
            assert (c.z0, c.walls, c.dirt, c.markings, c.on) == (0.0, "corrugated", 1.0, Markings(), None), (p, c.id)
