"""The size class from the geometry, with the painted size-type code as evidence: the
decision rule, occlusion by neighbours, and containers seen only by their door ends."""
import numpy as np
import pytest

from vat.config import ModelConfig
from vat.geometry import box_corners, footprint, heading_error_deg, transform_points
from vat.iso6346 import SIZE_CLASSES
from vat.model import build_models, fit_cuboid
from vat.model.cuboid import _BoxViews, Occluder, _edge_weights, hidden_by
from vat.model.cuboid import Cuboid
from vat.model.size import ROOF_MIDWAY, decide_size, roof_height

from test_model import track


def test_geometry_decides_without_a_code():
    d = decide_size({"20ft": 0.30, "40ft": 0.50, "20ft_hc": 0.36, "40ft_hc": 0.55})
    assert (d.size_class, d.source, d.length_known, d.height_known) == ("20ft", "geometry", True, True)
    assert d.margin == pytest.approx(0.2) and d.length_margin == pytest.approx(0.2 / 0.3)


def test_an_undecided_length_is_unknown_and_drawn_short():
    # 40 ft fits 2 % better: within FLAT_SHARE, as good as the 20 ft box
    d = decide_size({"20ft": 0.51, "40ft": 0.50, "20ft_hc": 0.70, "40ft_hc": 0.69})
    assert not d.length_known and d.height_known
    assert d.size_class == "20ft" and d.source == "geometry"


def test_a_code_fills_in_what_the_geometry_left_open():
    d = decide_size({"20ft": 0.51, "40ft": 0.50, "20ft_hc": 0.70, "40ft_hc": 0.69}, code_class="40ft")
    assert (d.size_class, d.source, d.length_known) == ("40ft", "code", True)
    assert not d.code_conflict


def test_a_code_that_agrees_with_the_geometry_is_both():
    d = decide_size({"20ft": 0.30, "40ft": 0.50, "20ft_hc": 0.36, "40ft_hc": 0.55}, code_class="20ft")
    assert (d.size_class, d.source) == ("20ft", "both")


def test_a_code_does_not_overrule_a_decided_geometry():
    # a box spanning a neighbour read the neighbour's 45G1: the fit says 20 ft standard
    d = decide_size({"20ft": 0.30, "40ft": 0.50, "20ft_hc": 0.36, "40ft_hc": 0.55}, code_class="40ft_hc")
    assert d.size_class == "20ft" and d.source == "geometry" and d.code_conflict
    # height undecided, length decided against the code: the code still says high cube
    d = decide_size({"20ft": 0.30, "40ft": 0.50, "20ft_hc": 0.305, "40ft_hc": 0.55}, code_class="40ft_hc")
    assert d.size_class == "20ft_hc" and d.source == "both" and d.code_conflict


def test_hidden_by_a_box_between_camera_and_point():
    occ = [Occluder((5.0, 0.0), 0.0, (2.0, 2.0, 2.6), 0.0)]
    eyes = np.array([[0.0, 0.0, 1.0]])
    pts = np.array([[8.0, 0.0, 1.0], [3.0, 0.0, 1.0], [8.0, 3.0, 1.0], [8.0, 0.0, 6.0], [5.0, 0.0, 1.0]])
    assert hidden_by(eyes, pts, occ)[0].tolist() == [True, False, False, False, True]


def _inside(box: Occluder, xyz: np.ndarray) -> np.ndarray:
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    d = xyz[..., :2] - np.asarray(box.centre_xy)
    u, v = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    z = xyz[..., 2] - box.ground_z
    L, W, H = box.size
    return (np.abs(u) < L / 2) & (np.abs(v) < W / 2) & (z > 0) & (z < H)


