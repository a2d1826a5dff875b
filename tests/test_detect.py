"""The detector runtime: the shipped model on a rendered survey, bad models and images,
and the YOLOv8/YOLO11 export layout."""
import json
import shutil

import cv2
import numpy as np
import pytest

from vat.config import DetectConfig
from vat.detect import SHIPPED_MODEL, Detector, detect_images, detect_workspace, nms
from vat.errors import VatError
from vat.evaluate_detections import coco_scores, evaluate_detections
from vat.survey import image_id


# ------------------------------------------------------------------ the shipped model


@pytest.fixture(scope="module")
def detected(tiny_workspace, tmp_path_factory):
    ws = tmp_path_factory.mktemp("det") / "ws"
    shutil.copytree(tiny_workspace / "survey", ws / "survey")
    shutil.copytree(tiny_workspace / "truth", ws / "truth")
    lines = []
    res = detect_workspace(ws, DetectConfig(), log=lines.append)
    return ws, res, lines


def test_shipped_model_finds_the_containers(detected):
    ws, res, lines = detected
    assert SHIPPED_MODEL.is_file() and SHIPPED_MODEL.stat().st_size < 30e6
    meta = Detector(DetectConfig()).meta  # stage 7: flip-averaged, multi-scale
    assert (meta.get("vat_input_size"), meta.get("vat_flip_average"), meta.get("vat_scales")) == ("448", "1", "448,384,320")
    assert res["images"] == 30 and res["detections"] > 0 and any("30/30" in line for line in lines)
    scores = evaluate_detections(ws)
    assert scores["overall"]["AP50"] >= 0.8, scores["overall"]
    assert scores["overall"]["AP"] >= 0.5, scores["overall"]


@pytest.mark.parametrize("name, meta", [
    ("container_detector_384.onnx", {"vat_input_size": "384", "vat_flip_average": "1"}),
    ("container_detector.onnx", {"vat_input_size": "320"}),
])
def test_other_shipped_models_find_the_containers(tiny_workspace, tmp_path, name, meta):
    """The other shipped models (stage 6: 384x384 flip-averaged; stage 5: 320x320, the
    default before) run through the same runtime and find the containers of a rendered
    survey."""
    model = SHIPPED_MODEL.with_name(name)
    assert model.is_file() and model.stat().st_size < 30e6
    det = Detector(DetectConfig(model=str(model)))
    assert {k: det.meta.get(k) for k in meta} == meta
    assert det.size == (int(meta["vat_input_size"]),) * 2
    ws = tmp_path / "ws"
    shutil.copytree(tiny_workspace / "survey", ws / "survey")
    shutil.copytree(tiny_workspace / "truth", ws / "truth")
    res = detect_workspace(ws, DetectConfig(model=str(model)), log=lambda *a: None)
    assert res["images"] == 30 and res["detections"] > 0
    scores = evaluate_detections(ws)
    assert scores["overall"]["AP50"] >= 0.8, scores["overall"]
    assert scores["overall"]["AP"] >= 0.5, scores["overall"]


def test_results_format(detected):
    ws, _, _ = detected
    truth = json.loads((ws / "truth" / "boxes.json").read_text())
    w = {im["id"]: (im["width"], im["height"]) for im in truth["images"]}
    for cam in ("c0", "c1", "c2", "c3", "c4"):
        rows = json.loads((ws / "detections" / f"{cam}.json").read_text())
        assert isinstance(rows, list)
        for r in rows:
            assert set(r) == {"image_id", "frame", "camera", "file_name", "bbox", "score", "category_id"}
            assert r["camera"] == cam and r["image_id"] == image_id(r["frame"], cam) and r["category_id"] == 1
            assert (ws / "survey" / r["file_name"]).is_file() and r["score"] >= 0.30
            x, y, bw, bh = r["bbox"]
            W, H = w[r["image_id"]]
            assert 0 <= x and 0 <= y and bw > 0 and bh > 0 and x + bw <= W + 0.01 and y + bh <= H + 0.01


