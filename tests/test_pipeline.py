"""vat run over a workspace: the stages in order, cached, resumable."""
import json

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


def _downstream(name):
    """Stages that read ``name``'s artifacts, directly or through another stage."""
    from vat.workspace import STAGES
    out = {name}
    for s in STAGES:
        if set(s.reads) & out:
            out.add(s.name)
    return out


def test_a_changed_setting_reruns_exactly_the_stages_downstream(tiny_workspace, tmp_path):
    """The stale-cache bug: a stage's key holds its inputs' keys, so changing any stage's
    setting re-runs that stage and everything after it, nothing before it; the result
    equals a fresh run with the same settings."""
    from vat.cli import main
    ws = tmp_path / "ws"
    ws.mkdir()
    (ws / "survey").symlink_to(tiny_workspace / "survey")
    settings = ["identify.read_codes=false"]
    quiet = lambda *a: None  # noqa: E731
    first = pipeline.run(ws, load_config(overrides=settings), log=quiet)
    assert all(first[s] == "ran" for s in pipeline.PIPELINE)
    for change in ("detect.score_threshold=0.35", "track.max_age=4", "identify.tag_size=0.17",
                   "reconstruct.ratio=0.75", "model.cuboid_max_residual=0.2"):
        settings.append(change)
        report = pipeline.run(ws, load_config(overrides=settings), log=quiet)
        rerun = _downstream(change.split(".")[0])
        assert {s for s, r in report.items() if r == "ran"} == rerun, change
        assert all(report[s] == "cached" for s in pipeline.PIPELINE if s not in rerun), change

    # a stage run alone stamps the same way: vat run after it re-runs what it made stale
    sets = sum((["--set", s] for s in settings), [])
    assert main(["model", str(ws), "--kind", "sphere", *sets]) == 0
    report = pipeline.run(ws, load_config(overrides=settings + ["model.kind=sphere"]), log=quiet)
    assert report["model"] == "cached" and report["inventory"] == "ran"
    assert json.loads((ws / "inventory.json").read_text())["model_kind"] == "sphere"
    assert main(["model", str(ws), *sets]) == 0 and main(["inventory", str(ws), *sets]) == 0
    report = pipeline.run(ws, load_config(overrides=settings), log=quiet)
    assert all(r == "cached" for r in report.values())

    fresh = tmp_path / "fresh"
    fresh.mkdir()
    (fresh / "survey").symlink_to(tiny_workspace / "survey")
    pipeline.run(fresh, load_config(overrides=settings), log=quiet)
    assert json.loads((fresh / "inventory.json").read_text()) == json.loads((ws / "inventory.json").read_text())


def test_tracks_from_elsewhere_are_an_outside_input(ws):
    """``vat model WS --tracks DIR`` records DIR in its stamp; ``vat run`` then re-makes the
    model from the workspace's own tracks."""
    from vat.cli import main
    cfg = load_config(overrides=["identify.read_codes=false"])
    pipeline.run(ws, cfg, log=lambda *a: None)
    assert main(["model", str(ws), "--tracks", str(ws / "tracks"), "--set", "identify.read_codes=false"]) == 0
    stamp = json.loads((ws / ".vat" / "model.done").read_text())
    assert stamp["inputs"]["track"].startswith("external:")
    assert pipeline.run(ws, cfg, log=lambda *a: None)["model"] == "ran"


def test_a_second_vat_on_a_busy_workspace_exits_and_a_dead_holder_is_taken_over(ws):
    import os
    import signal
    import subprocess
    import sys
    import time
    holder = subprocess.Popen([sys.executable, "-c",
                               "import sys, time; from vat.workspace import locked\n"
                               "with locked(sys.argv[1]):\n    print('held', flush=True); time.sleep(60)", str(ws)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        r = subprocess.run([sys.executable, "-m", "vat.cli", "inventory", str(ws)], capture_output=True, text=True)
        assert r.returncode == 2 and "Traceback" not in r.stderr
        assert r.stderr.strip() == f"vat: error: {ws}: workspace busy (pid {holder.pid} is running vat on it); " \
                                   "wait for it to finish"
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    t0 = time.time()
    from vat.workspace import locked
    with locked(ws):  # the kernel let go of the dead process's lock
        pass
    assert time.time() - t0 < 5


def test_a_killed_stage_leaves_no_temporary_behind(ws):
    from vat.workspace import locked
    (ws / ".tracks.x1y2.tmp").mkdir()
    (ws / ".inventory.json.abc.tmp.json").write_text("{")
    (ws / "tracks" / ".c0.txt.q.tmp.txt").write_text("1,")
    (ws / ".clouds.old").mkdir()
    with locked(ws):
        pass
    assert not list(ws.glob(".*.tmp*")) and not (ws / ".clouds.old").exists()
    assert not list((ws / "tracks").glob(".*")) and (ws / "tracks" / "c0.txt").exists()