def test_hidden_by_agrees_with_walking_each_segment():
    # turned boxes, eyes and points around and inside them, segments parallel to a face
    rng = np.random.default_rng(7)
    occ = [Occluder(tuple(rng.uniform(-6, 6, 2)), float(rng.uniform(-np.pi, np.pi)), (6.06, 2.44, 2.59), 0.0)
           for _ in range(4)]
    eyes = np.c_[rng.uniform(-10, 10, (12, 2)), rng.uniform(0.3, 1.5, 12)]
    pts = np.c_[rng.uniform(-10, 10, (60, 2)), rng.uniform(0.0, 3.5, 60)]
    pts[:6, 2] = eyes[0, 2]  # level with the first eye: parallel to the roof and floor
    got = hidden_by(eyes, pts, occ)
    t = np.linspace(0.0, 1.0, 4001)[1:-1]  # the open segment, every 0.25 mm or finer
    seg = eyes[:, None, None, :] + t[None, None, :, None] * (pts[None, :, None, :] - eyes[:, None, None, :])
    walked = np.zeros_like(got)
    for o in occ:
        walked |= _inside(o, seg).any(axis=2)
    # a segment that only grazes a corner within the walk's step may differ
    assert (got != walked).sum() <= 2 and got.sum() > 20


def test_hidden_by_in_blocks_is_the_same_test(monkeypatch):
    import vat.model.cuboid as C
    rng = np.random.default_rng(8)
    occ = [Occluder(tuple(rng.uniform(-6, 6, 2)), float(rng.uniform(-np.pi, np.pi)), (12.19, 2.44, 2.9), 0.0)
           for _ in range(3)]
    eyes = np.c_[rng.uniform(-10, 10, (9, 2)), rng.uniform(0.3, 1.5, 9)]
    pts = np.c_[rng.uniform(-10, 10, (500, 2)), rng.uniform(0.0, 3.5, 500)]
    whole = hidden_by(eyes, pts, occ)
    monkeypatch.setattr(C, "HIDDEN_BLOCK", 9 * 37)  # blocks of 37 points, the last one short
    assert (C.hidden_by(eyes, pts, occ) == whole).all() and whole.any()


def test_hides_any_is_hidden_by_any(monkeypatch):
    import vat.model.cuboid as C
    rng = np.random.default_rng(9)
    eyes = np.c_[rng.uniform(-10, 10, (9, 2)), rng.uniform(0.3, 1.5, 9)]
    pts = np.c_[rng.uniform(-10, 10, (500, 2)), rng.uniform(0.0, 3.5, 500)]
    monkeypatch.setattr(C, "HIDES_ANY_BLOCK", 9 * 23)  # blocks of 23 points
    seen = 0
    for _ in range(40):
        occ = [Occluder(tuple(rng.uniform(-14, 14, 2)), float(rng.uniform(-np.pi, np.pi)), (6.06, 2.44, 2.59), 0.0)]
        some = pts[rng.choice(len(pts), int(rng.integers(1, 60)), replace=False)]
        want = bool(hidden_by(eyes, some, occ).any())
        assert C.hides_any(eyes, some, occ) is want
        seen += want
    assert 5 < seen < 35  # both answers were asked for


def test_interpenetration_clips_only_the_footprints_that_touch(monkeypatch):
    import vat.model.cuboid as C
    from vat.model import interpenetration
    rng = np.random.default_rng(12)
    fp = footprint([0, 0], 12.19, 2.44, 0.1)
    others = [footprint(rng.uniform(-8, 8, 2), 6.06, 2.44, rng.uniform(-0.3, 0.3)) for _ in range(30)]
    calls = []
    clip = C.convex_overlap_area
    monkeypatch.setattr(C, "convex_overlap_area", lambda a, b: calls.append(1) or clip(a, b))
    want = sum(max(0.0, clip(fp, o) / min(C.polygon_area(fp), C.polygon_area(o)) - C.OVERLAP_TOLERANCE) for o in others)
    calls.clear()
    got = interpenetration(fp, others)
    assert got == pytest.approx(want, rel=1e-12) and got > 0
    assert len(calls) < len(others) / 2  # the apart ones were not clipped
    assert interpenetration(fp, np.array(others)) == got and interpenetration(fp, []) == 0.0


def test_a_point_on_a_wall_facing_away_from_every_camera():
    from vat.model.cuboid import _seen_through
    rng = np.random.default_rng(3)
    xyz = np.c_[rng.uniform(-5, 5, (200, 2)), rng.uniform(0, 3, 200)]
    eyes = rng.uniform(-8, 8, (9, 2))
    centre, yaw, size = np.array([0.5, -0.3]), 0.4, (6.06, 2.44, 2.59)
    got = _seen_through(xyz, eyes, centre, yaw, size)
    # by hand: the outward normal of the nearest wall points away from each camera
    c, s = np.cos(yaw), np.sin(yaw)
    axes = np.array([[c, s], [-s, c]])
    local, eye_local = (xyz[:, :2] - centre) @ axes.T, (eyes - centre) @ axes.T
    for p, g in zip(local, got):
        end = abs(p[0]) - size[0] / 2 > abs(p[1]) - size[1] / 2
        n = np.array([np.sign(p[0]), 0.0]) if end else np.array([0.0, np.sign(p[1])])
        assert g == all(n @ (e - p) < 0 for e in eye_local)
    assert 0 < got.sum() < len(got)


