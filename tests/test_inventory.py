"""Inventory files and exports open in the usual tools and keep the schema."""
import csv
import json

import numpy as np
import open3d as o3d
import pytest

from vat.errors import VatError
from vat.evaluate import score_inventory, load_truth
from vat.geometry import footprint
from vat.inventory import write_inventory


def models_from_truth(truth):
    out = []
    for i, c in enumerate(truth):
        L, W, H = c["size"]
        out.append({"id": f"V{i + 1:03d}", "center": c["center"], "tag_id": c["tag_id"], "iso_code": c["code"],
                    "size_class": c["size_class"], "heading_deg": c["yaw_deg"], "size": c["size"],
                    "footprint": footprint(c["center"][:2], L, W, np.radians(c["yaw_deg"])).tolist(),
                    "n_points": 100, "tracks": [f"c1:{i + 1}"], "cameras": ["c1"], "first_frame": 0,
                    "last_frame": 5, "uncertainty_m": 0.05, "radius": None})
    return out


def test_inventory_files(tiny_workspace, tmp_path):
    ws = tmp_path / "ws"
    ws.mkdir()
    (ws / "survey").symlink_to(tiny_workspace / "survey")
    (ws / "truth").symlink_to(tiny_workspace / "truth")
    with pytest.raises(VatError, match="run `vat model` first"):
        write_inventory(ws, log=lambda *a: None)
    truth, tags, _ = load_truth(ws)
    models = models_from_truth(truth)
    models[0].update(size_source="code", size_margin=0.02, length="20ft", height="standard", end_face=None)
    models[1].update(size_source="geometry", size_margin=0.01, length="unknown", height="standard",
                     end_face=[1.5, 2.5, 1.3])
    (ws / "models.json").write_text(json.dumps({"kind": "cuboid", "containers": models}))
    items = write_inventory(ws, log=lambda *a: None)
    inv = json.loads((ws / "inventory.json").read_text())
    assert inv["count"] == 2 and inv["frame"] == "vision" and inv["containers"] == items
    for key in ("id", "tag_id", "iso_code", "center", "size_class", "heading_deg", "footprint", "n_points",
                "tracks", "cameras", "first_frame", "last_frame", "uncertainty_m"):
        assert key in inv["containers"][0]
    rows = list(csv.DictReader(open(ws / "inventory.csv")))
    assert [r["iso_code"] for r in rows] == ["MSKU1234565", "TGHU7654320"] and rows[0]["tag_id"] == "1"
    gj = json.loads((ws / "inventory.geojson").read_text())
    ring = gj["features"][0]["geometry"]["coordinates"][0]
    assert gj["features"][0]["geometry"]["type"] == "Polygon" and ring[0] == ring[-1] and len(ring) == 5
    mesh = o3d.io.read_triangle_mesh(str(ws / "export" / "models.ply"))
    assert len(mesh.triangles) == 24  # two boxes
    lines = o3d.io.read_line_set(str(ws / "export" / "trajectory.ply"))
    assert len(lines.lines) == 5
    # the size: where it came from, how sure, the length (unknown: placed by the end face)
    for key in ("size_source", "size_margin", "length", "height", "end_face"):
        assert key in inv["containers"][0]
    assert rows[0]["size_source"] == "code" and rows[0]["length"] == "20ft" and rows[0]["end_face_x"] == ""
    assert rows[1]["length"] == "unknown" and float(rows[1]["end_face_x"]) == pytest.approx(1.5)
    assert gj["features"][1]["properties"]["length"] == "unknown"
    assert gj["features"][0]["properties"]["size_source"] == "code"
    # the perfect inventory scores perfectly
    m = score_inventory(inv["containers"], truth, tags)
    assert m["LA"] == 1 and m["IDA"] == 1 and m["LAGT"] == 1 and m["DM"] == 0 and m["codes_read"] == 2
