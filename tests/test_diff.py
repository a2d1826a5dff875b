"""Survey-to-survey changes on hand-made inventories with known truth."""
import numpy as np
import pytest

from vat.diff import align, diff_inventories


def item(i, x, y, yaw=0.0, tag=None, code=None, size="20ft"):
    return {"id": f"V{i:03d}", "center": [x, y, 1.3], "heading_deg": yaw, "tag_id": tag, "iso_code": code,
            "size_class": size, "uncertainty_m": 0.05}


def yard():
    return [item(1, 5, 5.8, 0, tag=1), item(2, 8, -7.2, 0, code="TCLU1239873", size="40ft"), item(3, 14.5, 6.6, 90),
            item(4, 21, -6.9, 0, size="40ft"), item(5, 30, -14.6, 0, tag=10)]


def transform(items, yaw_deg, t):
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    out = []
    for m in items:
        m = dict(m)
        xy = R @ np.array(m["center"][:2]) + t
        m["center"] = [float(xy[0]), float(xy[1]), m["center"][2]]
        m["heading_deg"] = m["heading_deg"] + yaw_deg
        out.append(m)
    return out


def status(res):
    return {(r["old"] or r["new"]): r["status"] for r in res["containers"]}


def test_identity_match_finds_a_far_move():
    old = yard()
    new = yard()
    new[0]["center"] = [5.0, 8.8, 1.3]  # tag 1 moved 3 m
    res = diff_inventories(old, new)
    st = status(res)
    assert st["V001"] == "moved" and res["frames"] == "shared"
    moved = next(r for r in res["containers"] if r["old"] == "V001")
    assert moved["matched_by"] == "identity" and moved["distance_m"] == pytest.approx(3.0, abs=1e-6)
    assert sum(s == "unchanged" for s in st.values()) == 4


def test_position_only_matches_removed_and_added():
    old = yard()
    new = [m for m in yard() if m["id"] != "V003"]  # G1 (no identity) removed
    new.append(item(9, 26.5, 8.5, 0))  # a new, unidentified container
    new[2]["center"] = [21.2, -6.8, 1.3]  # jitter of the unidentified B2 (0.22 m): unchanged
    res = diff_inventories(old, new)
    st = status(res)
    assert st["V003"] == "missing" and st["V009"] == "new" and st["V004"] == "unchanged"
    b2 = next(r for r in res["containers"] if r["old"] == "V004")
    assert b2["matched_by"] == "position"
    assert res["counts"] == {"unchanged": 4, "moved": 0, "new": 1, "missing": 1}


def test_alignment_of_a_survey_started_elsewhere():
    old = yard()
    new = yard()
    new[0]["center"] = [5.0, 8.8, 1.3]
    new = [m for m in new if m["id"] != "V003"] + [item(9, 26.5, 8.5, 0)]
    # the new survey's vision frame is turned 12 degrees and shifted
    new_v = transform(new, -12.0, np.array([1.5, -0.8]))
    for drop_ids in (False, True):
        if drop_ids:  # without identities the alignment must come from positions alone
            for m in new_v + old:
                m["tag_id"] = m["iso_code"] = None
        R, t, how = align(old, new_v)
        assert how != "shared"
        back = np.array(new_v[1]["center"][:2]) @ R.T + t
        assert np.allclose(back, old[1]["center"][:2], atol=0.05)
    res = diff_inventories(yard(), transform(new, -12.0, np.array([1.5, -0.8])))
    st = status(res)
    assert st["V001"] == "moved" and st["V003"] == "missing" and st["V009"] == "new"
    assert sum(s == "unchanged" for s in st.values()) == 3
    assert abs(res["new_to_old"]["yaw_deg"] - 12.0) < 0.5


def test_not_surveyed_is_low_confidence():
    old = yard()
    new = yard()[:2]
    path = np.c_[np.linspace(0, 10, 20), np.zeros(20)]  # the new survey stopped at x = 10
    res = diff_inventories(old, new, new_path=path)
    far = next(r for r in res["containers"] if r["old"] == "V005")
    assert far["status"] == "missing" and far["confidence"] < 0.5