def _visible_box(ob, corners, neighbours):
    """The track box a detector would draw: the bounding box of the container's image, the
    parts hidden behind its neighbours left out (edges sampled every 0.1 m)."""
    pts = _edge_weights(spacing=0.1, size=(np.linalg.norm(corners[1] - corners[0]),
                                           np.linalg.norm(corners[3] - corners[0]), corners[4, 2])) @ corners
    pts = pts[~hidden_by(ob.centre[None], pts, neighbours)[0]]
    uv, valid = ob.camera.project(transform_points(ob.cam_from_world, pts))
    uv = uv[valid]
    if len(uv) < 2 or not valid.any():
        return None
    size = np.array([ob.camera.width, ob.camera.height], float)
    lo, hi = np.clip(uv.min(axis=0), 0, size), np.clip(uv.max(axis=0), 0, size)
    if (hi - lo < 1).any() or (lo[0] <= 0 and hi[0] >= size[0]):
        return None
    return np.r_[lo, hi]


def _door_row(rng, sizes, gap=0.25, cam="c1"):
    """Containers side by side, door ends 4 m from the route (y = 4), long axes along y, in
    a tight row: the cameras see the door ends and what the neighbours leave in view."""
    W = SIZE_CLASSES["20ft"][1]
    xs = [2.0 + k * (W + gap) for k in range(len(sizes))]
    boxes = [Occluder((x, 4.0 + SIZE_CLASSES[c][0] / 2), np.pi / 2, SIZE_CLASSES[c], 0.0) for x, c in zip(xs, sizes)]
    tracks = []
    for k, (x, cls) in enumerate(zip(xs, sizes)):
        L, _, H = SIZE_CLASSES[cls]
        t = track(rng, f"{cam}:{k}", (x, 4.0 + L / 2), np.pi / 2, cls, cam, xs=np.arange(-6, 14, 0.6))
        corners = box_corners([x, 4.0 + L / 2, 0], SIZE_CLASSES[cls], np.pi / 2)
        for ob in t.observations:
            ob.box = _visible_box(ob, corners, boxes[:k] + boxes[k + 1:])
        t.observations = [ob for ob in t.observations if ob.box is not None]
        # the points: on the door end (the sides are seen at a grazing angle, if at all), up
        # to its top rail
        t.xyz = np.c_[rng.uniform(x - W / 2, x + W / 2, 300), np.full(300, 4.0), rng.uniform(0.2, H, 300)]
        t.xyz += rng.normal(0, 0.02, t.xyz.shape)
        t.point_ids = rng.integers(10 ** 6, 10 ** 7, 300)
        tracks.append(t)
    return xs, tracks


def test_neighbours_hide_the_length_of_a_door_end():
    """The far part of a container standing between neighbours of its length is hidden
    behind them: the track boxes neither ask for it nor rule it out, so 20 ft and 40 ft
    explain the door alike once the neighbours are occluders."""
    rng = np.random.default_rng(7)
    xs, tracks = _door_row(rng, ["40ft", "40ft", "40ft"])
    views = _BoxViews(tracks[1].observations)
    W = SIZE_CLASSES["20ft"][1]
    occ = [Occluder((x, 4.0 + 12.192 / 2), np.pi / 2, (12.192, W, 2.591), 0.0) for x in (xs[0], xs[2])]
    costs = {}
    for cls in ("20ft", "40ft"):
        L = SIZE_CLASSES[cls][0]
        corners = box_corners([xs[1], 4.0 + L / 2, 0], SIZE_CLASSES[cls], np.pi / 2)
        costs[cls] = (views.cost(corners), views.cost(corners, occ))
    assert abs(costs["40ft"][1] - costs["20ft"][1]) < 0.02


