"""Container models on synthetic clouds with exact truth: points on the walls a robot
walking along a route would see, with noise and outliers, and the track boxes it would draw."""
import numpy as np
import pytest

from vat.config import ModelConfig
from vat.geometry import box_corners, heading_error_deg, invert_T, make_T
from vat.iso6346 import SIZE_CLASSES
from vat.model import (Observation, Sphere, TrackCloud, build_models, estimate_yaw, fit_cuboid, fit_sphere_ransac,
                       merge_spheres, sphere_overlap)
from vat.model.cuboid import _projected_box
from vat.simulate.route import spot_cam_rig

RIG = spot_cam_rig(1.0)


def visible_points(rng, centre, yaw, size, cam_centres, n=300, noise=0.02, outliers=0.05):
    L, W, H = size
    c, s = np.cos(yaw), np.sin(yaw)
    pts = []
    for (nx, ny), off, width in (((1, 0), L / 2, W), ((-1, 0), L / 2, W), ((0, 1), W / 2, L), ((0, -1), W / 2, L)):
        nw = np.array([c * nx - s * ny, s * nx + c * ny])
        fc = np.asarray(centre, float) + nw * off
        if not any(np.dot(cc[:2] - fc, nw) > 0.5 for cc in cam_centres):
            continue
        t = np.array([-nw[1], nw[0]])
        a = rng.uniform(-width / 2, width / 2, n)
        z = rng.uniform(0.2, H - 0.1, n)
        pts.append(np.c_[fc[0] + t[0] * a, fc[1] + t[1] * a, z])
    P = np.concatenate(pts)
    P += rng.normal(0, noise, P.shape)
    out = rng.uniform(-2, 2, (int(len(P) * outliers), 3)) + [centre[0], centre[1], 1.3]
    return np.concatenate([P, out])


def track(rng, name, centre, yaw, size_class, cam, xs=np.arange(-4, 16, 0.6), ids=None, **kw):
    size = SIZE_CLASSES[size_class]
    corners = box_corners([centre[0], centre[1], 0], size, yaw)
    obs = []
    for x in xs:
        rc = RIG[cam]
        cfw = invert_T(make_T(np.eye(3), [x, 0, 0.52]) @ rc.T_body_camera)
        ob = Observation(rc.camera, cfw, None, invert_T(cfw)[:3, 3])
        pb = _projected_box(ob, corners)
        if pb is None or (pb[0] <= 0 and pb[2] >= rc.camera.width):
            continue
        ob.box = pb
        obs.append(ob)
    P = visible_points(rng, centre, yaw, size, [o.centre for o in obs], **kw)
    pid = ids if ids is not None else rng.integers(10 ** 6, 10 ** 7, len(P))
    return TrackCloud(name, P, pid[:len(P)] if len(pid) >= len(P) else np.r_[pid, rng.integers(10 ** 7, 10 ** 8, len(P) - len(pid))], obs)


@pytest.mark.parametrize("centre, yaw_deg, size_class, cam", [
    ((5.0, 5.8), 0.0, "20ft", "c1"), ((9.5, -7.2), 3.0, "40ft", "c3"),
    ((14.5, 6.6), 90.0, "20ft", "c1"), ((20.0, -7.0), -10.0, "40ft_hc", "c3")])
def test_cuboid_fit_recovers_the_container(centre, yaw_deg, size_class, cam):
    rng = np.random.default_rng(1)
    t = track(rng, "c1:1", centre, np.radians(yaw_deg), size_class, cam)
    fit = fit_cuboid(t.xyz, t.observations, ground_z=0.0)
    assert fit.size_class == size_class
    assert np.linalg.norm(fit.centre[:2] - centre) < 0.10
    assert heading_error_deg(fit.yaw, np.radians(yaw_deg)) < 1.0
    assert fit.residual_m < 0.05


def test_size_type_hint_fixes_the_length_of_a_door_end_seen_head_on():
    """A 40 ft container seen only from its door end: the points and boxes show no length,
    so alone it fits as a 20 ft box; with the size-type code's class it is 40 ft, its door
    end where it was seen and its centre 6 m behind it."""
    rng = np.random.default_rng(6)
    L, W, H = SIZE_CLASSES["40ft"]
    centre = (8.0, 4.0 + L / 2)
    t = track(rng, "c1:1", centre, np.pi / 2, "40ft", "c1", xs=np.arange(2, 14, 0.6))
    door = box_corners([centre[0], 4.0, 0], (0.01, W, H), np.pi / 2)
    for ob in t.observations:
        ob.box = _projected_box(ob, door)
    obs = [ob for ob in t.observations if ob.box is not None]
    xyz = np.c_[rng.uniform(centre[0] - W / 2, centre[0] + W / 2, 300), np.full(300, 4.0),
                rng.uniform(0.2, H - 0.1, 300)] + rng.normal(0, 0.02, (300, 3))
    assert fit_cuboid(xyz, obs, 0.0).size_class != "40ft"  # what the geometry alone says
    fit = fit_cuboid(xyz, obs, 0.0, size_class="40ft")
    assert fit.size_class == "40ft" and np.linalg.norm(fit.centre[:2] - centre) < 0.15
    assert heading_error_deg(fit.yaw, np.pi / 2) < 2.0


def test_points_on_part_of_a_face_leave_the_position_to_the_track_boxes():
    """Sparse far points on 1.6 m of a long face, near one end fit a box anywhere along that
    face; the track boxes, which show the whole container, put it where it stands."""
    rng = np.random.default_rng(8)
    L, W, H = SIZE_CLASSES["20ft"]
    centre = (9.0, -6.0)
    t = track(rng, "c3:1", centre, 0.0, "20ft", "c3")
    face_y = centre[1] + W / 2
    xyz = np.c_[rng.uniform(centre[0] - L / 2 + 0.8, centre[0] - L / 2 + 2.4, 40), np.full(40, face_y),
                rng.uniform(1.8, H - 0.1, 40)] + rng.normal(0, 0.02, (40, 3))
    fit = fit_cuboid(xyz, t.observations, 0.0, size_class="20ft")
    assert np.linalg.norm(fit.centre[:2] - centre) < 0.15
    assert heading_error_deg(fit.yaw, 0.0) < 2.0


