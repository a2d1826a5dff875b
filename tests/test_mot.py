"""MOTChallenge and CVAT "MOT 1.1" text files: reading, writing, and clear errors."""
import zipfile
from pathlib import Path

import numpy as np
import pytest

from vat.errors import VatError
from vat.mot import read_cvat_mot, read_mot, write_mot

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TUD = DATA / "mot" / "TUD-Campus"
needs_tud = pytest.mark.skipif(not (TUD / "gt.txt").is_file(),
                               reason=f"shared MOT data not found at {TUD}")


@needs_tud
def test_reads_tud_campus_files():
    gt = read_mot(TUD / "gt.txt")
    det = read_mot(TUD / "det.txt")
    assert gt.shape == (359, 10) and det.shape == (321, 10)
    assert gt[:, 0].min() == 1 and gt[:, 0].max() == 71
    assert set(np.unique(gt[:, 1])) == set(range(1, 9))
    assert np.all(det[:, 1] == -1)
    # first line of det.txt: 1,-1,281.931,187.466,79.93,209.537,0.997784,-1,-1,-1
    np.testing.assert_allclose(det[0], [1, -1, 281.931, 187.466, 79.93, 209.537, 0.997784, -1, -1, -1])


def test_round_trip_pads_missing_columns(tmp_path):
    rows = np.array([[1, 3, 10.5, 20.25, 30.0, 40.125],
                     [2, 3, 11.5, 21.25, 30.0, 40.125],
                     [2, 7, 100.0, 200.0, 5.5, 6.5]])
    path = tmp_path / "sub" / "tracks.txt"
    write_mot(path, rows)
    back = read_mot(path)
    assert back.shape == (3, 10)
    np.testing.assert_allclose(back[:, :6], rows, atol=1e-3)
    assert np.all(back[:, 6:] == -1)
    # only the file itself is left, no temporary
    assert [p.name for p in path.parent.iterdir()] == ["tracks.txt"]
    # ten columns survive a second trip, scores with their digits
    full = back.copy()
    full[:, 6] = [0.997784, 0.5, 1.0]
    write_mot(path, full)
    np.testing.assert_allclose(read_mot(path), full, atol=1e-3)
    assert read_mot(path)[0, 6] == pytest.approx(0.997784, abs=1e-9)


def test_empty_file_and_empty_rows(tmp_path):
    path = tmp_path / "empty.txt"
    write_mot(path, np.empty((0, 10)))
    assert path.read_text() == ""
    assert read_mot(path).shape == (0, 10)


def test_whitespace_separated_and_spaced_commas(tmp_path):
    path = tmp_path / "a.txt"
    path.write_text("1 2 3 4 5 6\n\n2, 2, 3.5, 4, 5, 6, 1, 1, 0.8\n")
    rows = read_mot(path)
    assert rows.shape == (2, 10)
    assert rows[1, 2] == 3.5 and rows[1, 8] == 0.8 and rows[1, 9] == -1


@pytest.mark.parametrize("bad_line, words", [
    ("1,2,3,4,5", "6 to 10 fields"),
    ("1,2,3,4,5,6,7,8,9,10,11", "6 to 10 fields"),
    ("1,2,x,4,5,6", "not a number"),
    ("1,2,,4,5,6", "not a number"),
    ("0,2,3,4,5,6", "frame must be an integer >= 1"),
    ("1.5,2,3,4,5,6", "frame must be an integer"),
    ("1,2.5,3,4,5,6", "id must be an integer"),
    ("1,2,3,4,-5,6", "width and height"),
    ("1,2,nan,4,5,6", "finite"),
])
def test_malformed_line_names_file_and_line(tmp_path, bad_line, words):
    path = tmp_path / "bad.txt"
    path.write_text("1,1,10,10,5,5,1,-1,-1,-1\n" + bad_line + "\n")
    with pytest.raises(VatError) as e:
        read_mot(path)
    assert e.value.where == f"{path}:2"
    assert words in e.value.message
    assert "\n" not in str(e.value)


def test_missing_file_is_a_vat_error(tmp_path):
    with pytest.raises(VatError, match="not found"):
        read_mot(tmp_path / "nope.txt")


def test_write_refuses_bad_rows_and_leaves_no_file(tmp_path):
    path = tmp_path / "t.txt"
    with pytest.raises(ValueError):
        write_mot(path, np.array([[1.5, 1, 0, 0, 1, 1]]))
    with pytest.raises(ValueError):
        write_mot(path, np.zeros((2, 5)))
    assert list(tmp_path.iterdir()) == []


CVAT_GT = ("1,1,1363,569,103,241,1,1,0.86014\n"
           "2,1,1362,568,103,241,1,1,0.86173\n"
           "1,2,100,200,50,60,0,2,0.1\n"
           "2,3,10,20,30,40,1,2,1\n")


def _cvat_zip(tmp_path, gt=CVAT_GT, labels="container\ncar\n"):
    path = tmp_path / "task.zip"
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("gt/gt.txt", gt)
        if labels is not None:
            zf.writestr("gt/labels.txt", labels)
        zf.writestr("img1/000001.jpg", b"")
    return path


def test_cvat_export_zip_folder_and_file(tmp_path):
    rows, labels = read_cvat_mot(_cvat_zip(tmp_path))
    assert labels == ["container", "car"]
    assert rows.shape == (4, 10)
    np.testing.assert_allclose(rows[0, :9], [1, 1, 1363, 569, 103, 241, 1, 1, 0.86014])
    assert rows[2, 6] == 0  # "not ignored" flag kept: the scorer ignores that box

    folder = tmp_path / "export"
    (folder / "gt").mkdir(parents=True)
    (folder / "gt" / "gt.txt").write_text(CVAT_GT)
    (folder / "gt" / "labels.txt").write_text("container\ncar\n")
    for source in (folder, folder / "gt" / "gt.txt"):
        r, l = read_cvat_mot(source)
        np.testing.assert_array_equal(r, rows)
        assert l == labels


def test_cvat_label_filter_and_errors(tmp_path):
    rows, _ = read_cvat_mot(_cvat_zip(tmp_path), label="car")
    assert sorted(rows[:, 1]) == [2, 3]
    with pytest.raises(VatError, match="not in labels.txt"):
        read_cvat_mot(_cvat_zip(tmp_path), label="ship")
    with pytest.raises(VatError, match="outside labels.txt"):
        read_cvat_mot(_cvat_zip(tmp_path, labels="container\n"))
    with pytest.raises(VatError) as e:
        read_cvat_mot(_cvat_zip(tmp_path, gt="1,1,1,1,1,1,1,1,1\n1,1,1\n"))
    assert e.value.where.endswith("task.zip!gt/gt.txt:2")
    rows, labels = read_cvat_mot(_cvat_zip(tmp_path, labels=None))
    assert labels == [] and len(rows) == 4
    (tmp_path / "empty_export").mkdir()
    with pytest.raises(VatError, match="no gt/gt.txt"):
        read_cvat_mot(tmp_path / "empty_export")
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    with pytest.raises(VatError, match="not a valid zip"):
        read_cvat_mot(tmp_path / "junk.zip")
