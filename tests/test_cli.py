"""The command line as a user meets it, including one small end-to-end survey."""
import subprocess
import sys

from vat.cli import main

from conftest import SCENES, shared


def run(*args):
    return subprocess.run([sys.executable, "-m", "vat.cli", *map(str, args)], capture_output=True, text=True)


def test_help_lists_the_stages():
    r = run("--help")
    assert r.returncode == 0
    for word in ("simulate", "run", "track", "evaluate", "demo", "undistort -> detect -> track"):
        assert word in r.stdout


def test_errors_are_one_line(tmp_path):
    r = run("simulate", tmp_path / "missing.yaml", tmp_path / "ws")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == f"vat: error: {tmp_path / 'missing.yaml'}: scene file not found"
    r = run("run", tmp_path, "--set", "track.nope=1")
    assert r.returncode == 2 and "unknown setting 'track.nope'" in r.stderr


def test_end_to_end_tiny_survey(tmp_path, capsys):
    """Simulate a survey, check it, run the pipeline on it; re-running the demo reuses it."""
    ws = tmp_path / "demo"
    assert main(["demo", "--scene", "tiny", "--workspace", str(ws)]) == 0
    out = capsys.readouterr().out
    assert "simulate: wrote" in out and "run: stages run:" in out
    assert (ws / "survey" / "frames.csv").is_file() and (ws / "truth" / "boxes.json").is_file()
    assert main(["demo", "--scene", "tiny", "--workspace", str(ws)]) == 0
    assert "reusing the simulated survey" in capsys.readouterr().out
    assert main(["check", str(ws)]) == 0
    # simulate refuses to overwrite without being told to
    assert main(["simulate", str(SCENES / "tiny.yaml"), str(ws)]) == 2


def test_track_a_mot_detection_file(tmp_path):
    det = shared("mot", "TUD-Campus", "det.txt")
    gt = shared("mot", "TUD-Campus", "gt.txt")
    out = tmp_path / "tracks.txt"
    r = run("track", "--mot-det", det, "--out", out, "--preset", "sort")
    assert r.returncode == 0, r.stderr
    r = run("evaluate", "--mot-gt", gt, "--mot-res", out)
    assert r.returncode == 0 and "62.7" in r.stdout


def test_tags_and_codes_on_plain_images(tmp_path):
    import json
    import shutil
    r = run("tags", "--images", shared("apriltag", "apriltag-test"), "--out", tmp_path / "tags.json")
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "tags.json").read_text())
    assert sum(len(im["tags"]) for im in doc["images"]) == 47
    folder = tmp_path / "one"
    folder.mkdir()
    src = sorted(shared("iso6346", "gate-photos").glob("*/*.jpg"))[0]
    shutil.copy(src, folder / src.name)
    r = run("read-codes", "--images", folder, "--out", tmp_path / "codes.json")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "codes.json").read_text())["images"][0]["file_name"] == src.name
    r = run("tags", "--images", tmp_path / "nowhere", "--out", tmp_path / "x.json")
    assert r.returncode == 2 and "image folder not found" in r.stderr


def test_vat_error_survives_a_worker_process():
    """Render workers raise VatError; it must cross the process boundary intact, not as an
    unpicklable error that hangs the pool."""
    import multiprocessing as mp
    import pickle

    from vat.errors import VatError
    e = pickle.loads(pickle.dumps(VatError("scene.yaml", "containers A and B overlap")))
    assert (type(e), e.where, e.message, str(e)) == (VatError, "scene.yaml", "containers A and B overlap",
                                                     "scene.yaml: containers A and B overlap")
    with mp.get_context("fork").Pool(1) as pool:
        try:
            pool.apply(_raise_vat_error)
        except VatError as got:
            assert str(got) == "frame 3: no image"
        else:
            raise AssertionError("no error")


def _raise_vat_error():
    from vat.errors import VatError
    raise VatError("frame 3", "no image")


def test_every_stage_with_tasks_takes_the_cluster_options():
    """The stages whose work runs as Dask tasks all take --workers and --scheduler (the
    model stage's tasks came later than its command line)."""
    from vat.cli import build_parser
    parser = build_parser()
    for stage in ("run", "detect", "track", "identify", "reconstruct", "model"):
        args = parser.parse_args([stage, "ws", "--workers", "1", "--scheduler", "tcp://127.0.0.1:8786"])
        assert args.dask_workers == 1 and args.scheduler == "tcp://127.0.0.1:8786", stage
