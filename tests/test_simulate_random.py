"""Randomised yards (``vat simulate --random SEED``): reproducible, valid, varied, and
rendered with truth that agrees with the drawn scene."""
import json

import numpy as np
import pytest

from vat.cli import main
from vat.simulate import simulate
from vat.simulate.random_yard import ROUTE_CLEARANCE, random_scene, write_scene_yaml
from vat.simulate.scene import CONTAINER_SIZES, SIZE_TYPE_CODES, _footprint, load_scene, parse_scene
from vat.survey import load_rig

SEEDS = range(24)


@pytest.fixture(scope="module")
def draws():
    return {s: random_scene(s) for s in SEEDS}


def test_same_seed_same_yard(draws):
    for s in (0, 5, 17):
        assert random_scene(s) == draws[s]
    assert draws[0] != draws[1]
    # quick-run options change the layout only, not the survey's conditions
    short = random_scene(3, image_factor=0.5, length=10)
    assert short["weather"] == draws[3]["weather"] and short["cameras"] == draws[3]["cameras"]
    assert short["image_scale"] == pytest.approx(draws[3]["image_scale"] / 2)
    for s in (5, 11):  # without stacks: the same yard less its upper boxes
        flat, full = random_scene(s, stacks=False), draws[s]
        assert any("on" in c for c in full["containers"])
        assert flat["containers"] == [c for c in full["containers"] if "on" not in c]
        assert flat["occluders"] == full["occluders"] and flat["cameras"] == full["cameras"]


def _distance_to(c, points):
    """Distance (m) of ground points (N, 2) to container c's footprint (0 inside)."""
    d = np.asarray(points, float) - c.center
    u = np.abs(d @ [np.cos(c.yaw), np.sin(c.yaw)]) - c.size[0] / 2
    v = np.abs(d @ [-np.sin(c.yaw), np.cos(c.yaw)]) - c.size[1] / 2
    return np.hypot(np.maximum(u, 0), np.maximum(v, 0))


def test_draws_are_valid_yards(draws):
    """No two containers (at the same height) overlap; the route keeps clear of every
    container and occluder; a stack stands on its base."""
    for seed, doc in draws.items():
        scene = parse_scene(doc, f"random:{seed}")
        route = scene.route
        samples = np.concatenate([a + (b - a) * np.linspace(0, 1, 300)[:, None] for a, b in zip(route[:-1], route[1:])])
        by_id = {c.id: c for c in scene.containers}
        for i, c in enumerate(scene.containers):
            assert _distance_to(c, samples).min() > ROUTE_CLEARANCE - 0.05, (seed, c.id)
            if c.on:
                base = by_id[c.on]
                assert c.z0 == pytest.approx(base.z0 + base.size[2])
                assert _distance_to(base, [c.center])[0] == 0.0
            for other in scene.containers[i + 1:]:
                if other.z0 == c.z0:  # two disjoint rectangles are nearest at a corner of one
                    gap = min(_distance_to(other, _footprint(c)).min(), _distance_to(c, _footprint(other)).min())
                    assert gap > 0.1, (seed, c.id, other.id, gap)
        for o in doc["occluders"]:
            assert min(np.hypot(*(samples - o["center"]).T)) > 1.0, (seed, o)
        assert len(scene.containers) >= 2


def test_draws_vary_what_they_should(draws):
    widths, weathers, walls, fonts, positions = set(), set(), set(), set(), set()
    coded = {True: 0, False: 0}
    turned_yards = stacked_yards = side_by_side = end_to_end = second_rows = 0
    for seed, doc in draws.items():
        s = parse_scene(doc, f"random:{seed}")
        widths.add(int(round(1920 * s.image_scale)))
        weathers.add(s.weather)
        assert set(s.intrinsics) == {"c0", "c1", "c2", "c3", "c4"}
        fx = [v[0] for v in s.intrinsics.values()]
        assert all(650 < f < 800 for f in fx)  # within about 7 % of the Spot CAM+ 730 px
        ground = [c for c in s.containers if not c.on]
        stacked_yards += any(c.on for c in s.containers)
        for c in s.containers:
            walls.add(c.walls)
            fonts.add(c.markings.font)
            positions.add(c.markings.position)
            coded[c.size_type_code is not None] += 1
        # rows: neighbours with parallel long axes, beside each other (side by side) or in line
        yaws = np.array([c.yaw for c in ground])
        rel = (np.degrees(yaws[:, None] - yaws[None]) + 90) % 180 - 90
        turned_yards += bool(np.any(np.abs(np.abs(rel) - 45) < 30))  # one turned to the others
        rows_in_yard = set()
        for i, a in enumerate(ground):
            for b in ground[i + 1:]:
                if abs((np.degrees(a.yaw - b.yaw) + 90) % 180 - 90) > 1:
                    continue
                d = np.array(b.center) - np.array(a.center)
                along = abs(d @ [np.cos(a.yaw), np.sin(a.yaw)])
                across = abs(d @ [-np.sin(a.yaw), np.cos(a.yaw)])
                if along < 0.5 * (a.size[0] + b.size[0]) and across < 2.438 + 0.5:
                    rows_in_yard.add("side_by_side")
                if across < 0.01 and along < 0.5 * (a.size[0] + b.size[0]) + 1.6:
                    rows_in_yard.add("end_to_end")
        side_by_side += "side_by_side" in rows_in_yard
        end_to_end += "end_to_end" in rows_in_yard
        second_rows += any(k.endswith("second_row") for k in doc["_layout"])
    assert widths == {960, 1280, 1920}
    assert weathers == {"sunny", "overcast", "rain"}
    assert walls == {"corrugated", "plain"} and len(fonts) >= 4 and len(positions) == 4
    assert coded[True] > 20 and coded[False] > 20
    assert turned_yards >= 3 and stacked_yards >= 3 and side_by_side >= 5 and end_to_end >= 5 and second_rows >= 5


