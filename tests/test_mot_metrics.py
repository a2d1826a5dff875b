"""The py-motmetrics wrapper: published values, which gt rows count, per-camera tables."""
from pathlib import Path

import numpy as np
import pytest

from vat.errors import VatError
from vat.mot import read_mot
from vat.mot_metrics import OVERALL, format_mot_table, score_mot, score_mot_many

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TUD = DATA / "mot" / "TUD-Campus"
needs_tud = pytest.mark.skipif(not (TUD / "cem_tracker.txt").is_file(),
                               reason=f"shared MOT data not found at {TUD}")


@needs_tud
def test_reproduces_py_motmetrics_published_values():
    m = score_mot(TUD / "gt.txt", TUD / "cem_tracker.txt")
    # py-motmetrics 1.4.0's published table for cem_tracker.txt on TUD-Campus
    assert round(m["mota"], 4) == 0.5265
    assert round(m["motp_distance"], 4) == 0.2772
    assert round(m["idf1"], 4) == 0.5577
    assert round(m["recall"], 4) == 0.5822
    assert round(m["precision"], 4) == 0.9414
    counts = {k: m[k] for k in ("num_gt_tracks", "mostly_tracked", "partially_tracked",
                                "mostly_lost", "false_positives", "false_negatives",
                                "id_switches", "fragmentations")}
    assert counts == dict(num_gt_tracks=8, mostly_tracked=1, partially_tracked=6, mostly_lost=1,
                          false_positives=13, false_negatives=150, id_switches=7, fragmentations=7)
    assert m["motp_overlap"] == pytest.approx(1 - m["motp_distance"])
    assert m["num_gt_boxes"] == 359 and m["num_predictions"] == 222
    assert isinstance(m["false_positives"], int) and isinstance(m["mota"], float)


@needs_tud
def test_arrays_and_paths_give_the_same_answer():
    by_path = score_mot(TUD / "gt.txt", TUD / "cem_tracker.txt")
    by_array = score_mot(read_mot(TUD / "gt.txt"), read_mot(TUD / "cem_tracker.txt")[:, :6])
    assert by_array == pytest.approx(by_path)


def test_numpy_is_left_as_it_was():
    before = hasattr(np, "asfarray")
    gt = np.array([[1, 1, 0, 0, 10, 10, 1, -1, -1, -1]])
    score_mot(gt, gt)
    assert hasattr(np, "asfarray") == before


def _tracks(n_frames=10, ids=(1, 2)):
    rows = []
    for f in range(1, n_frames + 1):
        for i in ids:
            rows.append([f, i, 100.0 * i + f, 50, 40, 80, 1, 1, 1, -1])
    return np.array(rows)


def test_perfect_tracks():
    gt = _tracks()
    m = score_mot(gt, gt)
    assert m["mota"] == 1 and m["idf1"] == 1 and m["motp_distance"] == 0 and m["motp_overlap"] == 1
    assert m["mostly_tracked"] == 2 and m["false_positives"] == m["false_negatives"] == 0


def test_iou_threshold():
    gt = _tracks(ids=(1,))
    res = gt.copy()
    res[:, 2] += 13.0  # IoU of the shifted box: 27 / 53 = 0.509
    assert score_mot(gt, res, iou_threshold=0.5)["num_matches"] == 10
    assert score_mot(gt, res, iou_threshold=0.51)["num_matches"] == 0
    res[:, 2] += 1.5  # 25.5 / 54.5 = 0.468
    assert score_mot(gt, res)["num_matches"] == 0


def test_ignored_and_other_class_gt_rows_do_not_count():
    gt = _tracks()
    gt[gt[:, 1] == 2, 6] = 0  # MOTChallenge flag 0 / CVAT "ignored": not ground truth
    res = _tracks(ids=(1,))
    m = score_mot(gt, res)
    assert m["num_gt_tracks"] == 1 and m["num_gt_boxes"] == 10 and m["mota"] == 1

    gt = _tracks()
    gt[gt[:, 1] == 2, 7] = 3  # a class we do not score
    assert score_mot(gt, res, classes=[1])["mota"] == 1
    assert score_mot(gt, res)["false_negatives"] == 10

    gt6 = _tracks()[:, :6]  # no conf column at all: every row counts
    assert score_mot(gt6, gt6)["num_gt_boxes"] == 20


def test_id_switch_and_missing_results():
    gt = _tracks(ids=(1,))
    res = gt.copy()
    res[5:, 1] = 9
    m = score_mot(gt, res)
    assert m["id_switches"] == 1 and m["mota"] == pytest.approx(0.9)
    m = score_mot(gt, np.empty((0, 10)))
    assert m["false_negatives"] == 10 and m["mota"] == 0 and m["mostly_lost"] == 1


def test_duplicate_id_in_a_frame_is_a_vat_error():
    res = _tracks(ids=(1,))
    res = np.vstack([res, res[:1]])
    with pytest.raises(VatError, match="ID 1 appears twice in frame 1"):
        score_mot(_tracks(ids=(1,)), res)


def test_per_camera_and_overall_rows():
    gt_a, gt_b = _tracks(ids=(1, 2)), _tracks(ids=(1,))
    res_a = gt_a.copy()
    res_b = gt_b[:6]  # camera b misses its last 4 frames
    rows = score_mot_many({"c0": (gt_a, res_a), "c1": (gt_b, res_b)})
    assert list(rows) == ["c0", "c1", OVERALL]
    assert rows["c0"] == pytest.approx(score_mot(gt_a, res_a), nan_ok=True)
    assert rows["c1"] == pytest.approx(score_mot(gt_b, res_b), nan_ok=True)
    total = rows[OVERALL]
    assert total["num_gt_tracks"] == 3 and total["false_negatives"] == 4
    assert total["num_gt_boxes"] == 30
    assert total["mota"] == pytest.approx(1 - 4 / 30)
    text = format_mot_table(rows)
    assert text.splitlines()[0].split() == ["IDF1", "Rcll", "Prcn", "GT", "MT", "PT", "ML",
                                            "FP", "FN", "IDs", "FM", "MOTA", "MOTP"]
    assert text.splitlines()[-1].startswith(OVERALL)
    with pytest.raises(VatError, match="reserved"):
        score_mot_many({OVERALL: (gt_a, res_a)})
    assert score_mot_many({}) == {}
