"""Inventory metrics (thesis section 3.4.7) on hand-made inventories."""
import json

import numpy as np
import pytest

from vat.evaluate import evaluate_workspace, format_inventory_table, score_inventory
from vat.errors import VatError
from vat.geometry import footprint


def truth():
    cs = []
    for i, (cid, x, y, yaw, tag) in enumerate([("B1", 0, 5, 0, 1), ("R1", 10, -5, 0, 2), ("G1", 20, 5, 90, None)]):
        cs.append({"id": cid, "index": i + 1, "center": [x, y, 1.3], "yaw_deg": yaw, "tag_id": tag,
                   "code": None, "footprint": footprint((x, y), 6.058, 2.438, np.radians(yaw)).tolist()})
    tags = [{"tag_id": 1, "container": "B1", "center": [0, 3.78, 1.4]},
            {"tag_id": 2, "container": "R1", "center": [10, -3.78, 1.4]}]
    return cs, tags


def model(x, y, yaw=0.0, tag=None):
    return {"center": [x, y, 1.3], "heading_deg": yaw, "tag_id": tag,
            "footprint": footprint((x, y), 6.058, 2.438, np.radians(yaw)).tolist()}


def test_perfect_inventory():
    cs, tags = truth()
    m = score_inventory([model(0, 5, 0, 1), model(10, -5, 180, 2), model(20, 5, 90)], cs, tags)
    assert m["LA"] == 1 and m["LAGT"] == 1 and m["IDA"] == 1 and m["DM"] == 0
    assert m["count_error"] == 0 and m["false_containers"] == 0
    assert m["mean_position_error_m"] == pytest.approx(0) and m["mean_heading_error_deg"] == pytest.approx(0)


def test_duplicates_false_and_missed():
    cs, tags = truth()
    models = [model(0.3, 5.1, 3, 1), model(1.5, 5.0, 0),  # B1 twice: one duplicate
              model(40, 40),  # nowhere near any container
              model(10.2, -5.0, 0, 7)]  # R1 with a wrong tag
    m = score_inventory(models, cs, tags)
    assert m["localized"] == 2 and m["LA"] == pytest.approx(2 / 3)
    assert m["DM"] == 1 and m["false_containers"] == 1 and m["count_error"] == 1
    assert m["identified"] == 1 and m["IDA"] == 0.5
    assert m["localized_with_tag"] == 2
    assert m["mean_position_error_m"] == pytest.approx((np.hypot(0.3, 0.1) + 0.2) / 2)
    assert m["mean_heading_error_deg"] == pytest.approx(1.5)
    table = format_inventory_table(m, "sunny")
    assert "LA (localized / all)" in table and "2/3" in table and "0.80" in table


def test_sphere_models_use_their_radius_for_lagt():
    cs, tags = truth()
    far = {"center": [0, 6.5, 1.3], "radius": 1.5, "tag_id": 1}  # tag 2.8 m away: outside
    near = {"center": [10, -4.5, 1.3], "radius": 1.5, "tag_id": None}  # tag 0.7 m away: inside
    m = score_inventory([far, near], cs, tags)
    assert m["localized"] == 2 and m["localized_with_tag"] == 1


def test_evaluate_workspace_writes_metrics(tmp_path):
    cs, tags = truth()
    (tmp_path / "truth").mkdir()
    (tmp_path / "truth" / "containers.json").write_text(json.dumps({"containers": cs}))
    (tmp_path / "truth" / "tags.json").write_text(json.dumps({"tags": tags}))
    with pytest.raises(VatError, match="not found: run `vat inventory` first"):
        evaluate_workspace(tmp_path, log=lambda *a: None)
    (tmp_path / "inventory.json").write_text(json.dumps({"containers": [model(0, 5, 0, 1)]}))
    out = []
    m = evaluate_workspace(tmp_path, log=out.append)
    assert json.loads((tmp_path / "report" / "metrics.json").read_text())["LA"] == m["LA"]
    assert "LA" in out[0]
    (tmp_path / "inventory.json").write_text('{"containers": [{"center": "here"}]}')
    with pytest.raises(VatError, match="center"):
        evaluate_workspace(tmp_path, log=lambda *a: None)


def test_a_model_of_unknown_length_is_scored_by_its_end_face():
    """A 40 ft container seen only by its door end, drawn as the 20 ft box behind the door:
    its centre is 3 m short, its end face in place; the size counts as unknown, not right."""
    L40, L20 = 12.192, 6.058
    cs = [{"id": "A1", "center": [0.0, 4.0 + L40 / 2, 1.3], "yaw_deg": 90.0, "tag_id": None, "code": None,
           "size_class": "40ft", "size": [L40, 2.438, 2.591],
           "footprint": footprint((0.0, 4.0 + L40 / 2), L40, 2.438, np.radians(90)).tolist()},
          {"id": "B1", "center": [10.0, 5.0, 1.3], "yaw_deg": 0.0, "tag_id": None, "code": None,
           "size_class": "20ft", "size": [L20, 2.438, 2.591],
           "footprint": footprint((10.0, 5.0), L20, 2.438, 0.0).tolist()}]
    short = model(0.05, 4.0 + L20 / 2, 90)
    short.update(size_class="20ft", length="unknown", end_face=[0.05, 4.02, 1.3])
    known = model(10.0, 5.0, 0)
    known.update(size_class="20ft", length="20ft")
    m = score_inventory([short, known], cs, [])
    assert m["LA"] == 1 and m["size_class_right"] == 1 and m["size_class_unknown"] == 1
    a1 = next(r for r in m["per_asset"] if r["id"] == "A1")
    assert a1["length_found"] == "unknown" and a1["position_error_m"] == pytest.approx(np.hypot(0.05, 0.02), abs=1e-3)
    # without the flag the same model is 3 m off and its size wrong
    del short["length"]
    m = score_inventory([short, known], cs, [])
    a1 = next(r for r in m["per_asset"] if r["id"] == "A1")
    assert a1["position_error_m"] == pytest.approx((L40 - L20) / 2, abs=0.06) and m["size_class_unknown"] == 0
    assert "unknown" not in format_inventory_table(m)
