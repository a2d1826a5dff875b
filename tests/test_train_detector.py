"""The training-view generator of tools/train_detector.py (the part that needs no torch):
scene layouts parse as vat scenes, the hard-negative layout adds container-sized boxes
that are never labelled, and rendering is reproducible from the seed."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from vat.simulate.scene import CONTAINER_SIZES, parse_scene

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("train_detector", ROOT / "tools" / "train_detector.py")
td = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(td)


@pytest.mark.parametrize("make", [td.random_scene, td.packed_scene, td.distractor_scene])
def test_layouts_are_valid_scenes(make):
    doc = make(2003)
    doc.pop("lane", None)
    scene = parse_scene({k: v for k, v in doc.items() if k != "stack_prob"}, "layout")
    assert scene.containers


def test_distractor_layout_adds_container_sized_boxes_clear_of_the_containers():
    for seed in range(2000, 2010):
        base, doc = td.random_scene(seed), td.distractor_scene(seed)
        assert doc == td.distractor_scene(seed)  # seeded
        assert doc["containers"] == base["containers"]
        extra = doc["occluders"][len(base["occluders"]):]
        assert doc["occluders"][:len(base["occluders"])] == base["occluders"]
        assert all(o["type"] == "box" and 1.5 <= o["size"][0] <= 6.5 and o["size"][2] >= 1.2 for o in extra)
        for o in extra:
            for c in doc["containers"]:
                gap = np.hypot(o["center"][0] - c["center"][0], o["center"][1] - c["center"][1])
                assert gap > o["size"][0] / 2 + CONTAINER_SIZES[c["size"]][0] / 2
    assert sum(len(td.distractor_scene(s)["occluders"]) - len(td.random_scene(s)["occluders"])
               for s in range(2000, 2010)) >= 20


def test_distractor_views_label_only_containers_and_reproduce(tmp_path):
    for run in ("a", "b"):
        (tmp_path / run / "sim").mkdir(parents=True)
        assert td._render_scene((2001, str(tmp_path / run), 2, 0.25, "distractors")) == (2001, 2)
    for v in range(2):
        a = json.loads((tmp_path / "a" / "sim" / f"2001_{v:02d}.json").read_text())
        b = json.loads((tmp_path / "b" / "sim" / f"2001_{v:02d}.json").read_text())
        assert a == b
        n_containers = len(td.distractor_scene(2001)["containers"])
        # Owners are containers (and their stacked second tier, numbered after them);
        # the boxes that are not containers own no pixels, so no label.
        assert len(a["keep_owners"]) == len(a["boxes"])
        assert all(k >= 0 for k in a["keep_owners"])
        mask = td.cv2.imread(str(tmp_path / "a" / "sim" / f"2001_{v:02d}.png"), td.cv2.IMREAD_UNCHANGED)
        assert set(np.unique(mask)) - {255} <= set(range(n_containers * 2))
