"""ISO 6346 code reading (vat/codes.py): the parser on made-up OCR output, the OCR engine
offline, and the whole reader on real gate-camera photos with labels.  Also the
environment: exactly one OpenCV, the contrib build, because rapidocr's dependency on
opencv-python-headless would otherwise replace it."""
from __future__ import annotations

import glob
import importlib.metadata as md
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from vat import codes as vc
from vat.errors import VatError
from vat.iso6346 import check_digit, is_valid

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
GATE = DATA / "iso6346" / "gate-photos"
needs_gate = pytest.mark.skipif(not GATE.is_dir(), reason=f"shared data not found: {GATE}")

OPENCV_DISTS = {"opencv-python", "opencv-python-headless", "opencv-contrib-python", "opencv-contrib-python-headless"}


# ----------------------------------------------------------------------------- environment


def test_exactly_one_opencv_and_it_is_contrib():
    names = {re.sub(r"[-_.]+", "-", (d.metadata["Name"] or "").lower()) for d in md.distributions()}
    installed = sorted(names & OPENCV_DISTS)
    assert installed == ["opencv-contrib-python-headless"], f"OpenCV distributions installed: {installed}"
    # The cv2 that imports is that distribution's (a second one would overwrite cv2/).
    assert md.version("opencv-contrib-python-headless").startswith(cv2.__version__)
    files = md.files("opencv-contrib-python-headless")
    assert any(str(f).replace("\\", "/").startswith("cv2/") for f in files)


def test_opencv_has_the_contrib_features_vat_uses():
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    assert dictionary.bytesList.shape[0] == 587 and dictionary.markerSize == 6
    marker = cv2.aruco.generateImageMarker(dictionary, 5, 120, borderBits=1)
    img = np.full((200, 200), 255, np.uint8)
    img[40:160, 40:160] = marker
    _, ids, _ = cv2.aruco.ArucoDetector(dictionary).detectMarkers(img)
    assert ids is not None and ids.ravel().tolist() == [5]
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.uint8), (0, 0), 2)
    kps, desc = cv2.SIFT_create().detectAndCompute(texture, None)
    assert len(kps) > 20 and desc.shape[1] == 128
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    D = np.array([0.05, -0.01, 0.002, 0.0])
    pts = np.array([[[400.0, 300.0]], [[100.0, 50.0]]])
    norm = cv2.fisheye.undistortPoints(pts, K, D)
    back = cv2.fisheye.distortPoints(norm, K, D)
    assert np.allclose(back, pts, atol=1e-3)
    # A module that only the contrib build has.
    assert hasattr(cv2, "ximgproc")


def test_ocr_models_ship_in_the_wheel_and_load_offline(monkeypatch):
    """The engine reads its three ONNX models from rapidocr's own folder, by explicit
    path, and builds and reads with every network connection refused."""
    import socket

    import rapidocr

    root = Path(rapidocr.__file__).resolve().parent
    paths = vc._model_paths()
    assert all(p.is_file() and root in p.parents for p in paths.values())

    def no_network(*args, **kwargs):
        raise OSError("network disabled by the test")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(socket, "create_connection", no_network)
    monkeypatch.setattr(vc, "_ENGINE", None)
    engine = vc.ocr_engine()
    for stage in ("Det", "Cls", "Rec"):
        assert Path(engine.cfg[stage].model_path) == paths[stage]
    img = _painted("CSQU 305438 3")
    assert [r["code"] for r in vc.read_codes(img)] == ["CSQU3054383"]
    assert vc.ocr_engine() is engine  # reused


# ----------------------------------------------------------------------------- parser


def _line(text, x0, y0, x1, y1, score=0.99):
    return {"text": text, "score": score, "box": np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)}


def _codes(lines):
    return [c["code"] for c in vc.parse_codes(lines)]


def test_check_digits_of_the_examples():
    assert check_digit("CSQU305438") == 3
    assert is_valid("BEAU2656931") and not is_valid("WEGU6047895")


def test_one_line_with_spaces():
    assert vc.codes_in_text("CSQU 305438 3") == ["CSQU3054383"]
    assert vc.codes_in_text("no. CSQU-305438-3 22G1") == ["CSQU3054383"]
    assert _codes([_line("CSQU 305438 3", 100, 100, 600, 160)]) == ["CSQU3054383"]


def test_wrong_check_digit_rejected():
    for wrong in "0124567":
        assert vc.codes_in_text(f"CSQU 305438 {wrong}") == []
    assert vc.codes_in_text("CSQU 305438") == []  # no check digit: nothing to check
    assert vc.codes_in_text("CSQX 305438 3") == []  # category must be U, J or Z