def test_estimate_yaw_modulo_90():
    rng = np.random.default_rng(2)
    for deg in (0.0, 17.0, 44.0, 71.5):
        a = np.radians(deg)
        u = np.r_[rng.uniform(-3, 3, 200), np.full(100, 3.0)]
        v = np.r_[np.full(200, -1.2), rng.uniform(-1.2, 1.2, 100)]
        xy = np.c_[np.cos(a) * u - np.sin(a) * v, np.sin(a) * u + np.cos(a) * v] + rng.normal(0, 0.01, (300, 2))
        assert heading_error_deg(estimate_yaw(xy), a, 90.0) < 0.5


def test_tight_row_is_not_merged_and_one_container_seen_twice_is():
    rng = np.random.default_rng(3)
    W = SIZE_CLASSES["20ft"][1]
    # three 20 ft containers side by side, 0.25 m apart, door ends towards the route
    tracks = [track(rng, f"c1:{k}", (2.0 + k * (W + 0.25), 7.03), np.pi / 2, "20ft", "c1", xs=np.arange(-6, 10, 0.6))
              for k in range(3)]
    # the middle one also seen by a second camera's track, sharing 3D points with the first
    shared = tracks[1].point_ids[:150]
    tracks.append(track(rng, "c0:9", (2.0 + 1 * (W + 0.25), 7.03), np.pi / 2, "20ft", "c0", ids=shared,
                        xs=np.arange(0, 14, 0.6)))
    models = build_models(tracks, 0.0, ModelConfig(), log=lambda *a: None)
    assert len(models) == 3
    centres = sorted(m["center"][0] for m in models)
    assert np.allclose(centres, [2.0 + k * (W + 0.25) for k in range(3)], atol=0.15)
    merged = next(m for m in models if len(m["tracks"]) == 2)
    assert merged["tracks"] == ["c0:9", "c1:1"] and merged["cameras"] == ["c0", "c1"]


def test_neighbour_strips_from_enlarged_boxes_do_not_merge_a_tight_row():
    """Features come from slightly enlarged boxes, so each track's cloud also holds a strip
    of its neighbours' door ends 0.25 m away: one long wall of door ends.  Points outside
    the track's own boxes are dropped, and each door end stays one container."""
    from vat.model import inside_track_boxes
    rng = np.random.default_rng(4)
    L, W, H = SIZE_CLASSES["20ft"]
    xs = [2.0 + k * (W + 0.25) for k in range(4)]
    tracks = [track(rng, f"c1:{k}", (x, 7.03), np.pi / 2, "20ft", "c1", xs=np.arange(-6, 12, 0.6))
              for k, x in enumerate(xs)]
    door_y = 7.03 - L / 2
    for k, t in enumerate(tracks):
        # in a tight row only the door end is visible: the track boxes are its image
        door = box_corners([xs[k], door_y, 0], (0.01, W, H), np.pi / 2)
        for ob in t.observations:
            ob.box = _projected_box(ob, door)
        t.observations = [ob for ob in t.observations if ob.box is not None]
        t.xyz = np.c_[rng.uniform(xs[k] - W / 2, xs[k] + W / 2, 300), np.full(300, door_y),
                      rng.uniform(0.2, H - 0.1, 300)] + rng.normal(0, 0.02, (300, 3))
        t.point_ids = rng.integers(10 ** 6, 10 ** 7, 300)
        strips = []
        for nb in (k - 1, k + 1):
            if 0 <= nb < len(xs):
                edge = xs[nb] + (W / 2 - 0.7 if nb < k else -W / 2)
                strips.append(np.c_[rng.uniform(edge, edge + 0.7, 120), np.full(120, door_y), rng.uniform(0.2, H - 0.1, 120)])
        strip = np.concatenate(strips)
        keep = inside_track_boxes(strip, t.observations)
        assert keep.mean() < 0.1  # the neighbours' points lie outside this track's boxes
        assert inside_track_boxes(t.xyz, t.observations).mean() > 0.9
        t.xyz = np.concatenate([t.xyz, strip])
        t.point_ids = np.r_[t.point_ids, rng.integers(10 ** 8, 10 ** 9, len(strip))]
    models = build_models(tracks, 0.0, ModelConfig(), log=lambda *a: None)
    print([(m["center"], m["size_class"], m["heading_deg"], m["tracks"]) for m in models])
    assert len(models) == 4
    for m, x in zip(sorted(models, key=lambda m: m["center"][0]), xs):
        assert abs(m["center"][0] - x) < 0.15 and m["size_class"] == "20ft"
        assert heading_error_deg(np.radians(m["heading_deg"]), np.pi / 2) < 2.0


def test_different_identities_are_never_merged():
    rng = np.random.default_rng(4)
    a = track(rng, "c1:1", (5.0, 5.8), 0.0, "20ft", "c1")
    b = track(rng, "c2:2", (5.0, 5.8), 0.0, "20ft", "c1", ids=a.point_ids)
    a.tag_id, b.tag_id = 1, 2
    assert len(build_models([a, b], 0.0, ModelConfig(), log=lambda *a: None)) == 2
    b.tag_id = 1
    models = build_models([a, b], 0.0, ModelConfig(), log=lambda *a: None)
    assert len(models) == 1 and models[0]["tag_id"] == 1


def test_sphere_ransac_and_overlap():
    rng = np.random.default_rng(5)
    d = rng.normal(size=(300, 3))
    P = d / np.linalg.norm(d, axis=1, keepdims=True) * 1.4 + [3, 4, 1.3] + rng.normal(0, 0.02, (300, 3))
    s = fit_sphere_ransac(np.r_[P, rng.uniform(-5, 5, (30, 3))])
    assert s is not None and abs(s.radius - 1.4) < 0.05 and np.linalg.norm(s.centre - [3, 4, 1.3]) < 0.05
    assert fit_sphere_ransac(P * 3) is None  # radius 4.2 is outside the thesis' 1.0 .. 1.8 m
    a, b = Sphere(np.zeros(3), 1.5, 50), Sphere(np.array([1.0, 0, 0]), 1.5, 50)
    assert sphere_overlap(a, a) == pytest.approx(1.0)
    assert sphere_overlap(a, Sphere(np.array([3.1, 0, 0]), 1.5, 50)) == 0.0
    # lens of two equal spheres at distance d: pi (4r + d)(2r - d)^2 / 12
    assert sphere_overlap(a, b) == pytest.approx(np.pi * (6 + 1) * 2 ** 2 / 12 / (4 / 3 * np.pi * 1.5 ** 3))
    models = merge_spheres([P, P + [0.3, 0, 0], P + [10, 0, 0]], ModelConfig())
    assert sorted(len(idx) for _, idx in models) == [1, 2]


