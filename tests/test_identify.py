"""Identification on a simulated survey: tags placed in the vision frame, codes read."""
import json

import numpy as np
import pytest
import yaml

from vat.identify import identify_workspace
from vat.simulate import simulate

SCENE = {
    "name": "identify_test", "seed": 5, "weather": "overcast", "image_scale": 0.6,
    "capture": {"fps": 1.7, "drop_prob": 0.0}, "robot": {"speed": 0.8},
    "route": [[0, 0], [1.6, 0]],
    "containers": [{"id": "B1", "size": "20ft", "color": "blue", "center": [1.5, 4.7], "yaw_deg": 0,
                    "code": "MSKU9070323", "tag": {"id": 7, "face": "right", "height": 1.3}}],
}


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    d = tmp_path_factory.mktemp("identify")
    scene = d / "scene.yaml"
    scene.write_text(yaml.safe_dump(SCENE))
    simulate(scene, d / "ws", log=lambda *a: None)
    return d / "ws"


def test_tag_identified_and_placed_in_vision(ws):
    out = identify_workspace(ws, tracks_dir=ws / "truth" / "mot", log=lambda *a: None)
    tagged = [t for t in out["tags"] if t["tag_id"] is not None]
    assert tagged and all(t["tag_id"] == 7 for t in tagged)
    truth = json.loads((ws / "truth" / "tags.json").read_text())["tags"][0]
    for t in tagged:
        assert np.linalg.norm(np.array(t["position"]) - truth["center"]) < 0.10, t
    doc = json.loads((ws / "tags.json").read_text())
    assert doc["tag_size"] == 0.167 and doc["detections"]
    codes = [c["code"] for c in out["codes"] if c["code"]]
    assert codes and set(codes) == {"MSKU9070323"}


def test_ocr_stops_early_on_two_agreeing_readings(monkeypatch):
    """Each track's boxes are read biggest first; two agreeing codes end a track's
    reading, and so do two boxes that show no piece of a code; anything else reads up to
    four."""
    import vat.codes
    import vat.identify as ident
    from vat.config import IdentifyConfig
    script = {"agree": ["MSKU9070323", "MSKU9070323", "X", "X"], "piece": [None, None, "X", "X"],
              "differ": ["MSKU9070323", "CSQU3054383", "MSKU9070323", None],
              "one": [None, "MSKU9070323", None, None], "plain": [None, None, "X", "X"]}
    # what OCR reads in a box that holds no whole code: a code's owner prefix, or an owner's name
    texts = {"piece": ["MSKU 90"], "plain": ["TCL LINES", "22G1"]}
    calls = []

    def fake_read(img, roi, with_texts=False):
        name, k = roi.key  # which track's k-th biggest box is read
        calls.append(name)
        code = script[name][k]
        found = [{"code": code, "confidence": 0.9, "box": [10, 10, 40, 20]}] if code else []
        return found, ([code] if code else texts.get(name, []))

    class Frame:
        def __init__(self, i):
            self.index = i

    class Image:
        shape = (100, 100, 3)

    areas = {name: [(100.0 - k, k, "c0", _Box(name, k)) for k in range(5)] for name in script}
    survey = _Survey()
    survey.frames = [Frame(k) for k in range(5)]
    monkeypatch.setattr(ident, "_crop_box", lambda box, m, w, h: box)
    monkeypatch.setattr(ident, "read_image", lambda survey, frame, cam: Image())
    monkeypatch.setattr(ident, "task_survey", lambda ws: survey)
    monkeypatch.setattr(vat.codes, "read_codes", fake_read)
    readings = ident._read_track_codes(survey, "ws", areas, IdentifyConfig(), ident.Workers.here(), log=lambda *a: None)
    assert {name: calls.count(name) for name in script} == {"agree": 2, "piece": 4, "differ": 4, "one": 4, "plain": 2}
    assert [len(readings[name]) for name in script] == [2, 4, 4, 4, 2]
    # each track's readings in its boxes' order, biggest first, though a pass reads two boxes a track at once
    assert [[r[0]["code"] if r else None for r in readings[name]] for name in script] == \
        [script["agree"][:2], script["piece"], script["differ"], script["one"], script["plain"][:2]]


