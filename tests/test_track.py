"""SORT: behaviour of single tracks, IDs across cameras, and the paper's MOT15 result."""
from pathlib import Path

import numpy as np
import pytest

from vat.config import TrackConfig
from vat.errors import VatError
from vat.mot import read_mot, write_mot
from vat.mot_metrics import score_mot
from vat.track import (IdAllocator, SortTracker, iou_matrix, resolve_preset, track_mot,
                       track_mot_file, xywh_to_xyxy, xyxy_to_xywh)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
TUD = DATA / "mot" / "TUD-Campus"
needs_tud = pytest.mark.skipif(not (TUD / "det.txt").is_file(),
                               reason=f"shared MOT data not found at {TUD}")


def box_at(x, y, w=40.0, h=80.0, score=0.9):
    return np.array([[x, y, x + w, y + h, score]])


NO_DETS = np.empty((0, 5))


def test_iou_and_box_conversions():
    a = np.array([[0, 0, 10, 10]])
    b = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]])
    np.testing.assert_allclose(iou_matrix(a, b), [[1.0, 50 / 150, 0.0]])
    xywh = np.array([[1.0, 2.0, 3.0, 4.0]])
    np.testing.assert_allclose(xywh_to_xyxy(xywh), [[1, 2, 4, 6]])
    np.testing.assert_allclose(xyxy_to_xywh(xywh_to_xyxy(xywh)), xywh)


def test_ids_unique_across_trackers_sharing_an_allocator():
    ids = IdAllocator()
    cams = [SortTracker(ids=ids), SortTracker(ids=ids)]
    seen = {}
    for frame in range(6):
        for cam, tracker in enumerate(cams):
            # the same two boxes in both cameras: only the shared allocator keeps IDs apart
            dets = np.vstack([box_at(10 + 3 * frame, 50), box_at(300 - 3 * frame, 60)])
            for row in tracker.update(dets):
                seen.setdefault(int(row[4]), set()).add(cam)
    assert len(seen) == 4
    assert all(len(c) == 1 for c in seen.values())
    assert sorted(seen) == [1, 2, 3, 4]
    # separate allocators would reuse ID 1: the pitfall the shared one avoids
    assert SortTracker().update(box_at(0, 0))[0, 4] == SortTracker().update(box_at(0, 0))[0, 4] == 1


def test_single_moving_box_keeps_one_id_and_follows_it():
    tracker = SortTracker(iou_min=0.3, min_hits=3, max_age=1)
    out_ids, errors = set(), []
    for frame in range(30):
        x, y = 100 + 5.0 * frame, 50 + 2.0 * frame
        out = tracker.update(box_at(x, y))
        assert len(out) == 1
        out_ids.add(int(out[0, 4]))
        errors.append(np.abs(out[0, :4] - [x, y, x + 40, y + 80]).max())
        assert out[0, 5] == pytest.approx(0.9)
    assert out_ids == {1}
    assert max(errors[10:]) < 0.5  # constant velocity is what the filter models


def test_track_not_reported_before_min_hits():
    tracker = SortTracker(min_hits=3, max_age=1)
    for _ in range(4):  # past the first min_hits frames, where every track is reported
        assert len(tracker.update(NO_DETS)) == 0
    reported = [len(tracker.update(box_at(100, 100))) for _ in range(6)]
    # birth frame, then hit streaks 1 and 2 are silent; the streak of 3 is reported
    assert reported == [0, 0, 0, 1, 1, 1]


def test_every_track_reported_in_the_first_min_hits_frames():
    tracker = SortTracker(min_hits=3)
    assert [len(tracker.update(box_at(10, 10))) for _ in range(5)] == [1, 1, 1, 1, 1]