def test_sphere_mode_in_build_models():
    rng = np.random.default_rng(6)
    tracks = [track(rng, "c1:1", (5.0, 5.8), 0.0, "20ft", "c1")]
    d = rng.normal(size=(200, 3))
    tracks[0].xyz = d / np.linalg.norm(d, axis=1, keepdims=True) * 1.3 + [5, 5.8, 1.5]
    models = build_models(tracks, 0.0, ModelConfig(kind="sphere"), log=lambda *a: None)
    assert len(models) == 1 and models[0]["radius"] == pytest.approx(1.3, abs=0.05)


def test_own_points_bar_is_strict_unless_it_leaves_too_few(monkeypatch):
    """A track keeps the points inside its boxes in four of five frames (a tight row's
    neighbour strip is inside in about half); a sparse far track falls back to half."""
    import vat.model.points as M
    rng = np.random.default_rng(3)
    dense = rng.uniform([0, 0, 0.5], [2.4, 0.05, 2.5], (200, 3))  # one door end, 200 points
    strip = rng.uniform([2.6, 0, 0.5], [3.0, 0.05, 2.5], (40, 3))  # the neighbour's edge
    share = np.r_[np.full(200, 0.95), np.full(40, 0.6)]
    monkeypatch.setattr(M, "_inside_box_masks", lambda xyz, obs, shares: [share[:len(xyz)] >= s for s in shares])
    t = TrackCloud("c1:1", np.concatenate([dense, strip]), np.arange(240), [])
    own, _, _ = M._own_points(t, 0.0, 20)
    assert len(own) <= 200 and (own[:, 0] < 2.5).all()  # the strip is gone
    t_sparse = TrackCloud("c1:2", np.concatenate([dense[:15], strip[:10]]), np.arange(25), [])
    share = np.r_[np.full(15, 0.95), np.full(10, 0.6)]
    assert len(M._own_points(t_sparse, 0.0, 20)[0]) > 15  # too few at the strict bar: half it is


def test_a_model_nothing_places_or_names_is_dropped(monkeypatch):
    """A model whose cost stays flat over more than half a container's width, with no tag
    and no firm code, beside a placed container it may be part of, is clutter (a pallet
    stack beside a container): it is dropped; the same model with a tag is kept, since
    that container exists wherever it stands; so is one whose class is undecided where
    another class as good is placed, and one that reaches no placed model (a container
    of its own whose ends nothing showed)."""
    import vat.model.merge as G  # which refits an unplaced model in every class
    import vat.model.stage as M  # build_models calls fit_cuboid from there
    from vat.model import Cuboid
    rng = np.random.default_rng(4)

    def cuboid(cls, unc, y=5.0):
        return Cuboid(np.array([5.0, y, 1.3]), 0.0, cls, SIZE_CLASSES[cls], 0.0, 1.0, 0.02, unc, 60)
    # beside it, 0.56 m from its footprint: a placed container (within the 2 m it may move)
    placed = cuboid("20ft", 0.1, y=8.0)
    # (the fit, every class's refit with its cost, the tag, the neighbour there, models kept)
    for fit, classes, tag, beside, kept in (
            (cuboid("20ft", 2.0), {"20ft": (cuboid("20ft", 2.0), 1.0)}, None, True, 0),
            (cuboid("20ft", 2.0), {"20ft": (cuboid("20ft", 2.0), 1.0)}, None, False, 1),
            (cuboid("20ft", 2.0), {"20ft": (cuboid("20ft", 2.0), 1.0)}, 7, True, 1),
            (cuboid("20ft", 0.2), {"20ft": (cuboid("20ft", 0.2), 1.0)}, None, True, 1),
            # a 40 ft box slides along the one face seen; a 20 ft box as good stands still
            (cuboid("40ft", 3.0), {"40ft": (cuboid("40ft", 3.0), 1.0),
                                   "20ft": (cuboid("20ft", 0.2), 1.03)}, None, True, 1),
            # ... but not when it explains the evidence worse
            (cuboid("40ft", 3.0), {"40ft": (cuboid("40ft", 3.0), 1.0),
                                   "20ft": (cuboid("20ft", 0.2), 1.2)}, None, True, 0)):
        refit = Cuboid(**{**fit.__dict__, "alternatives": {k: f for k, (f, _) in classes.items()},
                          "class_costs": {k: c for k, (_, c) in classes.items()}})

        def fake(xyz, *a, fit=fit, refit=refit, **k):
            if xyz[:, 1].mean() > 6.5:
                return placed
            return refit if k.get("per_class") else fit
        monkeypatch.setattr(M, "fit_cuboid", fake)
        monkeypatch.setattr(G, "fit_cuboid", fake)
        t = TrackCloud("c1:1", rng.uniform([2, 3.8, 0.5], [8, 3.85, 2.5], (400, 3)), np.arange(400), [], tag_id=tag)
        n = TrackCloud("c2:1", rng.uniform([2, 6.78, 0.5], [8, 6.83, 2.5], (400, 3)), np.arange(400, 800), [])
        models = build_models([t, n] if beside else [t], 0.0, ModelConfig())
        assert len(models) == kept + beside


def _door_end_only(rng, x0, door_y=4.0, strip=0.45):
    """A 20 ft container in a tight row seen only by its door end: the track boxes are the
    door end's image (its sides are hidden by the neighbours), its points lie on that one
    wall plus a strip of the neighbour's door end in the same plane."""
    L, W, H = SIZE_CLASSES["20ft"]
    t = track(rng, "c1:2", (x0, door_y + L / 2), np.pi / 2, "20ft", "c1", xs=np.arange(0, 18, 0.6))
    # the detector's box takes the strip in too
    door = box_corners([x0 + strip / 2, door_y, 0], (0.01, W + strip, H), np.pi / 2)
    for ob in t.observations:
        ob.box = _projected_box(ob, door)
    t.observations = [ob for ob in t.observations if ob.box is not None]
    t.xyz = np.c_[rng.uniform(x0 - W / 2, x0 + W / 2 + strip, 300), np.full(300, door_y),
                  rng.uniform(1.7, H - 0.05, 300)] + rng.normal(0, 0.02, (300, 3))
    t.point_ids = np.arange(len(t.xyz))
    return t


