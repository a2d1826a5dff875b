"""The survey loader refuses bad input with one clear line naming the file and field."""
import csv
import shutil
import subprocess
import sys

import numpy as np
import pytest
import yaml

from vat.errors import VatError
from vat.survey import load_survey, write_frames


@pytest.fixture
def ws(tiny_workspace, tmp_path):
    dst = tmp_path / "ws"
    shutil.copytree(tiny_workspace / "survey", dst / "survey")
    return dst


def edit_frames(ws, fn):
    p = ws / "survey" / "frames.csv"
    rows = list(csv.reader(open(p)))
    fn(rows)
    with open(p, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)


def edit_rig(ws, fn):
    p = ws / "survey" / "rig.yaml"
    doc = yaml.safe_load(p.read_text())
    fn(doc)
    p.write_text(yaml.safe_dump(doc))


def expect_error(ws, *fragments):
    with pytest.raises(VatError) as e:
        load_survey(ws)
    msg = str(e.value)
    assert "\n" not in msg
    for f in fragments:
        assert f in msg, msg
    return msg


def test_good_survey_loads(tiny_workspace):
    s = load_survey(tiny_workspace)
    assert list(s.cameras) == ["c0", "c1", "c2", "c3", "c4"]
    assert len(s.frames) == 6 and s.n_images == 30
    for f in s.frames:
        assert np.allclose(f.T_vision_body[:3, :3].T @ f.T_vision_body[:3, :3], np.eye(3), atol=1e-9)


def test_round_trip_frames(tiny_workspace, tmp_path):
    s = load_survey(tiny_workspace)
    write_frames(tmp_path / "frames.csv", s.frames)
    again = (tmp_path / "frames.csv").read_text()
    assert again == (tiny_workspace / "survey" / "frames.csv").read_text()


def test_missing_image(ws):
    (ws / "survey" / "images" / "c3" / "000002.jpg").unlink()
    expect_error(ws, "frames.csv", "frame 2", "'c3'", "not found")


def test_unreadable_image(ws):
    (ws / "survey" / "images" / "c1" / "000004.jpg").write_bytes(b"not a jpeg")
    expect_error(ws, "frame 4", "'c1'", "cannot be read")


def test_wrong_image_size(ws):
    import cv2
    cv2.imwrite(str(ws / "survey" / "images" / "c0" / "000001.jpg"), np.zeros((100, 200, 3), np.uint8))
    expect_error(ws, "frame 1", "'c0'", "200x100", "480x270")


def test_missing_camera_image_is_allowed(ws):
    def drop(rows):
        rows[3][rows[0].index("c4")] = ""
    edit_frames(ws, drop)
    s = load_survey(ws)
    assert "c4" not in s.frames[2].images and s.n_images == 29


def test_missing_pose(ws):
    edit_frames(ws, lambda rows: rows[2].__setitem__(rows[0].index("tx"), ""))
    expect_error(ws, "line 3", "frame 1", "'tx'", "missing")


def test_non_finite_pose(ws):
    edit_frames(ws, lambda rows: rows[4].__setitem__(rows[0].index("ty"), "nan"))
    expect_error(ws, "frame 3", "'ty'", "non-finite")


def test_rotation_not_a_rotation(ws):
    edit_frames(ws, lambda rows: rows[2].__setitem__(rows[0].index("qw"), "3.0"))
    expect_error(ws, "frame 1", "not a rotation")


def test_timestamps_not_increasing(ws):
    def swap(rows):
        c = rows[0].index("timestamp")
        rows[3][c] = rows[2][c]
    edit_frames(ws, swap)
    expect_error(ws, "frame 2", "'timestamp'", "does not increase")


def test_unknown_camera_column(ws):
    def rename(rows):
        rows[0][rows[0].index("c4")] = "c9"
    edit_frames(ws, rename)
    expect_error(ws, "header", "unknown camera column 'c9'")


def test_unknown_camera_in_rig(ws):
    edit_rig(ws, lambda d: d["cameras"][1].__setitem__("name", "front_left"))
    expect_error(ws, "rig.yaml", "cameras[1]", "unknown camera 'front_left'")


@pytest.mark.parametrize("params, fragment", [
    ([-10, 180, 240, 135, 0, 0, 0, 0], "focal lengths must be positive"),
    ([180, 180, 900, 135, 0, 0, 0, 0], "principal point"),
    ([180, 180, 240, 135, 0, 0, 0], "list of 8 numbers"),
    ([180, 180, 240, 135, -3.0, 0, 0, 0], "fold the image"),
    ([180, "x", 240, 135, 0, 0, 0, 0], "must be numbers"),
])
def test_bad_intrinsics(ws, params, fragment):
    edit_rig(ws, lambda d: d["cameras"][2].__setitem__("params", params))
    expect_error(ws, "rig.yaml", "camera c2", "params", fragment)


def test_bad_camera_rotation(ws):
    edit_rig(ws, lambda d: d["cameras"][0]["T_body_camera"].__setitem__("rotation", [1, 1, 0, 0]))
    expect_error(ws, "camera c0", "T_body_camera.rotation", "not a rotation")