def test_scene_yaml_round_trip(draws, tmp_path):
    """The written scene file parses back to the same scene (floats exact)."""
    for seed in (2, 7):
        write_scene_yaml(tmp_path / f"r{seed}.yaml", draws[seed])
        a, b = parse_scene(draws[seed], "x"), load_scene(tmp_path / f"r{seed}.yaml")
        assert a.containers == b.containers and a.intrinsics == b.intrinsics
        assert np.array_equal(a.route, b.route) and a.occluders == b.occluders


def _small_draw():
    """A random yard with a stack, made tiny for a render: a short lane, 192x108 images,
    a few frames."""
    for seed in range(100):
        doc = random_scene(seed, length=4.0)
        if any("on" in c for c in doc["containers"]) and len(doc["route"]) == 2:
            doc["image_scale"] = 0.1
            doc["capture"]["fps"] = 0.6
            return seed, doc
    raise AssertionError("no small draw with a stack")


def test_tiny_random_render_truth_matches_scene(tmp_path):
    seed, doc = _small_draw()
    ws = tmp_path / "ws"
    simulate(f"random:{seed}", ws, workers=1, log=lambda *a: None, scene_doc=doc)
    truth = ws / "truth"
    scene = load_scene(truth / "scene.yaml")
    assert scene.containers == parse_scene(doc, "x").containers
    cont = json.loads((truth / "containers.json").read_text())["containers"]
    assert [c["id"] for c in cont] == [c.id for c in scene.containers]
    for t, c in zip(cont, scene.containers):
        L, W, H = CONTAINER_SIZES[c.size_class]
        assert t["size_class"] == c.size_class and t["code"] == c.code
        assert t["center"] == pytest.approx([c.center[0], c.center[1], c.z0 + H / 2])
        assert min(p[2] for p in t["corners"]) == pytest.approx(c.z0, abs=1e-3)
        assert t["yaw_deg"] == pytest.approx(np.degrees(c.yaw))
    assert any(t["center"][2] > 3 for t in cont)  # the stack's upper box
    # the rig carries the drawn intrinsics, scaled to the drawn resolution
    rig = load_rig(truth / "rig.yaml")
    for name, (fx, fy, cx, cy, *k) in scene.intrinsics.items():
        cam = rig[name].camera
        assert (cam.width, cam.height) == (192, 108)
        assert cam.fx == pytest.approx(fx * 0.1) and cam.cy == pytest.approx((cy + 0.5) * 0.1 - 0.5)
        assert cam.k1 == pytest.approx(k[0])
    coco = json.loads((truth / "boxes.json").read_text())
    assert coco["annotations"] and {a["container"] for a in coco["annotations"]} <= {c.id for c in scene.containers}
    # the written scene renders the same survey again
    ws2 = tmp_path / "ws2"
    simulate(truth / "scene.yaml", ws2, workers=1, log=lambda *a: None)
    for p in sorted(q for q in ws.rglob("*") if q.is_file()):
        assert p.read_bytes() == (ws2 / p.relative_to(ws)).read_bytes(), p


def test_painted_size_codes_follow_the_markings():
    doc = {"route": [[0, 0], [1, 0]], "containers": [
        {"id": "A", "center": [0, 5], "size": "40ft"},
        {"id": "B", "center": [0, -5], "size": "20ft", "markings": {"size_code": False}},
        {"id": "C", "center": [20, 5], "size": "40ft_hc", "markings": {"size_code": "45R1", "font": "italic"}},
        {"id": "D", "on": "A", "size": "20ft", "walls": "plain", "dirt": 0}]}
    s = parse_scene(doc, "x")
    assert [c.size_type_code for c in s.containers] == [SIZE_TYPE_CODES["40ft"], None, "45R1", "22G1"]
    assert s.containers[3].z0 == pytest.approx(CONTAINER_SIZES["40ft"][2]) and s.containers[3].center == (0.0, 5.0)
    from vat.errors import VatError
    doc["containers"][2]["markings"]["size_code"] = "22G1"  # a 20 ft code on a high cube
    with pytest.raises(VatError, match="size-type code of a 40ft_hc"):
        parse_scene(doc, "x")
    doc["containers"][2]["markings"] = {"colour": "red"}
    with pytest.raises(VatError, match="unknown field 'colour'"):
        parse_scene(doc, "x")
    doc["containers"][2]["markings"] = {}
    doc["cameras"] = {"c9": [730, 730, 960, 540, 0, 0, 0, 0]}
    with pytest.raises(VatError, match="unknown camera"):
        parse_scene(doc, "x")


def test_cli_random_arguments(tmp_path, capsys):
    assert main(["simulate", "--random", "3", str(tmp_path / "a"), str(tmp_path / "b")]) == 2
    assert "give only the WORKSPACE" in capsys.readouterr().err
    assert main(["simulate", str(tmp_path / "a")]) == 2
    assert "--random SEED WORKSPACE" in capsys.readouterr().err


def test_cli_random_draws_from_the_seed(tmp_path, monkeypatch):
    import vat.simulate as sim
    calls = []
    monkeypatch.setattr(sim, "simulate", lambda where, ws, **kw: calls.append((where, ws, kw["scene_doc"])))
    assert main(["simulate", "--random", "5", str(tmp_path / "ws")]) == 0
    (where, ws, doc), = calls
    assert where == "random:5" and str(ws) == str(tmp_path / "ws") and doc == random_scene(5)