def test_a_door_end_kept_out_of_its_neighbours_stands_between_them():
    """One wall fits a long side as well as a door end.  In the oblique frames the
    neighbours hide the sides, so the whole box's image grows past the track boxes; the
    door end's own image still explains them, a long side's (twice as wide) does not: the
    fit stands as the door end, with the neighbours' footprints to avoid or without."""
    from vat.geometry import footprint
    rng = np.random.default_rng(1)
    L, W, H = SIZE_CLASSES["20ft"]
    L40 = SIZE_CLASSES["40ft"][0]
    t = _door_end_only(rng, 6.6)
    free = fit_cuboid(t.xyz, t.observations, 0.0, size_class="20ft")
    assert heading_error_deg(free.yaw, np.pi / 2) < 2.0
    assert np.linalg.norm(free.centre[:2] - (6.6, 4.0 + L / 2)) < 0.35
    neighbours = [footprint((6.6 + d * (W + 0.25), 4.0 + L40 / 2), L40, W, np.pi / 2) for d in (-1, 1)]
    fit = fit_cuboid(t.xyz, t.observations, 0.0, size_class="20ft", avoid=neighbours)
    assert heading_error_deg(fit.yaw, np.pi / 2) < 2.0
    assert np.linalg.norm(fit.centre[:2] - (6.6, 4.0 + L / 2)) < 0.35


def test_models_standing_inside_each_other_are_separated():
    """The door end between two 40 ft neighbours (different tags: never merged) first fits
    lying across both; build_models refits it clear of them."""
    rng = np.random.default_rng(2)
    L, W, H = SIZE_CLASSES["20ft"]
    L40 = SIZE_CLASSES["40ft"][0]
    mid = _door_end_only(rng, 6.6)
    mid.tag_id, mid.size_type, mid.size_type_votes = 2, "22G1", {"22G1": 2}
    sides = []
    for k, d in ((1, -1), (3, 1)):
        s = track(rng, f"c1:{k}", (6.6 + d * (W + 0.25), 4.0 + L40 / 2), np.pi / 2, "40ft", "c1",
                  xs=np.arange(0, 18, 0.6))
        s.tag_id, s.size_type, s.size_type_votes = k, "42G1", {"42G1": 2}
        sides.append(s)
    models = build_models([sides[0], mid, sides[1]], 0.0, ModelConfig(), log=lambda *a: None)
    assert sorted(m["tag_id"] for m in models) == [1, 2, 3]
    m = next(m for m in models if m["tag_id"] == 2)
    assert m["size_class"] == "20ft" and heading_error_deg(np.radians(m["heading_deg"]), np.pi / 2) < 2.0
    assert np.linalg.norm(np.array(m["center"][:2]) - (6.6, 4.0 + L / 2)) < 0.35


def _box_track(name, boxes):
    """A track with only 2D boxes: {frame: (x1, y1, x2, y2)}."""
    obs = [Observation(RIG["c1"].camera, np.eye(4), np.array(b, float), np.zeros(3)) for b in boxes.values()]
    return TrackCloud(name, np.zeros((0, 3)), np.zeros(0, int), obs, frames=list(boxes))


def test_tracks_seen_side_by_side_in_one_camera_are_apart():
    from vat.model import seen_apart
    left = _box_track("c1:1", {f: (100 + 10 * f, 200, 400 + 10 * f, 500) for f in range(5)})
    right = _box_track("c1:2", {f: (405 + 10 * f, 200, 700 + 10 * f, 500) for f in range(2, 8)})  # touching
    part = _box_track("c1:3", {f: (150 + 10 * f, 250, 300 + 10 * f, 450) for f in range(5)})  # inside left
    once = _box_track("c1:4", {4: (800, 200, 900, 500)})  # one frame together: no evidence
    other_cam = _box_track("c2:5", {f: (405 + 10 * f, 200, 700 + 10 * f, 500) for f in range(5)})
    assert seen_apart([left, right, part, once, other_cam]) == {(0, 1), (1, 2)}


def test_a_chain_of_overlapping_fits_does_not_join_tracks_seen_apart():
    """Rows standing end to end: a box that spans two neighbours overlaps both fits, and
    grouping is transitive; the two neighbours' own tracks were seen apart."""
    from vat.model import Cuboid, group_tracks
    size20, size40 = SIZE_CLASSES["20ft"], SIZE_CLASSES["40ft"]
    fits = [Cuboid(np.array([3.0, 0, 1.3]), 0.0, "20ft", size20, 0.0, 0.5, 0.01, 0.1, 500),
            Cuboid(np.array([6.2, 0, 1.3]), 0.0, "40ft", size40, 0.0, 0.9, 0.01, 1.0, 300),  # spans both
            Cuboid(np.array([9.4, 0, 1.3]), 0.0, "20ft", size20, 0.0, 0.5, 0.01, 0.1, 500)]
    tracks = [TrackCloud(f"c1:{k}", np.zeros((0, 3)), np.zeros(0, int), []) for k in range(3)]
    assert sorted(map(sorted, group_tracks(tracks, fits))) == [[0, 1, 2]]
    groups = group_tracks(tracks, fits, apart={(0, 2)})
    assert len(groups) == 2 and not any(0 in g and 2 in g for g in groups)