ROW = ["40ft", "40ft", "40ft_hc", "40ft"]


def test_door_ends_in_a_row_without_codes_are_placed_by_their_ends():
    rng = np.random.default_rng(3)
    xs, tracks = _door_row(rng, ROW)
    models = sorted(build_models(tracks, 0.0, ModelConfig(), log=lambda *a: None), key=lambda m: m["center"][0])
    assert len(models) == 4
    for m, x, cls in zip(models, xs, ROW):
        assert abs(m["center"][0] - x) < 0.15
        assert m["height"] == ("high_cube" if cls.endswith("hc") else "standard")
        assert m["size_source"] == "geometry"
        if m["length"] == "unknown":
            assert m["end_face"] is not None and abs(m["end_face"][1] - 4.0) < 0.15
            assert m["size_class"].startswith("20ft")  # drawn as the shortest box behind the end
        else:
            assert m["size_class"] == cls
    # the inner two stand between neighbours as long as they are: their length is hidden
    assert models[1]["length"] == "unknown" and models[2]["length"] == "unknown"


def test_door_ends_with_codes_take_the_code():
    rng = np.random.default_rng(3)
    xs, tracks = _door_row(rng, ROW)
    for t, cls in zip(tracks, ROW):
        code = {"40ft": "42G1", "40ft_hc": "45G1"}[cls]
        t.size_type, t.size_type_votes = code, {code: 3}
    models = sorted(build_models(tracks, 0.0, ModelConfig(), log=lambda *a: None), key=lambda m: m["center"][0])
    for m, x, cls in zip(models, xs, ROW):
        L = SIZE_CLASSES[cls][0]
        assert m["size_class"] == cls and m["length"] == cls[:4]
        assert m["size_source"] in ("code", "both")
        assert np.hypot(m["center"][0] - x, m["center"][1] - (4.0 + L / 2)) < 0.2


def test_a_long_side_in_view_decides_the_length_without_a_code():
    rng = np.random.default_rng(1)
    t = track(rng, "c1:1", (5.0, 5.8), 0.0, "20ft", "c1")
    m, = build_models([t], 0.0, ModelConfig(), log=lambda *a: None)
    assert m["size_class"] == "20ft" and m["length"] == "20ft" and m["size_source"] == "geometry"
    assert m["length_margin"] > 0.05 and m["end_face"] is None


def test_the_points_top_bears_out_the_height_one_way():
    costs = {"20ft": 0.58, "40ft": 0.58, "20ft_hc": 0.54, "40ft_hc": 0.54}  # the fit: high cube by 7 %
    # the points end at 2.55 m: a top rail not reconstructed says nothing against the fit
    d = decide_size(costs, top=2.55)
    assert d.height_known and d.size_class == "20ft_hc" and not d.length_known
    # ... but a size-type code saying standard outweighs the fit that the points do not bear out
    d = decide_size(costs, code_class="40ft", top=2.55)
    assert d.size_class == "40ft" and d.source == "code" and not d.code_conflict
    # ... while one saying high cube agrees with it
    d = decide_size(costs, code_class="40ft_hc", top=2.55)
    assert d.size_class == "40ft_hc" and not d.code_conflict
    # the points reach 2.88 m: high cube, decided, and a code saying standard does not overrule it
    d = decide_size(costs, code_class="40ft", top=2.88)
    assert d.height_known is True and d.size_class == "40ft_hc" and d.code_conflict
    # the fit says standard, the points end at the standard roof: standard
    std = {"20ft": 0.30, "40ft": 0.50, "20ft_hc": 0.36, "40ft_hc": 0.55}
    d = decide_size(std, top=2.60)
    assert d.height_known and d.size_class == "20ft"
    # ... but points above any standard roof leave the height open
    assert not decide_size(std, top=2.85).height_known
    # a fit within the flat share decides nothing, whatever the points' top
    assert not decide_size({"20ft": 0.50, "40ft": 0.60, "20ft_hc": 0.51, "40ft_hc": 0.61}, top=2.88).height_known