def test_a_piece_of_a_code_is_an_owner_prefix_or_four_serial_digits():
    from vat.codes import code_piece_in
    assert code_piece_in(["MSKU"]) and code_piece_in(["x", "msku 90"]) and code_piece_in(["3054"])
    assert code_piece_in(["TGHJ"]) and code_piece_in(["5O1S"])  # O/I/S/B read as digits in a serial
    assert not code_piece_in([]) and not code_piece_in(["TCL LINES", "22G1", "MAX GROSS", "305"])
    assert not code_piece_in(["CSQA"])  # no category letter


class _Box(tuple):
    """A track box that remembers whose k-th biggest box it is."""
    def __new__(cls, name, k):
        b = super().__new__(cls, (0, 0, 50, 50))
        b.key = (name, k)
        return b


class _Survey:
    """Just what the OCR rounds ask of a survey: the cameras' image heights."""
    class _Rig:
        class camera:
            height = 100
    cameras = {"c0": _Rig()}


def test_ocr_skips_boxes_too_small_for_a_legible_code():
    """ISO 6346 marks are at least 100 mm high, 1/26 of a container: a box shorter than 26
    times the smallest legible mark holds none, unless the image edge cuts it."""
    from vat.identify import _may_hold_code
    assert not _may_hold_code((100, 300, 400, 450), 1080, 6.0)  # 150 px tall, inside the image
    assert _may_hold_code((100, 300, 400, 460), 1080, 6.0)  # 160 px
    assert _may_hold_code((100, 0, 400, 120), 1080, 6.0)  # cut by the top edge
    assert _may_hold_code((100, 980, 400, 1080), 1080, 6.0)  # cut by the bottom edge
    assert _may_hold_code((100, 300, 400, 310), 1080, 0.0)  # 0: every box is read


def test_a_mark_counts_only_with_its_centre_in_the_track_box():
    """Tags and codes are searched in the box grown by a margin, so that one cut by the
    box edge stays whole; one whose centre lies in the margin belongs to the neighbour."""
    from vat.identify import _centre_in_box
    box = (100, 100, 300, 200)
    assert _centre_in_box([[280, 150], [320, 150], [320, 180], [280, 180]], box)  # cut by the edge, centre inside
    assert not _centre_in_box([[305, 150], [330, 150], [330, 180], [305, 180]], box)  # in the margin
    assert _centre_in_box([120, 110, 200, 130], box)  # a code's box
    assert not _centre_in_box([60, 110, 95, 130], box)


def _small_tags(n=6, px=12.0, tag=0.167):
    """Rendered tag36h11 tags spanning about ``px`` pixels, each with its true corners."""
    import cv2
    from test_tags import render_tag
    from vat.tags import tag_object_points
    K = np.array([[800.0, 0, 120], [0, 800.0, 120], [0, 0, 1]])
    out = []
    for seed in range(n):
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(np.array([0.3, 0.2, 0.0]))[0]
        T[:3, 3] = [0.01 * seed, -0.02, 800 * tag / px]
        img = cv2.GaussianBlur(render_tag(K, T, tag, (240, 240), marker_id=10), (0, 0), 0.5)
        rvec = cv2.Rodrigues(T[:3, :3])[0]
        corners = cv2.projectPoints(tag_object_points(tag), rvec, T[:3, 3], K, None)[0].reshape(-1, 2)
        out.append((cv2.cvtColor(img, cv2.COLOR_GRAY2BGR), corners))
    return out


def test_a_box_too_small_for_its_tag_is_searched_at_twice_its_size(monkeypatch):
    """A box 208 px tall: a 0.167 m tag on it spans about 12 px, under two pixels for each of
    tag36h11's eight cells, so the crop is searched at twice its size; there the tags are
    found that the crop itself misses, with their corners in the image's own pixels."""
    from vat import identify
    from vat.config import IdentifyConfig
    cfg = IdentifyConfig()
    box = (16.0, 16.0, 224.0, 224.0)
    assert identify.tag_search_scale(box, cfg.tag_size, cfg.family) == 2
    assert identify.tag_search_scale((0, 0, 400, 400), cfg.tag_size, cfg.family) == 1
    scenes = _small_tags()
    found = []
    for img, truth in scenes:
        tags = identify.tags_in_box(img, box, cfg)
        found.append(len(tags))
        for t, corners in tags:
            assert t["id"] == 10 and np.abs(corners - truth).max() < 0.5
    monkeypatch.setattr(identify, "MIN_TAG_PX_PER_CELL", 0.0)  # the crop at its own size
    native = [len(identify.tags_in_box(img, box, cfg)) for img, _ in scenes]
    assert sum(found) == len(scenes) and sum(native) < sum(found)