def test_a_fit_to_a_few_points_on_a_corner_is_open_in_its_orientation():
    """Points on part of an end and part of a side fit a box lying either way; points
    along a whole side and an end fit one way only."""
    rng = np.random.default_rng(4)
    L, W, H = SIZE_CLASSES["20ft"]

    def wall(x0, y0, x1, y1, n):
        a = rng.uniform(0, 1, n)
        return np.c_[x0 + (x1 - x0) * a, y0 + (y1 - y0) * a, rng.uniform(0.3, H - 0.2, n)] + rng.normal(0, 0.02, (n, 3))
    corner = np.r_[wall(L / 2, -W / 2, L / 2, -W / 2 + 1.0, 14), wall(L / 2 - 0.9, -W / 2, L / 2, -W / 2, 12)]
    whole = np.r_[wall(-L / 2, -W / 2, L / 2, -W / 2, 200), wall(L / 2, -W / 2, L / 2, W / 2, 80)]
    open_fit = fit_cuboid(corner, [], 0.0, size_class="20ft", turned=True)
    sure_fit = fit_cuboid(whole, [], 0.0, size_class="20ft", turned=True)
    assert open_fit.turned_cost is not None and open_fit.orientation_open
    assert sure_fit.turned_cost > 2 * sure_fit.cost and not sure_fit.orientation_open
    assert fit_cuboid(corner, [], 0.0, size_class="20ft").turned_cost is None  # only when asked


def test_a_track_fit_open_in_its_orientation_joins_the_sure_fit_its_points_lie_on():
    """A few points on a container's corner fitted as a box lying across it: the track
    joins the container whose sure fit holds its points, not the container its own
    footprint reaches, and a sparse track on that doubtful footprint alone is not joined."""
    from vat.model import Cuboid, group_tracks
    size = SIZE_CLASSES["20ft"]
    sure = Cuboid(np.array([0.0, 0, 1.3]), 0.0, "20ft", size, 0.0, 0.5, 0.01, 0.1, 500, turned_cost=3.0)
    lying = Cuboid(np.array([4.2, 2.5, 1.3]), np.pi / 2, "20ft", size, 0.0, 0.9, 0.01, 0.1, 25, turned_cost=0.91)
    rng = np.random.default_rng(2)
    on_corner = np.c_[rng.uniform(2.5, 3.0, 25), rng.uniform(-1.2, 1.2, 25), rng.uniform(0.3, 2.4, 25)]
    beside = np.c_[rng.uniform(4.5, 5.2, 12), rng.uniform(3.0, 5.0, 12), rng.uniform(0.3, 2.4, 12)]
    tracks = [TrackCloud(f"c1:{k}", np.zeros((0, 3)), np.zeros(0, int), []) for k in range(3)]
    clouds = [rng.uniform(-3, 3, (100, 3)) * [1, 0.4, 0.4] + [0, 0, 1.3], on_corner, beside]
    assert sorted(map(sorted, group_tracks(tracks, [sure, lying, None], clouds))) == [[0, 1], [2]]
    lying.turned_cost = 1.5  # sure of its axes: a container of its own, and the sparse track's
    assert sorted(map(sorted, group_tracks(tracks, [sure, lying, None], clouds))) == [[0], [1, 2]]


def test_firm_identities_and_the_size_class_most_frames_read():
    from vat.model.merge import _size_hint
    t = TrackCloud("c1:1", np.zeros((0, 3)), np.zeros(0, int), [], tag_id=24, tag_votes={24: 1})
    assert t.firm_tag is None  # one frame's tag can be a neighbour's, caught by a spanning box
    t.tag_votes = {24: 3}
    assert t.firm_tag == 24
    assert TrackCloud("c1:2", np.zeros((0, 3)), np.zeros(0, int), [], tag_id=5).firm_tag == 5  # no counts given

    def reads(st, n):
        return TrackCloud("c1:3", np.zeros((0, 3)), np.zeros(0, int), [], size_type=st, size_type_votes={st: n})
    assert _size_hint([reads("42G1", 1)]) is None and _size_hint([reads("42G1", 2)]) == "40ft"
    # two cameras that read it once each: two frames, as one camera's two
    assert _size_hint([reads("45G0", 1), reads("45G0", 1)]) == "40ft_hc"
    assert _size_hint([reads("45G1", 2), reads("45G1", 2), reads("42G1", 2)]) == "40ft_hc"  # the majority
    assert _size_hint([reads("45G1", 2), reads("42G1", 2)]) is None  # a tie fixes nothing
    assert _size_hint([reads("22G1", 1), reads("42G1", 2)]) == "40ft"  # two frames of three
    assert _size_hint([reads("22G1", 1), reads("42G1", 1)]) is None


def test_a_model_lower_than_any_container_is_dropped(monkeypatch):
    """Points that stay below 60 % of a container's height are a car or a pallet stack,
    whatever tag a box around them caught."""
    import vat.model.stage as M  # build_models calls fit_cuboid from there
    from vat.model import Cuboid
    rng = np.random.default_rng(5)
    size = SIZE_CLASSES["20ft"]
    fit = Cuboid(np.array([5.0, 5.0, 1.3]), 0.0, "20ft", size, 0.0, 1.0, 0.02, 0.2, 60)
    monkeypatch.setattr(M, "fit_cuboid", lambda *a, **k: fit)
    for top, kept in ((1.2, 0), (2.5, 1)):
        t = TrackCloud("c1:1", rng.uniform([2, 3.8, 0.3], [8, 3.85, top], (400, 3)), np.arange(400), [], tag_id=7)
        assert len(build_models([t], 0.0, ModelConfig(), log=lambda *a: None)) == kept


def test_box_views_cost_is_the_mean_one_minus_iou_over_the_views():
    """The vectorised 2D term equals the per-view projection (``_projected_box``)."""
    from vat.model.cuboid import _BoxViews
    rng = np.random.default_rng(9)
    t = track(rng, "c1:1", (9.0, -6.0), 0.2, "40ft", "c3")
    t2 = track(rng, "c2:2", (9.0, -6.0), 0.2, "40ft", "c2", xs=np.arange(-8, 2, 0.6))
    obs = t.observations + t2.observations
    for ob in obs:
        ob.box = ob.box + rng.normal(0, 15, 4)
    corners = box_corners([9.3, -6.2, 0.0], SIZE_CLASSES["40ft"], 0.25)

    def iou(a, b):
        ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
        iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
        return ix * iy / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - ix * iy)
    expect = np.mean([1.0 if (pb := _projected_box(ob, corners)) is None else 1.0 - iou(pb, ob.box) for ob in obs])
    assert _BoxViews(obs).cost(corners) == pytest.approx(expect, abs=1e-9)
    assert _BoxViews([]).cost(corners) == 0.0