def test_the_roof_edge_decides_a_height_the_fit_leaves_open():
    flat = {"20ft": 0.50, "40ft": 0.50, "20ft_hc": 0.50, "40ft_hc": 0.50}  # nothing decided by the fit
    assert not decide_size(flat).height_known
    d = decide_size(flat, roof=(2.63, 0.01, 80))  # 11 standard errors below the midway height
    assert d.height_known and d.size_class == "20ft" and not d.length_known and d.roof == (2.63, 0.01, 80)
    d = decide_size(flat, roof=(2.86, 0.02, 40))
    assert d.height_known and d.size_class == "20ft_hc"
    # within two standard errors of the midway height it decides nothing
    assert not decide_size(flat, roof=(ROOF_MIDWAY - 0.05, 0.03, 40)).height_known
    # it fills in only what the fit left open: a fit that decided standard keeps it
    std = {"20ft": 0.30, "40ft": 0.50, "20ft_hc": 0.36, "40ft_hc": 0.55}
    assert decide_size(std, roof=(2.86, 0.01, 40)).size_class == "20ft"
    # a decided length stays with it
    longer = {"20ft": 0.60, "40ft": 0.40, "20ft_hc": 0.60, "40ft_hc": 0.40}
    d = decide_size(longer, roof=(2.90, 0.01, 40))
    assert d.size_class == "40ft_hc" and d.length_known and d.height_known
    # the roof edge is geometry: a size-type code that disagrees does not overrule it
    d = decide_size(flat, code_class="20ft", roof=(2.88, 0.01, 40))  # a 22G1 read
    assert d.size_class == "20ft_hc" and d.code_conflict and d.length_known


@pytest.mark.parametrize("cls", ["40ft", "40ft_hc"])
def test_roof_height_reads_the_roof_from_the_track_boxes_tops(cls):
    """A door end between two neighbours, its boxes what the camera sees of it: the roof
    height the boxes' tops give over the right footprint is the container's, and a box cut
    by the image's top says nothing."""
    rng = np.random.default_rng(5)
    xs, tracks = _door_row(rng, ["40ft", cls, "40ft"])
    t = tracks[1]
    L, W, H = SIZE_CLASSES[cls]
    fit = Cuboid(np.array([xs[1], 4.0 + L / 2, H / 2]), np.pi / 2, cls, (L, W, H), 0.0, 0.0, 0.0, 0.0, len(t.xyz))
    occ = [Occluder((x, 4.0 + 12.192 / 2), np.pi / 2, SIZE_CLASSES["40ft"], 0.0) for x in (xs[0], xs[2])]
    est, se, n = roof_height(fit, t.observations, occ)
    assert n >= 10 and abs(est - H) < 0.03 and se < 0.02
    assert abs(est - ROOF_MIDWAY) > 2 * se
    # the same fit's footprint drawn shorter: the door end's roof edge is the nearest, so
    # the length does not change the reading
    short = Cuboid(np.array([xs[1], 4.0 + 3.03, H / 2]), np.pi / 2, "20ft", (6.058, W, H), 0.0, 0.0, 0.0, 0.0, 1)
    assert abs(roof_height(short, t.observations, occ)[0] - est) < 0.01
    # boxes whose top touches the image's top are skipped
    for ob in t.observations:
        ob.box = np.array([ob.box[0], 0.0, ob.box[2], ob.box[3]])
    assert roof_height(fit, t.observations, occ) is None


def _second_row(rng, near_cls, far_cls, route=np.arange(-8, 6, 0.6)):
    """A container (``near_cls``) with its long side 4 m from the route, and behind it, 0.3 m
    further, a second-row container (``far_cls``) flush with it at its -x end: from the
    route (which ends before either's +x end) the far one shows only its -x end face and
    what the near one leaves in view."""
    W = SIZE_CLASSES["20ft"][1]
    Ln, Lf = SIZE_CLASSES[near_cls][0], SIZE_CLASSES[far_cls][0]
    x0 = 5.0 - SIZE_CLASSES["20ft"][0] / 2
    near, far = (x0 + Ln / 2, 4.0 + W / 2), (x0 + Lf / 2, 4.0 + W + 0.3 + W / 2)
    boxes = [Occluder(near, 0.0, SIZE_CLASSES[near_cls], 0.0), Occluder(far, 0.0, SIZE_CLASSES[far_cls], 0.0)]
    tracks = []
    for k, (c, cls) in enumerate(((near, near_cls), (far, far_cls))):
        for cam in ("c1", "c2"):
            t = track(rng, f"{cam}:{k}", c, 0.0, cls, cam, xs=route)
            corners = box_corners([c[0], c[1], 0], SIZE_CLASSES[cls], 0.0)
            for ob in t.observations:
                ob.box = _visible_box(ob, corners, boxes[:k] + boxes[k + 1:])
            t.observations = [ob for ob in t.observations if ob.box is not None]
            if k == 1:  # the far one's points: its -x end face, up to the top rail
                H = SIZE_CLASSES[cls][2]
                t.xyz = np.c_[np.full(300, x0), rng.uniform(c[1] - W / 2, c[1] + W / 2, 300), rng.uniform(0.2, H, 300)]
                t.xyz += rng.normal(0, 0.02, t.xyz.shape)
                t.point_ids = rng.integers(10 ** 6, 10 ** 7, 300)
            if len(t.observations) >= 3:
                tracks.append(t)
    return near, far, x0, tracks