def test_undistorted_mode_keeps_both_boxes(tiny_workspace, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(tiny_workspace / "survey", ws / "survey")
    # Three frames are enough here.
    lines = (ws / "survey" / "frames.csv").read_text().splitlines()
    (ws / "survey" / "frames.csv").write_text("\n".join(lines[:4]) + "\n")
    detect_workspace(ws, DetectConfig(), log=lambda *a: None, image="undistorted")
    rows = [r for c in ("c0", "c1", "c2", "c3", "c4") for r in json.loads((ws / "detections" / f"{c}.json").read_text())]
    assert rows and all("bbox_undistorted" in r and len(r["bbox"]) == 4 for r in rows)
    with pytest.raises(VatError, match="detect.image"):
        detect_workspace(ws, DetectConfig(), log=lambda *a: None, image="sideways")


def test_detect_images_folder(tiny_workspace, tmp_path):
    src = sorted((tiny_workspace / "survey" / "images" / "c1").glob("*.jpg"))[:3]
    d = tmp_path / "imgs"
    d.mkdir()
    for i, p in enumerate(src):
        shutil.copy(p, d / f"img{i}.jpg")
    cv2.imwrite(str(d / "gray.png"), cv2.cvtColor(cv2.imread(str(src[0])), cv2.COLOR_BGR2GRAY))
    (d / "notes.txt").write_text("not an image, not looked at")
    out = tmp_path / "res.json"
    res = detect_images(d, out, DetectConfig(), log=lambda *a: None)
    rows = json.loads(out.read_text())
    assert res["images"] == 4
    assert {r["file_name"] for r in rows} <= {"img0.jpg", "img1.jpg", "img2.jpg", "gray.png"}
    assert all(set(r) == {"image_id", "file_name", "bbox", "score", "category_id"} for r in rows)


# ------------------------------------------------------------------ bad input


def test_missing_and_corrupt_models(tmp_path):
    with pytest.raises(VatError, match="not found"):
        Detector(DetectConfig(model=str(tmp_path / "nope.onnx")))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07garbage, not protobuf" * 50)
    with pytest.raises(VatError, match="bad.onnx.*not a loadable ONNX model"):
        Detector(DetectConfig(model=str(bad)))
    empty = tmp_path / "empty.onnx"
    empty.write_bytes(b"")
    with pytest.raises(VatError, match="empty.onnx"):
        Detector(DetectConfig(model=str(empty)))


def test_bad_images(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    with pytest.raises(VatError, match="no images"):
        detect_images(d, tmp_path / "o.json", DetectConfig(), log=lambda *a: None)
    (d / "broken.jpg").write_bytes(b"\xff\xd8\xff not really a jpeg")
    with pytest.raises(VatError, match="broken.jpg.*(cannot be read|truncated JPEG)"):
        detect_images(d, tmp_path / "o.json", DetectConfig(), log=lambda *a: None)
    with pytest.raises(VatError, match="image folder not found"):
        detect_images(tmp_path / "nowhere", tmp_path / "o.json", DetectConfig(), log=lambda *a: None)
    det = Detector(DetectConfig())
    with pytest.raises(VatError, match="not an image"):
        det(np.zeros((0, 0, 3), np.uint8))
    with pytest.raises(VatError, match="float64|8-bit"):
        det(np.zeros((20, 20, 3), np.float64))


def test_survey_with_unreadable_image(tiny_workspace, tmp_path):
    ws = tmp_path / "ws"
    shutil.copytree(tiny_workspace / "survey", ws / "survey")
    (ws / "survey" / "images" / "c0" / "000001.jpg").write_bytes(b"junk")
    with pytest.raises(VatError, match="000001.jpg"):
        detect_workspace(ws, DetectConfig(), log=lambda *a: None)


def test_nms():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30]], np.float32)
    keep = nms(boxes, np.array([0.5, 0.9, 0.7], np.float32), 0.5)
    assert keep.tolist() == [1, 2]


# ------------------------------------------------------------------ YOLO export layout

def _const_model(path, out: np.ndarray, names=None, input_shape=(1, 3, "h", "w"), meta=None):
    """An ONNX model whose output is the fixed tensor ``out`` (plus 0 * mean(images), so it
    depends on its input).  Built with ``onnx`` (a dev extra); only the tests that build
    models need it."""
    onnx = pytest.importorskip("onnx", reason="onnx (a dev extra) builds the test models")
    from onnx import TensorProto, helper, numpy_helper
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0),
        helper.make_node("Constant", [], ["zero"], value=numpy_helper.from_array(np.array(0, np.float32))),
        helper.make_node("Mul", ["m", "zero"], ["z"]),
        helper.make_node("Constant", [], ["c"], value=numpy_helper.from_array(out.astype(np.float32))),
        helper.make_node("Add", ["c", "z"], ["output0"]),
    ]
    g = helper.make_graph(nodes, "yolo_like", [helper.make_tensor_value_info("images", TensorProto.FLOAT, list(input_shape))],
                          [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(out.shape))])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    for k, v in (meta or ({"names": repr(names)} if names else {})).items():
        e = m.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(m, str(path))
    return path