def test_pose_sigma_declared_absent_and_bad(ws):
    from vat.config import ReconstructConfig
    from vat.reconstruct import AUTO_REFINE, resolve_ba_refine
    s = load_survey(ws)
    assert s.pose_sigma_m is None  # a robot survey: odometry, so auto refines
    assert resolve_ba_refine(ReconstructConfig(ba_refine="auto"), s) == (AUTO_REFINE, ReconstructConfig().ba_prior_sigma_m)
    edit_rig(ws, lambda d: d.__setitem__("pose_sigma_m", 0))
    s = load_survey(ws)
    assert s.pose_sigma_m == 0.0  # exact poses: auto keeps everything fixed
    assert resolve_ba_refine(ReconstructConfig(ba_refine="auto"), s) == ("points", ReconstructConfig().ba_prior_sigma_m)
    edit_rig(ws, lambda d: d.__setitem__("pose_sigma_m", 0.2))
    assert resolve_ba_refine(ReconstructConfig(ba_refine="auto"), load_survey(ws)) == (AUTO_REFINE, 0.2)
    assert resolve_ba_refine(ReconstructConfig(ba_refine="rig"), load_survey(ws)) == ("rig", 0.2)
    for bad in (-0.1, "loose", True):
        edit_rig(ws, lambda d: d.__setitem__("pose_sigma_m", bad))
        expect_error(ws, "rig.yaml", "pose_sigma_m", ">= 0")


def test_empty_survey(ws):
    p = ws / "survey" / "frames.csv"
    p.write_text(p.read_text().splitlines()[0] + "\n")
    expect_error(ws, "frames.csv", "empty survey")


def test_no_survey_folder(tmp_path):
    with pytest.raises(VatError, match="no survey folder"):
        load_survey(tmp_path)


def test_cli_prints_one_line_and_no_traceback(ws):
    (ws / "survey" / "images" / "c3" / "000002.jpg").unlink()
    r = subprocess.run([sys.executable, "-m", "vat.cli", "check", str(ws)], capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vat: error: ") and "000002.jpg" in lines[0]


def _first_image(ws):
    rows = list(csv.reader(open(ws / "survey" / "frames.csv")))
    return rows, rows[0].index("c2")


def test_spreadsheet_byte_order_mark_is_accepted(ws):
    p = ws / "survey" / "frames.csv"
    p.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    assert len(load_survey(ws).frames) == 6


def test_frames_not_utf8(ws):
    p = ws / "survey" / "frames.csv"
    p.write_bytes(p.read_bytes().replace(b"images/c0/000000", b"images/c0/\xff\xfe0000"))
    expect_error(ws, "frames.csv", "not UTF-8")


@pytest.mark.parametrize("cell", ["../../outside.jpg", "/etc/hostname"])
def test_image_paths_must_stay_in_the_survey(ws, cell):
    edit_frames(ws, lambda rows: rows[1].__setitem__(rows[0].index("c2"), cell))
    expect_error(ws, "line 2", "field 'c2'", "leaves the survey folder")
    edit_rig(ws, lambda doc: doc.__setitem__("allow_outside_images", True))
    expect_error(ws, "field 'c2'", "not found" if cell.startswith("..") else "")


def test_image_link_out_of_the_survey(ws, tmp_path):
    rows, c = _first_image(ws)
    img = ws / "survey" / rows[1][c]
    outside = tmp_path / "elsewhere.jpg"
    shutil.move(img, outside)
    img.symlink_to(outside)
    expect_error(ws, "field 'c2'", "outside the survey folder")
    edit_rig(ws, lambda doc: doc.__setitem__("allow_outside_images", True))
    assert load_survey(ws).n_images == 30


def test_image_that_is_a_folder(ws):
    rows, c = _first_image(ws)
    img = ws / "survey" / rows[1][c]
    img.unlink()
    img.mkdir()
    expect_error(ws, "field 'c2'", "is a folder")


def test_decompression_bomb_header_is_refused_without_decoding(ws):
    rows, c = _first_image(ws)
    img = ws / "survey" / rows[1][c]
    # a PNG whose header claims 30000 x 30000 pixels (a few dozen bytes on disk)
    import struct
    import zlib
    ihdr = struct.pack(">IIBBBBB", 30000, 30000, 8, 0, 0, 0, 0)
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))  # noqa: E731
    img.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b""))
    expect_error(ws, "field 'c2'", "30000x30000", "the rig says")


def test_truncated_jpeg_is_found_by_a_full_check(ws):
    from vat.cli import main
    from vat.survey import decode_all
    rows, c = _first_image(ws)
    img = ws / "survey" / rows[1][c]
    data = img.read_bytes()
    img.write_bytes(data[: len(data) // 2])
    assert load_survey(ws).n_images == 30  # the header is intact: the quick check passes
    with pytest.raises(VatError, match="truncated JPEG") as e:
        decode_all(load_survey(ws), log=lambda *a: None)
    assert "frame 0, camera c2" in str(e.value)
    assert main(["check", str(ws), "--full"]) == 2