@pytest.mark.parametrize("far_cls", ["20ft", "40ft_hc"])
def test_a_second_row_container_seen_by_its_end_is_a_container(far_cls):
    """Behind the near container, the far one is seen only by its end face: it is modelled
    on its own, turned as its end says (not as a long side lying across the row), and where
    a longer box would have shown beyond the near one's end, its length is decided."""
    rng = np.random.default_rng(5)
    near, far, x0, tracks = _second_row(rng, "20ft", far_cls)
    assert {t.name.split(":")[1] for t in tracks} == {"0", "1"}
    models = sorted(build_models(tracks, 0.0, ModelConfig(), log=lambda *a: None), key=lambda m: m["center"][1])
    assert len(models) == 2
    for m, c in zip(models, (near, far)):
        assert np.hypot(m["center"][0] - c[0], m["center"][1] - c[1]) < 0.2
        assert heading_error_deg(np.radians(m["heading_deg"]), 0.0) < 2.0
    assert models[1]["size_class"] == far_cls and models[1]["length"] == far_cls[:4]


def test_a_second_row_container_behind_a_longer_one_has_an_unknown_length():
    rng = np.random.default_rng(6)
    near, far, x0, tracks = _second_row(rng, "40ft", "20ft")
    models = sorted(build_models(tracks, 0.0, ModelConfig(), log=lambda *a: None), key=lambda m: m["center"][1])
    assert len(models) == 2
    m = models[1]
    assert m["length"] == "unknown" and m["size_class"] == "20ft"
    assert np.hypot(m["end_face"][0] - x0, m["end_face"][1] - far[1]) < 0.2
    assert heading_error_deg(np.radians(m["heading_deg"]), 0.0) < 2.0
    # with its size-type code read, it is placed whole
    for t in tracks:
        if t.name.endswith(":1"):
            t.size_type, t.size_type_votes = "22G1", {"22G1": 3}
    m = sorted(build_models(tracks, 0.0, ModelConfig(), log=lambda *a: None), key=lambda m: m["center"][1])[1]
    # (the code's 20 ft fit turns parallel to the near container, where the geometry
    # rules out a 40 ft box too: the code is then confirmed, "both")
    assert m["length"] == "20ft" and m["size_source"] in ("code", "both")
    assert np.hypot(m["center"][0] - far[0], m["center"][1] - far[1]) < 0.2


def test_a_point_just_inside_a_seen_side_near_its_end_is_off_by_its_distance_to_the_side():
    from vat.model.cuboid import _seen_through, _to_seen_wall
    size = SIZE_CLASSES["20ft"]  # L 6.06, W 2.44: the +v side faces the lane at v = 8
    eyes = np.c_[np.linspace(-2.5, 2.5, 6), np.full(6, 8.0)]
    # on the seen side; 0.15 m inside it, 0.05 m from the +u end; beyond the far (-v) side
    xyz = np.array([[0.0, 1.22, 1.0], [2.98, 1.07, 1.0], [0.0, -1.5, 1.0]])
    away = _seen_through(xyz, eyes, np.zeros(2), 0.0, size)
    assert away.tolist() == [False, True, True]  # the second is nearest to the +u end
    d = _to_seen_wall(xyz, eyes, np.zeros(2), 0.0, size)
    assert d[1] == pytest.approx(1.219 - 1.07, abs=1e-3)  # not a point hidden behind the box
    assert d[2] == pytest.approx(1.5 + 1.219, abs=1e-3)
    # no camera beyond any wall: nothing the point could move to
    assert np.isinf(_to_seen_wall(xyz, np.zeros((1, 2)), np.zeros(2), 0.0, size)).all()



