"""tools/bench_generalise.py's scoring: which containers the cameras showed, and the rows."""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import bench_generalise as bg  # noqa: E402


def test_seen_containers_need_boxes_in_three_images(tmp_path):
    (tmp_path / "truth").mkdir()
    ann = [{"image_id": i, "container": "C01"} for i in range(3)] + [{"image_id": i, "container": "C02"} for i in range(2)]
    (tmp_path / "truth" / "boxes.json").write_text(json.dumps({"annotations": ann}))
    assert bg.seen_containers(tmp_path) == {"C01"}
    assert bg.seen_containers(tmp_path, 1) == {"C01", "C02"}  # shown in any image


def test_a_row_counts_what_was_localized_among_the_seen():
    metrics = {"assets": 3, "localized": 2, "tagged": 0, "identified": 0, "coded": 3, "codes_read": 1, "DM": 0,
               "count_error": -1, "false_containers": 0, "size_class_right": 1, "size_class_unknown": 1,
               "per_asset": [{"id": "C01", "localized": True, "position_error_m": 0.1, "heading_error_deg": 1.0},
                             {"id": "C02", "localized": True, "position_error_m": 0.3, "heading_error_deg": 2.0},
                             {"id": "C03", "localized": False, "position_error_m": None, "heading_error_deg": None}]}
    doc = {"image_scale": 0.5, "weather": "sunny", "containers": [{}, {}, {}]}
    row = bg.yard_row(1000, doc, metrics, 12.0, seen={"C01", "C03"}, shown={"C01", "C02", "C03"})
    assert (row["seen"], row["shown"], row["localized_seen"], row["image"]) == (2, 3, 1, "960x540")
    assert row["mean_position_error_m"] == 0.2
    tot = bg.print_table([row], [])
    assert tot["LA_seen"] == 0.5 and tot["LA"] == 2 / 3 and tot["shown_share"] == 1.0
    row = bg.yard_row(1000, doc, metrics, 12.0, seen={"C01"}, shown={"C01", "C02"})
    assert bg.print_table([row], [])["shown_share"] == 2 / 3