def test_track_deleted_after_max_age_misses():
    tracker = SortTracker(min_hits=1, max_age=2)
    for _ in range(5):
        tracker.update(box_at(100, 100))
    first_id = tracker.tracks[0].id
    alive = []
    for _ in range(3):
        assert len(tracker.update(NO_DETS)) == 0  # never reported while unmatched
        alive.append(len(tracker.tracks))
    assert alive == [1, 1, 0]  # kept for max_age = 2 misses, gone after the third
    tracker.update(box_at(100, 100))
    assert tracker.tracks[0].id != first_id

    # with max_age 3 the same object picks its track up again
    tracker = SortTracker(min_hits=1, max_age=3)
    for _ in range(5):
        tracker.update(box_at(100, 100))
    for _ in range(3):
        tracker.update(NO_DETS)
    out = tracker.update(box_at(100, 100))
    assert [t.id for t in tracker.tracks] == [1] and out[0, 4] == 1


def test_box_transform_hook_moves_predictions_before_matching():
    def run(transform):
        tracker = SortTracker(min_hits=1, max_age=1)
        for _ in range(4):
            tracker.update(box_at(100, 100))
        # the camera turned: the object jumps 200 px to the right
        tracker.update(box_at(300, 100), box_transform=transform)
        return [t.id for t in tracker.tracks]

    assert run(None) == [1, 2]  # plain SORT loses it and starts a new track
    shift = lambda boxes: boxes + np.array([200.0, 0.0, 200.0, 0.0])
    assert run(shift) == [1]
    # a transform may drop a track by sending it nowhere
    assert run(lambda b: np.full_like(b, np.nan)) == [2]


def test_degenerate_detections_are_ignored():
    tracker = SortTracker()
    out = tracker.update(np.array([[10, 10, 10, 50, 0.9], [0, 0, 20, 40, 0.8]]))
    assert len(tracker.tracks) == 1 and len(out) == 1
    assert np.all(np.isfinite(out))


def test_presets():
    assert resolve_preset(None) == TrackConfig()
    sort = resolve_preset("sort")
    assert (sort.max_age, sort.min_hits, sort.iou_min) == (1, 3, 0.3)
    cfg = TrackConfig(max_age=5)
    assert resolve_preset(cfg) is cfg
    with pytest.raises(VatError, match="preset not found"):
        resolve_preset("deepsort")


def test_frames_without_detections_still_age_tracks(tmp_path):
    # frames 4 and 5 have no line at all in the file: the tracker must still step them,
    # so with max_age 1 the track is deleted and the object comes back with a new ID
    rows = [[f, -1, 100, 100, 40, 80, 0.9] for f in (1, 2, 3, 6, 7, 8, 9)]
    det = tmp_path / "det.txt"
    write_mot(det, rows)
    out = track_mot_file(det, tmp_path / "out" / "tracks.txt", preset="sort")
    back = read_mot(tmp_path / "out" / "tracks.txt")
    np.testing.assert_allclose(back, out, atol=1e-3)
    assert set(out[:, 0]) == {1, 2, 3, 9}  # new track reported again after 3 matches
    assert out[out[:, 0] <= 3, 1].tolist() == [1, 1, 1]
    assert out[out[:, 0] == 9, 1].tolist() == [2]
    # thesis values (max_age 3) bridge the gap
    out = track_mot(read_mot(det), None)
    assert set(out[:, 1]) == {1}


def test_shared_ids_between_detection_files():
    ids = IdAllocator()
    dets = np.array([[1, -1, 0, 0, 10, 10, 1.0]])
    a = track_mot(dets, "sort", ids=ids)
    b = track_mot(dets, "sort", ids=ids)
    assert a[0, 1] == 1 and b[0, 1] == 2 and ids.peek == 3


@needs_tud
def test_sort_reproduces_published_tud_campus_result(tmp_path):
    out = tmp_path / "TUD-Campus.txt"
    track_mot_file(TUD / "det.txt", out, preset="sort")
    m = score_mot(TUD / "gt.txt", out)
    # abewley/sort README (MOTChallenge devkit): MOTA 62.7, FP 15, FN 113, IDs 6
    assert abs(100 * m["mota"] - 62.7) <= 0.5
    assert abs(m["false_positives"] - 15) <= 1
    assert abs(m["false_negatives"] - 113) <= 1
    assert abs(m["id_switches"] - 6) <= 1
    assert m["recall"] == pytest.approx(0.685, abs=0.0005)
    assert m["precision"] == pytest.approx(0.943, abs=0.0005)