def test_split_across_boxes():
    # Owner, serial and a boxed check digit read as three words of one row.
    row = [_line("TRHU", 932, 572, 1060, 660), _line("170036", 1100, 574, 1330, 660), _line("9", 1370, 575, 1410, 655)]
    assert _codes(row) == ["TRHU1700369"]
    # Owner over serial + check digit (two lines).
    two = [_line("PCIU", 795, 186, 965, 264), _line("274312 9", 785, 265, 1129, 344)]
    assert _codes(two) == ["PCIU2743129"]
    # A vertical column: owner above serial above check digit.
    col = [_line("SEGU", 886, 9, 989, 240), _line("604789", 886, 250, 989, 640), _line("5", 890, 650, 985, 700)]
    assert _codes(col) == ["SEGU6047895"]
    # Given in any order.
    assert _codes(row[::-1]) == ["TRHU1700369"]


def test_far_apart_boxes_are_not_joined():
    far = [_line("TRHU", 100, 100, 228, 188), _line("1700369", 900, 100, 1200, 188)]
    assert _codes(far) == []
    left_of = [_line("1700369", 100, 100, 400, 188), _line("TRHU", 420, 100, 548, 188)]
    assert _codes(left_of) == []


def test_confusions_corrected_in_the_right_positions_only_if_valid():
    assert vc.codes_in_text("C5QU 3O5438 3") == ["CSQU3054383"]  # 5->S (owner), O->0 (serial)
    assert vc.codes_in_text("X1NU1577214") == ["XINU1577214"]  # 1->I in the owner code
    assert vc.codes_in_text("8EAU 2656931") == ["BEAU2656931"]  # 8->B
    assert vc.codes_in_text("BEAU 265693 I") == ["BEAU2656931"]  # I->1 as check digit
    assert vc.codes_in_text("PC!U 274312 9") == ["PCIU2743129"]  # ! for I
    assert vc.codes_in_text("BEAU 257687⑧") == ["BEAU2576878"]  # a boxed digit read circled
    # A correction that does not give a valid code is not accepted ...
    assert vc.codes_in_text("CSQU 3054B8 3") == []
    # ... and characters outside the four pairs are never changed.
    assert vc.codes_in_text("CSQU 3Z5438 3") == []
    assert vc.codes_in_text("PSIU 274312 9") == []


def test_each_code_once_best_first():
    lines = [_line("CSQU 305438 3", 0, 0, 500, 60, 0.9), _line("CSQU3054383", 0, 600, 500, 660, 0.99),
             _line("BEAU 265693 1", 0, 300, 500, 360, 0.95)]
    got = vc.parse_codes(lines)
    assert [c["code"] for c in got] == ["CSQU3054383", "BEAU2656931"]
    assert got[0]["confidence"] == 0.99 and got[0]["box"] == [0.0, 600.0, 500.0, 660.0]


def test_vote_codes():
    frames = [[{"code": "CSQU3054383", "confidence": 0.9}],
              [{"code": "CSQU3054388", "confidence": 1.0}],  # invalid: ignored
              [{"code": "BEAU2656931", "confidence": 0.6}, {"code": "CSQU3054383", "confidence": 0.5}],
              []]
    assert vc.vote_codes(frames) == "CSQU3054383"
    assert vc.vote_codes(["BEAU 265693 1", "CSQU3054383", "BEAU2656931"]) == "BEAU2656931"
    assert vc.vote_codes([]) is None and vc.vote_codes([[], []]) is None
    assert vc.vote_codes(["CSQU3054383"], min_votes=2) is None


# ----------------------------------------------------------------------------- reader


def _painted(text, size=(300, 900), at=(40, 150)):
    img = np.full((*size, 3), (120, 60, 20), np.uint8)  # container blue
    cv2.putText(img, text, at, cv2.FONT_HERSHEY_SIMPLEX, 2.5, (255, 255, 255), 6, cv2.LINE_AA)
    return img


def test_read_codes_roi_and_boxes():
    img = np.full((600, 1400, 3), (120, 60, 20), np.uint8)
    img[250:550, 450:1350] = _painted("CSQU 305438 3")
    full = vc.read_codes(img)
    assert [c["code"] for c in full] == ["CSQU3054383"]
    x0, y0, x1, y1 = full[0]["box"]
    assert 450 < x0 < 560 and 300 < y0 < 420 and x1 < 1150 and y1 < 430
    roi = vc.read_codes(img, roi=(400, 200, 1400, 600))
    assert [c["code"] for c in roi] == ["CSQU3054383"]
    assert np.allclose(roi[0]["box"], full[0]["box"], atol=4)
    assert vc.read_codes(img, roi=(0, 0, 400, 200)) == []
    assert vc.read_codes(img, roi=(5000, 5000, 6000, 6000)) == []
    assert vc.read_codes(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), roi=(400, 200, 1400, 600))[0]["code"] == "CSQU3054383"
    assert vc.read_codes(_painted("CSQU 305438 4")) == []  # wrong check digit


