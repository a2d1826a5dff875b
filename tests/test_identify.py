"""Identification on a simulated survey: tags placed in the vision frame, codes read."""
import json

import numpy as np
import pytest
import yaml

from vat.identify import identify_workspace
from vat.simulate import simulate

SCENE = {
    "name": "identify_test", "seed": 5, "weather": "overcast", "image_scale": 0.6,
    "capture": {"fps": 1.7, "drop_prob": 0.0}, "robot": {"speed": 0.8},
    "route": [[0, 0], [1.6, 0]],
    "containers": [{"id": "B1", "size": "20ft", "color": "blue", "center": [1.5, 4.7], "yaw_deg": 0,
                    "code": "MSKU9070323", "tag": {"id": 7, "face": "right", "height": 1.3}}],
}


@pytest.fixture(scope="module")
def ws(tmp_path_factory):
    d = tmp_path_factory.mktemp("identify")
    scene = d / "scene.yaml"
    scene.write_text(yaml.safe_dump(SCENE))
    simulate(scene, d / "ws", log=lambda *a: None)
    return d / "ws"


def test_tag_identified_and_placed_in_vision(ws):
    out = identify_workspace(ws, tracks_dir=ws / "truth" / "mot", log=lambda *a: None)
    tagged = [t for t in out["tags"] if t["tag_id"] is not None]
    assert tagged and all(t["tag_id"] == 7 for t in tagged)
    truth = json.loads((ws / "truth" / "tags.json").read_text())["tags"][0]
    for t in tagged:
        assert np.linalg.norm(np.array(t["position"]) - truth["center"]) < 0.10, t
    doc = json.loads((ws / "tags.json").read_text())
    assert doc["tag_size"] == 0.167 and doc["detections"]
    codes = [c["code"] for c in out["codes"] if c["code"]]
    assert codes and set(codes) == {"MSKU9070323"}