def test_each_round_decides_every_model_among_the_others_as_the_round_found_them(monkeypatch):
    """The decisions of a round do not see each other (they are tasks that may run at
    once): in the first round every model is decided with the others' first boxes as
    occluders, though each decision changes the space its model may fill; and the result
    does not depend on the order of the models."""
    from dataclasses import replace as dc_replace
    from vat.model import size as size_mod
    from vat.model.cuboid import fit_cuboid
    rng = np.random.default_rng(6)
    _, _, _, tracks = _second_row(rng, "40ft", "20ft")
    groups = {k: [t for t in tracks if t.name.endswith(f":{k}")] for k in "01"}
    fitted = []
    for k, ts in groups.items():
        xyz = np.concatenate([t.xyz for t in ts])
        fitted.append((k, fit_cuboid(xyz, [o for t in ts for o in t.observations], 0.0), xyz))
    first = [Occluder.of(f) for _, f, _ in fitted]
    seen = []

    def decide(pts, obs, code, fit, ground_z, avoid, occluders, yaws=()):
        seen.append(list(occluders))
        return fit, size_mod.SizeDecision(fit.size_class, "geometry", False, True, 0.0, 0.0, 0.1), True

    def grown(fit, dec, obs):  # a length left unknown: the model may fill more than its box
        o = Occluder.of(fit)
        return dc_replace(o, size=(o.size[0] + 1.0, o.size[1], o.size[2]))
    monkeypatch.setattr(size_mod, "decide_one", decide)
    monkeypatch.setattr(size_mod, "_could_fill", grown)
    monkeypatch.setattr(size_mod, "_may_hide", lambda *a: True)
    size_mod.settle_sizes(fitted, lambda g: [o for t in groups[g] for o in t.observations], lambda g: None, 0.0)
    assert seen[0] == [first[1]] and seen[1] == [first[0]]  # round 1: the first boxes, both
    assert len(seen) > 2 and seen[2] != [first[1]]  # round 2: the grown ones
    monkeypatch.undo()
    a = _settled(fitted, groups)
    b = _settled(fitted[::-1], groups)[::-1]
    for (ga, fa, _, da), (gb, fb, _, db) in zip(a, b):
        assert ga == gb and da == db
        assert fa.size_class == fb.size_class and np.allclose(fa.centre, fb.centre) and fa.yaw == pytest.approx(fb.yaw)


def _settled(fitted, groups):
    from vat.model.size import settle_sizes
    return settle_sizes(fitted, lambda g: [o for t in groups[g] for o in t.observations], lambda g: None, 0.0)


def test_each_class_is_fitted_at_the_neighbours_heading_too():
    """A 40 ft door end between 40 ft neighbours, its points on patches that fix no
    heading, fitted 3 degrees turned from them: the turned 40 ft box reaches into their
    footprints and loses the length to the 20 ft box by far; fitted at their heading too,
    the 40 ft box stands between them and explains the evidence best, so the geometry,
    deciding only what it decides at both headings, leaves the length open."""
    from vat.model.size import decide_one
    rng = np.random.default_rng(5)
    xs, tracks = _door_row(rng, ["40ft", "40ft", "40ft"])
    t = tracks[1]
    patch = np.c_[xs[1] - 0.4 + rng.uniform(0, 0.16, 60), np.full(60, 4.0),
                  np.r_[rng.uniform(1.05, 1.25, 40), rng.uniform(2.3, 2.5, 20)]]
    pts = patch + rng.normal(0, 0.01, patch.shape)
    turned = np.pi / 2 + np.radians(3.0)
    fit = fit_cuboid(pts, t.observations, 0.0, yaw=turned)
    assert heading_error_deg(fit.yaw, turned) < 0.01
    L, W, H = SIZE_CLASSES["40ft"]
    nb = [Occluder((x, 4.0 + L / 2), np.pi / 2, (L, W, H), 0.0) for x in (xs[0], xs[2])]
    avoid = [footprint(o.centre_xy, L, W, o.yaw) for o in nb]
    _, alone, _ = decide_one(pts, t.observations, None, fit, 0.0, avoid, nb)
    _, parallel, _ = decide_one(pts, t.observations, None, fit, 0.0, avoid, nb, yaws=(np.pi / 2,))
    assert alone.length_known and alone.size_class == "20ft" and alone.length_margin > 1.0
    assert not parallel.length_known and parallel.height_known