def _yolo_tensor():
    # Input pixels (640 x 640 letterbox).  Rows: cx, cy, w, h, then scores of truck, container, ship.
    cols = [
        [320, 320, 100, 50, 0.01, 0.90, 0.0],   # container
        [322, 321, 100, 52, 0.01, 0.80, 0.0],   # the same, weaker: NMS removes it
        [100, 200, 60, 40, 0.95, 0.10, 0.0],    # a truck
        [500, 400, 80, 80, 0.00, 0.35, 0.0],    # a weak container, above 0.30
        [200, 450, 80, 80, 0.00, 0.25, 0.0],    # below the threshold
    ]
    cols += [[0, 0, 1, 1, 0, 0, 0]] * 7  # empty anchors: real exports have far more anchors than rows
    return np.array(cols, np.float32).T[None]  # (1, 7, 12)


@pytest.mark.parametrize("transposed", [False, True])
def test_yolo_layout_decoded(tmp_path, transposed):
    out = _yolo_tensor()
    if transposed:
        out = out.transpose(0, 2, 1).copy()  # (1, N, 4 + nc)
    model = _const_model(tmp_path / "yolo.onnx", out, names={0: "truck", 1: "container", 2: "ship"})
    det = Detector(DetectConfig(model=str(model)))
    img = np.full((720, 1280, 3), 90, np.uint8)  # letterbox: scale 0.5, 140 px grey above and below
    boxes, scores = det(img)
    assert np.allclose(scores, [0.90, 0.35], atol=1e-6)
    # (320, 320, 100, 50) in the letterbox -> centre (640, 360), size (200, 100) in the image.
    assert np.allclose(boxes[0], [540, 310, 740, 410], atol=0.01)
    assert np.allclose(boxes[1], [920, 440, 1080, 600], atol=0.01)


def test_yolo_class_from_config_or_error(tmp_path):
    model = _const_model(tmp_path / "yolo_nonames.onnx", _yolo_tensor())
    with pytest.raises(VatError, match="container_class"):
        Detector(DetectConfig(model=str(model)))(np.zeros((64, 64, 3), np.uint8))
    cfg = DetectConfig(model=str(model))
    cfg.container_class = 0  # the config value, when set, wins: class 0 is "truck" here
    boxes, scores = Detector(cfg)(np.full((720, 1280, 3), 90, np.uint8))
    assert np.allclose(scores, [0.95]) and np.allclose(boxes[0], [140, 80, 260, 160], atol=0.01)
    cfg.container_class = 7
    with pytest.raises(VatError, match="outside"):
        Detector(cfg)(np.zeros((64, 64, 3), np.uint8))


def test_fixed_input_size_is_used(tmp_path):
    out = np.array([[160, 160, 64, 32, 0.9]] + [[0, 0, 1, 1, 0]] * 9, np.float32).T[None]  # one class, 320 x 320
    model = _const_model(tmp_path / "fixed.onnx", out, input_shape=(1, 3, 320, 320))
    det = Detector(DetectConfig(model=str(model)))
    assert det.size == (320, 320)
    boxes, scores = det(np.full((640, 640, 3), 90, np.uint8))
    assert np.allclose(boxes[0], [256, 288, 384, 352], atol=0.01)


def test_fixed_wide_input_fills_with_a_ring_frame(tmp_path):
    """A model exported at a wide input (``--size 576x320``) takes a 1920x1080 frame nearly
    whole (scale 320 / 1080, grey bands of 3 and 4 px at the sides), where a square input
    spends 44 % of its pixels on bands above and below."""
    out = np.array([[288, 160, 60, 30, 0.9]] + [[0, 0, 1, 1, 0]] * 9, np.float32).T[None]
    model = _const_model(tmp_path / "wide.onnx", out, input_shape=(1, 3, 320, 576))
    det = Detector(DetectConfig(model=str(model)))
    assert det.size == (320, 576)
    blob, r, pad = det.letterbox(np.full((1080, 1920, 3), 90, np.uint8))
    assert blob.shape == (1, 3, 320, 576) and pad == (3, 0) and abs(r - 320 / 1080) < 1e-9
    boxes, _ = det(np.full((1080, 1920, 3), 90, np.uint8))
    assert np.allclose(boxes[0], (np.array([258, 145, 318, 175]) - [3, 0, 3, 0]) * 1080 / 320, atol=0.01)