def test_box_views_cost_many_candidates_at_once_as_each_alone():
    """``_BoxViews.costs`` over a batch (mixed faces, occluders, more candidates than a block
    holds) gives each candidate the number ``cost`` gives it alone, bit for bit."""
    import vat.model.cuboid as C
    rng = np.random.default_rng(11)
    t = track(rng, "c1:1", (9.0, -6.0), 0.2, "40ft", "c3")
    views = C._BoxViews(t.observations)
    centres = np.array([9.0, -6.0]) + rng.normal(0, 1.5, (23, 2))
    corners = np.array([box_corners([x, y, 0.0], SIZE_CLASSES["40ft"], 0.2) for x, y in centres])
    faces = [(None, (1, 2), (3, 0))[i % 3] for i in range(len(corners))]
    occ = [C.Occluder((9.0, -3.2), 0.2, SIZE_CLASSES["20ft"], 0.0), C.Occluder((3.0, -6.5), 0.2, SIZE_CLASSES["20ft"], 0.0)]
    for occluders in (None, occ):
        alone = [views.cost(c, occluders, f) for c, f in zip(corners, faces)]
        assert len(set(alone)) > 10  # the candidates differ
        assert views.costs(corners, occluders, faces).tolist() == alone
    old = C.COST_BLOCK
    try:
        C.COST_BLOCK = 1  # one candidate a block
        assert views.costs(corners, occ, faces).tolist() == [views.cost(c, occ, f) for c, f in zip(corners, faces)]
    finally:
        C.COST_BLOCK = old


def test_point_distances_and_end_faces_for_many_centres_at_once():
    from vat.model.cuboid import _seen_through, _surface_distance, _to_seen_wall, end_face, end_faces
    rng = np.random.default_rng(12)
    # a wall of points across x = 3: an end wall of boxes centred near x = 0, a side of others
    xyz = np.c_[3 + rng.normal(0, 0.02, 300), rng.uniform(-1.2, 1.2, 300), rng.uniform(0, 2.5, 300)]
    eye = rng.uniform(-9, 9, (6, 2))
    centres = np.r_[rng.normal(0, 0.2, (9, 2)), np.c_[rng.normal(3, 0.3, 8), rng.normal(1.5, 0.3, 8)]]
    size = SIZE_CLASSES["20ft"]
    many = _surface_distance(xyz, centres, 0.3, *size, 0.0)
    assert many.shape == (17, 300)
    for i, c in enumerate(centres):
        assert (many[i] == _surface_distance(xyz, c, 0.3, *size, 0.0)).all()
        assert (_seen_through(xyz, eye, centres, 0.3, size)[i] == _seen_through(xyz, eye, c, 0.3, size)).all()
        assert (_to_seen_wall(xyz, eye, centres, 0.3, size)[i] == _to_seen_wall(xyz, eye, c, 0.3, size)).all()
    assert end_faces(xyz, centres, 0.3, size) == [end_face(xyz, c, 0.3, size) for c in centres]
    assert len(set(end_faces(xyz, centres, 0.3, size))) > 1


def test_the_model_reaches_bound_the_largest_container():
    """The culling radii must exceed what two of the largest ISO 668 containers can span."""
    from vat.iso6346 import SIZE_CLASSES
    from vat.model.cuboid import AVOID_REACH_M, GROUP_REACH_M, OVERLAP_REACH_M, REFIT_REACH_M
    half_diagonal = max(np.hypot(L, W) / 2 for L, W, H in SIZE_CLASSES.values())
    assert OVERLAP_REACH_M > 2 * half_diagonal
    assert GROUP_REACH_M > OVERLAP_REACH_M and AVOID_REACH_M > OVERLAP_REACH_M + half_diagonal
    assert REFIT_REACH_M >= 2 * OVERLAP_REACH_M


def test_a_far_face_with_sparse_points_is_still_a_container():
    """A container far from the lane in a low-resolution camera: a few dozen points on its
    walls, farther apart than DBSCAN's 0.6 m, which would take them all for noise.  Its
    neighbourhood then follows the cloud's own spacing (``sparse_eps``) and, seen by two
    cameras, the container is modelled where it stands; one camera's sparse track alone
    is not evidence enough (a few stray points a wide neighbourhood joins)."""
    from vat.model.points import sparse_eps, split_objects
    rng = np.random.default_rng(11)
    centre = (12.0, -9.0)
    tracks = [track(rng, "c3:1", centre, 0.0, "20ft", "c3", n=15, noise=0.05, outliers=0.0),  # 45 points
              track(rng, "c2:2", centre, 0.0, "20ft", "c2", n=15, noise=0.05, outliers=0.0)]  # 30
    for t in tracks:
        assert not split_objects(t.xyz) or len(split_objects(t.xyz)[0]) < 20  # all noise at 0.6 m
        assert 0.6 < sparse_eps(t.xyz) <= 2.438
    models = build_models(tracks, 0.0, ModelConfig())
    assert len(models) == 1 and models[0]["tracks"] == ["c2:2", "c3:1"]
    assert np.linalg.norm(np.array(models[0]["center"][:2]) - centre) < 0.3
    assert build_models(tracks[:1], 0.0, ModelConfig()) == []


def test_a_plain_wall_split_by_a_featureless_band_is_as_high_as_all_its_points():
    """A plain wall's points: a textured lower band and the top rail, 0.7 m of bare steel
    between them (more than DBSCAN's 0.6 m).  The largest cluster, the one fitted, is the
    lower band, below 60 % of any container's height; the model stands, its height being
    that of all the track's points on its footprint."""
    rng = np.random.default_rng(5)
    centre = (5.0, 5.8)
    t = track(rng, "c1:1", centre, 0.0, "20ft", "c1")
    face_y = centre[1] - SIZE_CLASSES["20ft"][1] / 2
    low = np.c_[rng.uniform(2.1, 7.9, 260), np.full(260, face_y), rng.uniform(0.3, 1.3, 260)]
    rail = np.c_[rng.uniform(2.1, 7.9, 120), np.full(120, face_y), rng.uniform(2.0, 2.55, 120)]
    t.xyz = np.concatenate([low, rail]) + rng.normal(0, 0.01, (380, 3))
    t.point_ids = np.arange(len(t.xyz))
    from vat.model.points import split_objects
    parts = split_objects(t.xyz)
    assert len(parts) == 2 and np.percentile(parts[0][:, 2], 98) < 0.6 * 2.591  # the lower band
    models = build_models([t], 0.0, ModelConfig())
    assert len(models) == 1 and np.linalg.norm(np.array(models[0]["center"][:2]) - centre) < 0.3


