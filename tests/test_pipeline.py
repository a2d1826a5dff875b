"""vat run over a workspace: the stages in order, cached, resumable."""
import json
import shutil

import pytest

from vat import pipeline
from vat.config import load_config


@pytest.fixture
def ws(tiny_workspace, tmp_path):
    from vat.track import import_tracks
    d = tmp_path / "ws"
    d.mkdir()
    (d / "survey").symlink_to(tiny_workspace / "survey")
    (d / "truth").symlink_to(tiny_workspace / "truth")
    import_tracks(d, tiny_workspace / "truth" / "mot", log=lambda *a: None)
    return d


def inventory(d):
    return [(c["center"], c["size_class"], c["tag_id"]) for c in json.loads((d / "inventory.json").read_text())["containers"]]


def test_run_resumes_after_a_killed_stage(ws, monkeypatch):
    cfg = load_config(overrides=["identify.read_codes=false"])
    report = pipeline.run(ws, cfg, log=lambda *a: None)
    assert report["reconstruct"] == "ran" and report["model"] == "ran" and report["inventory"] == "ran"
    assert report["track"].startswith("skipped: the tracks were imported")
    first = inventory(ws)
    assert len(first) == 2

    # a second run does nothing
    again = pipeline.run(ws, cfg, log=lambda *a: None)
    assert all(again[s] == "cached" for s in ("identify", "reconstruct", "model", "inventory"))

    # the model stage dies half-way (after its output is gone): the next run resumes there
    (ws / "models.json").unlink()
    (ws / "inventory.json").unlink()
    import vat.model as model_mod
    real = model_mod.model_workspace

    def killed(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(model_mod, "model_workspace", killed)
    with pytest.raises(KeyboardInterrupt):
        pipeline.run(ws, cfg, log=lambda *a: None)
    assert not (ws / "models.json").exists() and not (ws / ".vat" / "model.done").exists()
    monkeypatch.setattr(model_mod, "model_workspace", real)
    resumed = pipeline.run(ws, cfg, log=lambda *a: None)
    assert resumed["reconstruct"] == "cached" and resumed["model"] == "ran"
    assert inventory(ws) == first


def test_changed_settings_rerun_the_stage(ws):
    cfg = load_config(overrides=["identify.read_codes=false"])
    pipeline.run(ws, cfg, log=lambda *a: None)
    cfg.model.kind = "sphere"
    report = pipeline.run(ws, cfg, log=lambda *a: None)
    assert report["model"] == "ran" and report["reconstruct"] == "cached"