def test_the_geometry_decides_only_what_it_decides_at_every_heading():
    costs = {"20ft": 1.0, "40ft": 1.3, "20ft_hc": 1.2, "40ft_hc": 1.5}
    assert decide_size(costs).length_known
    flat = decide_size(costs, also=({"20ft": 1.0, "40ft": 1.02, "20ft_hc": 1.2, "40ft_hc": 1.3},))
    assert not flat.length_known and flat.height_known and flat.length_margin == pytest.approx(0.02)
    other = decide_size(costs, also=({"20ft": 1.3, "40ft": 1.0, "20ft_hc": 1.5, "40ft_hc": 1.2},))
    assert not other.length_known and other.height_known  # decided, but the other way
    coded = decide_size(costs, "40ft", also=({"20ft": 1.0, "40ft": 1.02, "20ft_hc": 1.2, "40ft_hc": 1.3},))
    assert coded.size_class == "40ft" and coded.source == "code" and not coded.code_conflict


def test_a_door_end_whose_points_fix_no_heading_takes_its_row_neighbours():
    """A door end whose only texture is its tag and a corner casting above it has its
    points on patches a hand wide, which line up along any heading; between neighbours
    whose door ends fix theirs, it takes their heading (containers in a row stand
    parallel), and its length, hidden behind them, is not decided 20 ft."""
    rng = np.random.default_rng(11)
    xs, tracks = _door_row(rng, ["20ft", "40ft", "20ft"])
    patch = np.c_[xs[1] - 0.4 + rng.uniform(0, 0.16, 60), np.full(60, 4.0),
                  np.r_[rng.uniform(1.05, 1.25, 40), rng.uniform(2.3, 2.5, 20)]]
    tracks[1].xyz = patch + rng.normal(0, 0.01, patch.shape)
    tracks[1].point_ids = rng.integers(10 ** 7, 10 ** 8, 60)
    models = sorted(build_models(tracks, 0.0, ModelConfig(), log=lambda *a: None), key=lambda m: m["center"][0])
    assert len(models) == 3
    mid = models[1]
    assert heading_error_deg(np.radians(mid["heading_deg"]), np.pi / 2) < 1.0
    assert mid["length"] in ("unknown", "40ft")
    if mid["length"] == "unknown":
        assert abs(mid["end_face"][1] - 4.0) < 0.15 and abs(mid["end_face"][0] - xs[1]) < 0.3


def test_a_face_whose_points_span_it_keeps_its_own_heading():
    """The heading is taken from a neighbour only where that explains the evidence better:
    a long side seen whole, 3 degrees off a neighbour's heading, keeps its own."""
    from vat.model import Cuboid
    from vat.model.size import SizeDecision, align_headings
    rng = np.random.default_rng(2)
    L, W, H = SIZE_CLASSES["20ft"]
    yaw = np.radians(3.0)
    a = rng.uniform(-L / 2, L / 2, 300)
    side = np.c_[a * np.cos(yaw) + W / 2 * np.sin(yaw), a * np.sin(yaw) - W / 2 * np.cos(yaw),
                 rng.uniform(0.3, H - 0.2, 300)] + rng.normal(0, 0.01, (300, 3))
    own = fit_cuboid(side, [], 0.0, size_class="20ft")
    nb = Cuboid(np.array([0.0, 5.0, 1.3]), 0.0, "20ft", SIZE_CLASSES["20ft"], 0.0, 0.5, 0.01, 0.1, 900)
    dec = SizeDecision("20ft", "geometry", True, True, None, None, None)
    out = align_headings([("a", own, side, dec), ("b", nb, np.zeros((0, 3)), dec)], lambda g: [], 0.0)
    assert heading_error_deg(out[0][1].yaw, yaw) < 0.5 and out[1][1] is nb