def test_a_point_two_side_by_side_tracks_share_stays_with_the_box_it_is_central_in():
    """One camera saw A and B side by side; A's loose boxes reach over B's near edge, so a
    point on B's face near that edge is in both clouds: it stays with B, where it stands
    nearer the box's centre.  Points only one track holds, and tracks not seen apart,
    keep all their points."""
    from vat.model.points import claim_shared_points
    cam = RIG["c1"].camera
    T = np.eye(4)

    def box(x0, x1):  # the image of the plane z = 10 between x0 and x1, 2 m high
        uv, _ = cam.project(np.array([[x0, -1.0, 10.0], [x1, 1.0, 10.0], [x0, 1.0, 10.0], [x1, -1.0, 10.0]]))
        return np.r_[uv.min(axis=0), uv.max(axis=0)]
    frames = [0, 1, 2]

    def tr(name, x0, x1, pts, ids):
        obs = [Observation(cam, T, box(x0, x1), np.zeros(3)) for _ in frames]
        return TrackCloud(name, np.array(pts, float), np.array(ids), obs, frames=list(frames))
    a = tr("c1:1", -3.0, 0.3, [[-1.5, 0, 10], [0.25, 0, 10]], [1, 2])  # A's box reaches 0.3 m over
    b = tr("c1:2", 0.0, 3.0, [[0.25, 0, 10], [1.5, 0, 10]], [2, 3])
    keep = claim_shared_points([a, b], {(0, 1)})
    assert keep[0].tolist() == [True, False] and keep[1].tolist() == [True, True]
    keep = claim_shared_points([a, b], set())
    assert keep[0].all() and keep[1].all()
    # the point nearer A's centre than B's goes to A
    a2 = tr("c1:1", -3.0, 0.3, [[-1.5, 0, 10], [-0.1, 0, 10]], [1, 2])
    b2 = tr("c1:2", -0.2, 3.0, [[-0.1, 0, 10], [1.5, 0, 10]], [2, 3])
    keep = claim_shared_points([a2, b2], {(0, 1)})
    assert keep[0].tolist() == [True, True] and keep[1].tolist() == [False, True]


def test_a_box_reaching_out_of_view_is_clipped_at_the_image_edge():
    """Samples beyond the lens's field of view land where their direction leaves the image,
    so a box whose far end is beside or behind the camera still has an image (clipped at
    the edge, as the track box is) instead of counting as unseen."""
    from vat.model.cuboid import _BoxViews, _beyond_view
    cam = RIG["c1"].camera
    P = np.array([[1.0, 0.0, -1.0], [0.0, -1.0, -2.0], [0.1, 0.0, 1.0]])  # 135 and 153 deg off the axis; in view
    uv, valid = cam.project(P)
    assert valid.tolist() == [False, False, True]
    out = _beyond_view(cam, P, uv, valid)
    assert np.allclose(out[0], [cam.width, cam.cy]) and np.allclose(out[1], [cam.cx, 0.0])
    assert np.allclose(out[2], uv[2])
    # a box to the camera's right from 4 m ahead to 4 m behind it (camera frame: x right,
    # y down, z ahead; corners in ``box_corners``' order): its image runs to the right edge
    from vat.model.cuboid import _EDGE_WEIGHTS
    rect = [(1.5, -4.0), (3.9, -4.0), (3.9, 4.0), (1.5, 4.0)]
    corners = np.array([[x, y, z] for y in (1.0, -1.5) for x, z in rect])
    samples = _EDGE_WEIGHTS @ corners
    uv, valid = cam.project(samples)
    assert not valid.all() and valid.any()
    pts = _beyond_view(cam, samples, uv, valid)
    size = [cam.width, cam.height]
    seen = np.r_[np.clip(pts.min(axis=0), 0, size), np.clip(pts.max(axis=0), 0, size)]
    assert seen[2] == cam.width and seen[0] > cam.cx
    ob = Observation(cam, np.eye(4), seen, np.zeros(3))
    assert _BoxViews([ob]).cost(corners) < 1e-9  # its image, clipped at the edge: not an unseen view


def test_the_model_stage_says_why_groups_of_tracks_made_no_model():
    rng = np.random.default_rng(8)
    good = track(rng, "c1:1", (5.0, 5.8), 0.0, "20ft", "c1")
    few = TrackCloud("c3:9", rng.uniform([19.8, -7.2, 1.0], [20.2, -6.8, 1.4], (12, 3)), np.arange(12), [])
    low = TrackCloud("c3:4", rng.uniform([30, -8, 0.3], [36, -7.95, 1.1], (400, 3)), np.arange(100, 500), [])
    logs = []
    models = build_models([good, few, low], 0.0, ModelConfig(), log=logs.append)
    assert len(models) == 1 and models[0]["tracks"] == ["c1:1"]
    line = next(m for m in logs if "groups of tracks" in m)
    assert line == ("model: 3 groups of tracks -> 1 models; no model of their own: 1 with under 20 points, "
                    "1 no container (lower than one, or unplaced beside a placed one)"), line
    logs.clear()
    build_models([good], 0.0, ModelConfig(), log=logs.append)
    assert "model: 1 groups of tracks -> 1 models" in logs