def _dense_rows(n: int) -> np.ndarray:
    """n one-class YOLO rows (cx, cy, w, h, score): a grid of 40 px boxes in a 640 x 640
    letterbox, far apart, scores falling from 0.99 to 0.5, and a strongest box (score 1.0)
    at the centre first."""
    rows = np.zeros((n, 5), np.float32)
    rows[:, 0] = 20 + 40 * (np.arange(n) % 100)
    rows[:, 1] = 20 + 40 * (np.arange(n) // 100) % 640
    rows[:, 2:4] = 20
    rows[:, 4] = np.linspace(0.99, 0.5, n)
    rows[0] = [320, 320, 100, 50, 1.0]
    return rows


def test_more_candidates_than_go_into_nms_keep_the_letterbox_offset(tmp_path):
    """A model with more boxes above the threshold than ``MAX_CANDIDATES`` (a dense every-cell
    export, a YOLO export on a busy photo): the best go into NMS and the boxes come back to
    the image through the letterbox as any other's."""
    from vat.detect import MAX_CANDIDATES
    rows = _dense_rows(MAX_CANDIDATES + 500)
    model = _const_model(tmp_path / "dense.onnx", rows.T[None])
    boxes, scores = Detector(DetectConfig(model=str(model)))(np.full((720, 1280, 3), 90, np.uint8))
    assert scores[0] == pytest.approx(1.0) and np.allclose(boxes[0], [540, 310, 740, 410], atol=0.01)


def test_wrong_shaped_models(tmp_path):
    model = _const_model(tmp_path / "rank2.onnx", np.zeros((5, 10), np.float32))
    with pytest.raises(VatError, match="rank2.onnx.*rank 3"):
        Detector(DetectConfig(model=str(model)))
    model = _const_model(tmp_path / "thin.onnx", np.zeros((1, 3, 10), np.float32))
    with pytest.raises(VatError, match="thin.onnx.*fewer than 4 box"):
        Detector(DetectConfig(model=str(model)))(np.zeros((64, 64, 3), np.uint8))
    model = _const_model(tmp_path / "flat.onnx", np.zeros((1, 5, 10), np.float32), input_shape=(1, 100))
    with pytest.raises(VatError, match="flat.onnx.*image input"):
        Detector(DetectConfig(model=str(model)))
    model = _const_model(tmp_path / "gray.onnx", np.zeros((1, 5, 10), np.float32), input_shape=(1, 1, 64, 64))
    with pytest.raises(VatError, match="channels"):
        Detector(DetectConfig(model=str(model)))


def test_coco_scores_perfect_and_empty():
    truth = {"images": [{"id": 1, "width": 100, "height": 100}],
             "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [10, 10, 40, 30]}]}
    perfect = coco_scores(truth, [{"image_id": 1, "bbox": [10, 10, 40, 30], "score": 0.9, "category_id": 1}])
    assert perfect["AP"] == pytest.approx(1.0) and perfect["AP50"] == pytest.approx(1.0)
    assert coco_scores(truth, [])["AP"] == 0.0


# ------------------------------------------------------------------ tiles (detect.tiles)


def test_tile_windows_cover_the_image_and_overlap_by_a_quarter_of_a_tile():
    from vat.detect.detector import TILE_OVERLAP, tile_windows
    for w, h, grids in ((1000, 600, [2]), (500, 375, [2, 3]), (1920, 1080, [3])):
        tiles = tile_windows(w, h, grids)
        assert len(tiles) == sum(n * n for n in grids)
        start = 0
        for n in grids:
            grid = tiles[start:start + n * n]
            start += n * n
            cover = np.zeros((h, w), bool)
            for x0, y0, x1, y1 in grid:
                assert 0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h
                cover[y0:y1, x0:x1] = True
            assert cover.all()
            (ax0, _, ax1, _), (bx0, _, _, _) = grid[0], grid[1]  # neighbours along a row
            assert (ax1 - bx0) / (ax1 - ax0) == pytest.approx(TILE_OVERLAP, abs=0.01)
    assert tile_windows(3, 3, [8]) == []  # no tile under 2 px


def test_tiles_add_each_tiles_boxes_less_those_an_inner_edge_cuts(tmp_path):
    """A model that sees the same two things in whatever it is given (a box at its input's
    centre, one at its left edge): with ``tiles: [2]`` the whole image's two boxes come back
    as without tiles, each tile adds its centre box, and a tile's left-edge box is kept only
    where that edge is the image's own."""
    from vat.detect.detector import tile_windows
    out = np.array([[160, 160, 64, 32, 0.9], [20, 160, 40, 40, 0.8]] + [[0, 0, 1, 1, 0]] * 8, np.float32).T[None]
    model = _const_model(tmp_path / "fixed.onnx", out, input_shape=(1, 3, 320, 320))
    img = np.full((640, 640, 3), 90, np.uint8)  # the whole image at scale 0.5, no grey bands
    whole_boxes, whole_scores = Detector(DetectConfig(model=str(model)))(img)
    assert np.allclose(whole_boxes, [[256, 288, 384, 352], [0, 280, 80, 360]], atol=0.01)
    boxes, scores = Detector(DetectConfig(model=str(model), tiles=[2]))(img)
    want = [[256, 288, 384, 352], [0, 280, 80, 360]]
    for x0, y0, x1, y1 in tile_windows(640, 640, [2]):
        r = 320 / max(x1 - x0, y1 - y0)  # each tile letterboxed as a whole image is
        left, top = round((320 - (x1 - x0) * r) / 2 - 0.1), round((320 - (y1 - y0) * r) / 2 - 0.1)
        want.append([x0 + (128 - left) / r, y0 + (144 - top) / r, x0 + (192 - left) / r, y0 + (176 - top) / r])
        if x0 == 0:
            want.append([x0, y0 + (140 - top) / r, x0 + (40 - left) / r, y0 + (180 - top) / r])
    assert len(boxes) == len(want) == 8
    for b in want:
        assert np.abs(boxes - np.array(b, np.float32)).max(axis=1).min() < 1.0, b
    assert sorted(scores.tolist(), reverse=True) == scores.tolist()


@pytest.mark.parametrize("tiles", [[1], [9], [2.5], [True], "2", 3])
def test_bad_tiles_are_named_before_the_model_loads(tiles, tmp_path):
    with pytest.raises(VatError, match="detect.tiles"):
        Detector(DetectConfig(model=str(tmp_path / "missing.onnx"), tiles=tiles))


def test_tiles_from_the_command_line_are_a_list():
    from vat.config import load_config
    assert load_config(None, ["detect.tiles=[2, 3]"]).detect.tiles == [2, 3]
    with pytest.raises(VatError, match="detect.tiles"):
        load_config(None, ["detect.tiles=2"])


def test_tiles_send_only_the_best_candidates_of_all_passes_into_nms(tmp_path, monkeypatch):
    """Five passes of a dense model, each with more candidates than ``MAX_CANDIDATES``: the
    best ``MAX_CANDIDATES`` of them all go into one NMS, and the strongest boxes come back
    first, the whole image's among them where its pass put it."""
    import vat.detect.detector as detector
    from vat.detect import MAX_CANDIDATES
    from vat.detect.detector import MAX_DETECTIONS
    sizes = []

    def counting_nms(boxes, scores, iou):
        sizes.append(len(scores))
        return nms(boxes, scores, iou)
    monkeypatch.setattr(detector, "nms", counting_nms)
    rows = _dense_rows(MAX_CANDIDATES + 500)
    model = _const_model(tmp_path / "dense.onnx", rows.T[None], input_shape=(1, 3, 640, 640))
    boxes, scores = Detector(DetectConfig(model=str(model), tiles=[2]))(np.full((640, 640, 3), 90, np.uint8))
    assert sizes == [MAX_CANDIDATES]
    assert 0 < len(scores) <= MAX_DETECTIONS and sorted(scores.tolist(), reverse=True) == scores.tolist()
    top = boxes[np.isclose(scores, 1.0)]
    assert len(top) == 5  # the centre box of the whole image and of each tile
    assert np.abs(top - np.array([270, 295, 370, 345], np.float32)).max(axis=1).min() < 0.01