def test_codes_on_images(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    cv2.imwrite(str(d / "door.png"), _painted("BEAU 265693 1"))
    cv2.imwrite(str(d / "blank.jpg"), np.full((100, 100, 3), 90, np.uint8))
    out = tmp_path / "codes.json"
    doc = vc.codes_on_images(d, out)
    assert json.loads(out.read_text()) == json.loads(json.dumps(doc))
    assert [(im["file_name"], [c["code"] for c in im["codes"]]) for im in doc["images"]] == \
        [("blank.jpg", []), ("door.png", ["BEAU2656931"])]
    assert doc["images"][1]["width"] == 900 and "rapidocr" in doc["ocr"]
    with pytest.raises(VatError, match="no images"):
        vc.codes_on_images(_mkdir(tmp_path / "empty"), out)
    (d / "bad.png").write_bytes(b"not a png")
    with pytest.raises(VatError, match="bad.png"):
        vc.codes_on_images(d, tmp_path / "x.json")
    assert not (tmp_path / "x.json").exists()


def _mkdir(p: Path) -> Path:
    p.mkdir()
    return p


def test_erase_overlay_removes_cyan_drawings_only():
    img = _painted("CSQU 305438 3")
    drawn = img.copy()
    cv2.rectangle(drawn, (30, 80), (620, 170), (245, 246, 18), 3)  # the gate system's cyan
    cv2.putText(drawn, "CSQU3054383", (30, 70), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (245, 246, 18), 2)
    clean = vc.erase_overlay(drawn)
    hsv = cv2.cvtColor(clean, cv2.COLOR_BGR2HSV)
    assert cv2.inRange(hsv, (80, 120, 150), (100, 255, 255)).sum() == 0
    # The white paint and the blue are left as they were.
    untouched = np.abs(clean.astype(int) - img.astype(int)).max(axis=2) < 3
    assert untouched.mean() > 0.9


# ----------------------------------------------------------------------------- gate photos


def _gate_truth(jpg: Path):
    """The view's code: the class-0 label, else the class-1 owner joined with the class -1
    serial (a letter O there read as 0); label lines may run together."""
    toks = re.findall(r"(-?\d+)\s+(\S+)\s+\d+\s+\d+\s+\d+\s+\d+", jpg.with_suffix(".txt").read_text())
    for c, t in toks:
        if c == "0":
            return t
    owners = [t for c, t in toks if c == "1" and re.fullmatch(r"[A-Z]{3}[UJZ]", t)]
    serials = [t.replace("O", "0") for c, t in toks if c == "-1" and re.fullmatch(r"[0-9O]{7}", t)]
    return next((o + s for o in owners for s in serials if is_valid(o + s)), None)


# Two labels contradict the photos (see docs/identification.md): what is painted counts.
LABEL_FIXES = {"1-125722001-OCR-LB-C02.jpg": "SEGU6047895",  # labelled WEGU6047895: fails its check digit
               "1-142900001-OCR-LF-C01.jpg": "HALU2089976"}  # serial labelled U089976


@needs_gate
def test_gate_photos_codes_read_exactly_and_no_wrong_code_accepted():
    """25 gate-camera views of 6 containers (1920x1080, another system's cyan overlay
    erased first).  Measured: 25 of 25 read exactly (23 without the second look), no
    wrong code.  Asserted: at least 24 of 25 (96 %; one view of slack because boxed
    check digits sit at the edge of what the OCR detector finds, and onnxruntime's
    kernels differ slightly between CPUs), and no accepted code that is not on one of
    the passage's containers."""
    views = sorted(Path(p) for p in glob.glob(str(GATE / "*" / "*.jpg")))
    assert len(views) == 25
    truth = {v: LABEL_FIXES.get(v.name) or _gate_truth(v) for v in views}
    assert all(is_valid(t) for t in truth.values())
    passage = {}
    for v, t in truth.items():
        passage.setdefault(v.parent.name, set()).add(t)
    exact, wrong = 0, []
    for v in views:
        got = [r["code"] for r in vc.read_codes(vc.erase_overlay(cv2.imread(str(v))))]
        assert all(is_valid(g) for g in got)
        exact += truth[v] in got
        wrong += [(v.name, g) for g in got if g not in passage[v.parent.name]]
    assert wrong == []
    assert exact >= 24, f"{exact} of 25 codes read exactly"


def test_size_type_codes_read_whole_lines_only():
    from vat.codes import _attach_size_types, size_class_of, size_type_of
    assert size_type_of("42G1") == "42G1" and size_type_of("45 G1") == "45G1"
    assert size_type_of("2201") == "22G1"  # OCR's 0 for the group letter G
    assert size_type_of("TARE 2200 KG") is None and size_type_of("22G") is None and size_type_of("4711") is None
    assert [size_class_of(t) for t in ("22G1", "42G1", "45G1", "25G1", "L5G1", None)] == \
        ["20ft", "40ft", "40ft_hc", "20ft_hc", None, None]
    codes = [{"code": "MAEU1395957", "box": [100, 100, 300, 140]}, {"code": "CSQU1475146", "box": [600, 100, 800, 140]}]
    lines = [{"text": "42G1", "score": 0.9, "box": [[120, 160], [200, 160], [200, 190], [120, 190]]},  # under the first
             {"text": "22G1", "score": 0.9, "box": [[620, 400], [700, 400], [700, 430], [620, 430]]}]  # far below the second
    _attach_size_types(codes, lines)
    assert codes[0]["size_type"] == "42G1" and codes[1]["size_type"] is None