def test_a_model_absorbed_brings_only_its_points_on_the_bigger_container():
    """A small model most of whose points stand on a bigger one is part of it; its other
    points (a neighbour's door end across a tight row's gap, taken in by its enlarged track
    boxes) do not join the refit.  One absorbed by overlapping footprints alone brings all
    of its points."""
    from vat.model import Cuboid
    from vat.model.merge import _absorb_supported
    rng = np.random.default_rng(5)
    L, W, H = SIZE_CLASSES["40ft"]

    def cuboid(centre, yaw, cls, n):
        return Cuboid(np.array([*centre, 1.3]), yaw, cls, SIZE_CLASSES[cls], 0.0, 1.0, 0.02, 0.1, n)
    # a 40 ft container's door end at x = 4, facing the lane (x < 4): y in [-1.22, 1.22]
    big = cuboid((4.0 + L / 2, 0.0), 0.0, "40ft", 300)
    pts_big = np.c_[np.full(300, 4.0), rng.uniform(-1.1, 1.1, 300), rng.uniform(0.2, 2.5, 300)]
    # a small track's points: 30 on that door end, 20 on the neighbour's, 0.3 m beyond the gap
    on = np.c_[np.full(30, 4.0), rng.uniform(0.2, 1.1, 30), rng.uniform(0.2, 2.5, 30)]
    off = np.c_[np.full(20, 4.0), rng.uniform(1.6, 3.0, 20), rng.uniform(0.2, 2.5, 20)]
    pts_small = np.concatenate([on, off])
    small = cuboid((5.2, 1.5), np.pi / 2, "20ft", 50)  # a long side lying across both door ends
    tracks = [TrackCloud("c1:1", pts_big, np.arange(300), []), TrackCloud("c1:2", pts_small, np.arange(300, 350), [])]
    given = []

    def fit_group(g, avoid=None, points=None):
        xyz = np.concatenate([pts_big, pts_small]) if points is None else points
        given.append(xyz)
        return big, xyz
    out = _absorb_supported([([0], big, pts_big), ([1], small, pts_small)], tracks, fit_group)
    assert len(out) == 1 and sorted(out[0][0]) == [0, 1]
    assert len(given) == 1 and len(given[0]) == 330
    assert given[0][:, 1].max() < 1.22 + 0.10  # nothing of the neighbour's door end
    # overlapping footprints alone (its points mostly off the bigger one): all its points
    given.clear()
    beside = cuboid((4.0 + L / 2, 0.3), 0.0, "40ft", 50)
    far = np.c_[np.full(50, 4.0), rng.uniform(1.4, 2.8, 50), rng.uniform(0.2, 2.5, 50)]
    tracks[1] = TrackCloud("c1:2", far, np.arange(300, 350), [])
    pts_small = far
    out = _absorb_supported([([0], big, pts_big), ([1], beside, far)], tracks, fit_group)
    assert len(out) == 1 and len(given) == 1 and len(given[0]) == 350


def test_a_model_fitted_to_a_neighbours_points_is_refitted_from_its_own_or_dropped():
    """A track seen beside a bigger model's track (one camera showed both apart) whose
    fitted points lie on that model's footprint shows another container through a box that
    took in the neighbour: it is refitted from its points off the neighbour, makes no model
    where too few are left, and is kept as it was where it carries an identity."""
    from vat.model import Cuboid
    from vat.model.merge import _absorb_supported
    rng = np.random.default_rng(6)
    L = SIZE_CLASSES["40ft"][0]

    def cuboid(centre, yaw, cls, n):
        return Cuboid(np.array([*centre, 1.3]), yaw, cls, SIZE_CLASSES[cls], 0.0, 1.0, 0.02, 0.1, n)
    big = cuboid((4.0 + L / 2, 0.0), 0.0, "40ft", 300)  # door end at x = 4, y in [-1.22, 1.22]
    pts_big = np.c_[np.full(300, 4.0), rng.uniform(-1.1, 1.1, 300), rng.uniform(0.2, 2.5, 300)]
    on = np.c_[np.full(30, 4.0), rng.uniform(-1.0, 1.0, 30), rng.uniform(0.2, 2.5, 30)]
    own = np.c_[np.full(25, 4.0), rng.uniform(1.6, 3.6, 25), rng.uniform(0.2, 2.5, 25)]  # the next door end
    across = cuboid((5.2, 0.0), np.pi / 2, "20ft", 30)  # the neighbour's points fitted as a long side
    refit = cuboid((4.0 + L / 2, 2.6), 0.0, "40ft", 25)
    given = []

    def fit_group(g, avoid=None, points=None):
        given.append((list(g), None if points is None else len(points)))
        if points is not None and len(points) < 20:
            return None, None
        return (refit if g == [1] else big), points

    for pts_small, ident, n_out, refitted in ((on, None, 1, None), (np.concatenate([on, own]), None, 2, 25),
                                             (on, 7, 2, None)):
        tracks = [TrackCloud("c2:40", pts_big, np.arange(300), []),
                  TrackCloud("c2:36", pts_small, np.arange(300, 300 + len(pts_small)), [])]
        tracks[1].tag_id, tracks[1].tag_votes = ident, ({ident: 3} if ident is not None else {})
        given.clear()
        dropped = []
        out = _absorb_supported([([0], big, pts_big), ([1], across, pts_small)], tracks, fit_group,
                                apart={(0, 1)}, dropped=dropped)
        assert len(out) == n_out and all(g != [0, 1] for g, _, _ in out)
        assert dropped == ([[1]] if n_out == 1 else [])
        if refitted:
            assert given[0] == ([1], refitted) and next(f for g, f, _ in out if g == [1]) is refit
        if ident is not None:
            assert given == [] and out[1][1] is across
    # not seen apart: the small model joins the bigger one, as before
    out = _absorb_supported([([0], big, pts_big), ([1], across, on)], tracks[:1] + [TrackCloud("c1:2", on, [], [])],
                            fit_group)
    assert len(out) == 1 and sorted(out[0][0]) == [0, 1]


def test_sparse_tracks_that_read_one_tag_are_one_container():
    """Three cameras' tracks of a door end far from the lane, 16 to 24 points each: none
    fits alone, nor do their sparse points join them.  Each read the same tag in three
    frames: together they are one container, modelled where it stands.  Without the
    tag they make no model."""
    rng = np.random.default_rng(12)
    centre = (12.0, -9.0)
    for tag in (7, None):
        tracks = []
        for name, cam in (("c3:1", "c3"), ("c2:2", "c2"), ("c4:3", "c4")):
            t = track(rng, name, centre, 0.0, "20ft", cam, n=8, noise=0.03, outliers=0.0)
            t.tag_id, t.tag_votes = tag, ({tag: 3} if tag is not None else {})
            tracks.append(t)
        models = build_models(tracks, 0.0, ModelConfig(), log=lambda *a: None)
        if tag is None:
            assert models == []
            continue
        assert len(models) == 1 and models[0]["tag_id"] == 7 and models[0]["tracks"] == ["c2:2", "c3:1", "c4:3"]
        assert np.linalg.norm(np.array(models[0]["center"][:2]) - centre) < 0.3
