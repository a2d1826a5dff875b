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


def test_a_row_counts_the_size_classes_right_among_the_lengths_shown():
    per = [{"id": "C01", "localized": True, "size_class": "20ft", "size_class_found": "20ft", "length_found": "20ft",
            "height_found": "standard"},
           {"id": "C02", "localized": True, "size_class": "40ft", "size_class_found": "20ft", "length_found": "unknown",
            "height_found": "standard"},
           {"id": "C03", "localized": True, "size_class": "40ft", "size_class_found": "40ft", "length_found": "40ft",
            "height_found": "unknown"},
           {"id": "C04", "localized": False, "size_class": "20ft"}]
    metrics = {"assets": 4, "localized": 3, "tagged": 0, "identified": 0, "coded": 0, "codes_read": 0, "DM": 0,
               "count_error": -1, "false_containers": 0, "size_class_right": 1, "per_asset": per}
    doc = {"image_scale": 1.0, "weather": "sunny", "containers": [{}] * 4}
    row = bg.yard_row(1000, doc, metrics, 1.0, length={"C01", "C03", "C04"})
    assert (row["localized_length_shown"], row["size_right_length_shown"]) == (2, 1)
    assert bg.print_table([row], [])["size_class_accuracy_length_shown"] == 0.5


ROW_SCENE = """name: row
seed: 1
weather: overcast
image_scale: 0.25
capture: {fps: 1.0, drop_prob: 0.0}
robot: {speed: 1.0, yaw_rate_deg: 30}
route: [[-6, 0], [22, 0]]
containers:
  - {id: A, size: 20ft, center: [4.0, 7.03], yaw_deg: 90, code: MSKU1234565, markings: {size_code: false}}
  - {id: B, size: 20ft, center: [6.8, 7.03], yaw_deg: 90, code: TGHU7654320, markings: {size_code: false}}
  - {id: C, size: 20ft, center: [9.6, 7.03], yaw_deg: 90, code: CSQU3054383, markings: {size_code: true}}
  - {id: D, size: 20ft, center: [12.4, 7.03], yaw_deg: 90, code: TCLU1234568, markings: {size_code: false}}
"""


def test_a_length_is_shown_by_a_side_or_a_painted_size_code_not_by_a_plain_door(tmp_path):
    """A row of four containers side by side, their doors to the lane, 0.36 m apart: the two
    at the row's ends show a side; of the two between, only the one with a size-type code
    under its door code shows its length (its side walls are seen only down the gap, past
    the tilt SIFT follows)."""
    from vat.simulate.route import plan_trajectory, spot_cam_rig
    from vat.simulate.scene import load_scene
    from vat.survey import Frame, write_frames, write_rig
    truth = tmp_path / "truth"
    truth.mkdir()
    (truth / "scene.yaml").write_text(ROW_SCENE)
    scene = load_scene(truth / "scene.yaml")
    rig = spot_cam_rig(scene.image_scale)
    traj = plan_trajectory(scene.route, scene.speed, scene.yaw_rate)
    frames = [Frame(i, float(t), traj.pose(t), {c: f"images/{c}/{i:06d}.jpg" for c in rig})
              for i, t in enumerate(range(int(traj.duration) + 1))]
    write_rig(truth / "rig.yaml", rig)
    write_frames(truth / "frames.csv", frames)
    assert bg.length_shown(tmp_path) == {"A", "C", "D"}
