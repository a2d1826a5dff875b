"""Bad input as users make it, each on a copy of the tiny survey: every one gives exit code
2, one line on stderr naming the file, frame or field, no traceback, and leaves no new file
in the workspace (the user's own files untouched).  Also the kill -9 resume property."""
import csv
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
import zlib

import pytest

from vat.cli import main

QUIET = ["--set", "identify.read_codes=false"]


@pytest.fixture(scope="module")
def finished(tiny_workspace, tmp_path_factory):
    """A tiny workspace the pipeline has run on (imported truth tracks, no OCR: fast)."""
    from vat.config import load_config
    from vat.pipeline import run
    from vat.track import import_tracks
    ws = tmp_path_factory.mktemp("finished") / "ws"
    shutil.copytree(tiny_workspace / "survey", ws / "survey")
    shutil.copytree(tiny_workspace / "truth", ws / "truth")
    import_tracks(ws, tiny_workspace / "truth" / "mot", log=lambda *a: None)
    run(ws, load_config(overrides=["identify.read_codes=false"]), log=lambda *a: None)
    return ws


def snapshot(ws):
    """Every path under the workspace with its size and modification time (the lock file
    aside: it is how two vats on one workspace know of each other)."""
    out = {}
    for root, dirs, files in os.walk(ws, followlinks=False):
        for name in dirs + files:
            p = os.path.join(root, name)
            rel = os.path.relpath(p, ws)
            if rel in (".vat", os.path.join(".vat", "lock")):
                continue
            st = os.lstat(p)
            out[rel] = (st.st_size, st.st_mtime_ns) if not os.path.isdir(p) or os.path.islink(p) else None
    return out


def first_image(ws, cam="c2"):
    rows = list(csv.reader(open(ws / "survey" / "frames.csv")))
    return ws / "survey" / rows[1][rows[0].index(cam)]


def set_cell(ws, value, cam="c2"):
    p = ws / "survey" / "frames.csv"
    rows = list(csv.reader(open(p)))
    rows[1][rows[0].index(cam)] = value
    with open(p, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)


def png_header(w, h):
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))  # noqa: E731
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) + chunk(b"IEND", b"")


def jpeg_bomb_header(w, h):
    """A JPEG start (SOI, a baseline SOF0 claiming w x h) and nothing else."""
    sof = struct.pack(">HBHHB", 11, 8, h, w, 1) + bytes([1, 0x11, 0])
    return b"\xff\xd8" + b"\xff\xc0" + sof + b"\xff\xd9"


# (name, how to spoil the workspace, the command after "vat", a fragment the one line must hold)
def _bomb_png(ws):
    first_image(ws).write_bytes(png_header(30000, 30000))


def _bomb_jpeg(ws):
    first_image(ws).write_bytes(jpeg_bomb_header(65000, 65000))


def _rig_latin1(ws):
    p = ws / "survey" / "rig.yaml"
    p.write_bytes(p.read_bytes() + "# caméra\n".encode("latin-1"))


def _frames_latin1(ws):
    p = ws / "survey" / "frames.csv"
    p.write_bytes(p.read_bytes().replace(b"images/c0/000000", b"images/c0/\xe9\xe90000"))


def _truncate(ws):
    p = first_image(ws)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def _write(rel, data):
    def spoil(ws):
        p = ws / rel
        if p.is_dir():
            shutil.rmtree(p)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data if isinstance(data, bytes) else data.encode())
    return spoil


def _cell(value):
    return lambda ws: set_cell(ws, value)


def _link_out(ws):
    img = first_image(ws)
    outside = ws.parent / f"outside-{ws.name}.jpg"
    shutil.move(img, outside)
    img.symlink_to(outside)


def _image_folder(ws):
    img = first_image(ws)
    img.unlink()
    img.mkdir()


def _nothing(ws):
    pass


CASES = [
    ("png bomb", _bomb_png, ["check", "{ws}"], "30000x30000"),
    ("jpeg bomb", _bomb_jpeg, ["check", "{ws}"], "65000x65000"),
    ("rig not utf-8", _rig_latin1, ["check", "{ws}"], "rig.yaml: not UTF-8"),
    ("frames not utf-8", _frames_latin1, ["check", "{ws}"], "frames.csv: not UTF-8"),
    ("truncated jpeg, full check", _truncate, ["check", "{ws}", "--full"], "truncated JPEG"),
    ("truncated jpeg, first decoding stage", _truncate, ["identify", "{ws}", *QUIET], "truncated JPEG"),
    ("models.json not json", _write("models.json", "{\"kind\": "), ["inventory", "{ws}"], "models.json: not valid JSON"),
    ("models.json a list", _write("models.json", "[1, 2]"), ["inventory", "{ws}"], "models.json: not a models file"),
    ("models.json bad row", _write("models.json", '{"containers": [{"id": 1}]}'), ["inventory", "{ws}"],
     "containers[0]"),
    ("inventory.json corrupt", _write("inventory.json", "nope"), ["diff", "{ws}", "{ws}", "--out", "{tmp}/d"],
     "inventory.json: not valid JSON"),
    ("inventory.json wrong shape", _write("inventory.json", '{"containers": {}}'), ["evaluate", "{ws}"],
     "field 'containers'"),
    ("cloud index corrupt", _write("clouds/index.json", "{"), ["model", "{ws}"], "index.json: not valid JSON"),
    ("cloud index wrong shape", _write("clouds/index.json", '{"tracks": {"c0:1": {}}}'), ["model", "{ws}"],
     "tracks.c0:1"),
    ("tags.json wrong shape", _write("tags.json", '{"tracks": 3}'), ["model", "{ws}"], "tags.json: field 'tracks'"),
    ("detections not json", _write("detections/c0.json", "[{"), ["track", "{ws}"], "c0.json"),
    ("config a list", _write("../preset.yaml", "- a\n- b\n"), ["run", "{ws}", "--config", "{tmp}/preset.yaml"],
     "not a list"),
    ("config missing", _nothing, ["run", "{ws}", "--config", "no_such_preset"], "config preset not found"),
    ("--set on a method", _nothing, ["run", "{ws}", "--set", "to_dict.x=1"], "unknown config section 'to_dict'"),
    ("check reads the settings", _nothing, ["check", "{ws}", "--set", "detect.score_threshld=0.5"],
     "unknown setting 'detect.score_threshld'"),
    ("a file where tracks/ goes", _write("tracks", "mine"), ["track", "{ws}", "--import", "{ws}/truth/mot"],
     "tracks: is a file"),
    ("a file where undistorted/ goes", _write("undistorted", "mine"), ["undistort", "{ws}"], "undistorted: is a file"),
    ("a file where detections/ goes", _write("detections", "mine"), ["detect", "{ws}"], "detections: is a file"),
    ("a file where .vat/ goes", _write(".vat", "mine"), ["run", "{ws}"], ".vat"),
    ("--out under a file", _write("../afile", "x"), ["detect", "--images", "{ws}/survey/images/c0",
                                                      "--out", "{tmp}/afile/out.json"], "afile: is a file"),
    ("image path with ..", _cell("../../x.jpg"), ["check", "{ws}"], "leaves the survey folder"),
    ("absolute image path", _cell("/etc/hostname"), ["check", "{ws}"], "leaves the survey folder"),
    ("image link out of the survey", _link_out, ["check", "{ws}"], "outside the survey folder"),
    ("image that is a folder", _image_folder, ["check", "{ws}"], "is a folder, not an image"),
    ("no survey", _write("survey", "x"), ["run", "{ws}"], "survey"),
    ("unknown stage input", _nothing, ["model", "{ws}", "--tracks", "{tmp}/nothing"], "nothing"),
]


@pytest.mark.parametrize("name, spoil, argv, fragment", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_writes_nothing(finished, tmp_path, capsys, name, spoil, argv, fragment):
    ws = tmp_path / "ws"
    shutil.copytree(finished, ws, symlinks=True)
    spoil(ws)
    before = snapshot(ws)
    args = [a.format(ws=ws, tmp=tmp_path) for a in argv]
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2, (name, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vat: error: "), err
    assert "Traceback" not in err and fragment in lines[0], lines[0]
    after = snapshot(ws)
    assert set(after) - set(before) == set(), "new files in the workspace"
    gone = set(before) - set(after)
    assert all(p.startswith(".vat" + os.sep) and p.endswith(".done") for p in gone), gone  # a failed stage's stamp
    assert {p: after[p] for p in after} == {p: before[p] for p in after}, "a file changed"


def test_read_only_workspace(finished, tmp_path):
    if os.geteuid() == 0:
        pytest.skip("root writes through file permissions; a read-only workspace cannot be made here")
    ws = tmp_path / "ws"
    shutil.copytree(finished, ws, symlinks=True)
    (ws / "models.json").unlink()
    os.chmod(ws, 0o555)
    try:
        r = subprocess.run([sys.executable, "-m", "vat.cli", "model", str(ws)], capture_output=True, text=True)
    finally:
        os.chmod(ws, 0o755)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "permission" in r.stderr.lower()


def test_outputs_get_the_usual_file_modes(finished):
    """Written through a temporary file (mode 0600), an output still gets 0666 less the
    umask, so a colleague's viewer can open it."""
    mask = os.umask(0o022)
    os.umask(mask)
    for rel in ("models.json", "inventory.json", "clouds", "tracks"):
        mode = (finished / rel).stat().st_mode & 0o777
        want = (0o777 if (finished / rel).is_dir() else 0o666) & ~mask
        assert mode == want, (rel, oct(mode))


def _vat_run(ws, *extra):
    return subprocess.Popen([sys.executable, "-m", "vat.cli", "run", str(ws), *QUIET, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _kill_when(ws, line_start):
    p = _vat_run(ws)
    for line in p.stdout:
        if line.startswith(line_start):
            time.sleep(0.3)
            os.kill(p.pid, signal.SIGKILL)
            break
    p.wait()
    return p.returncode


def test_kill_minus_9_at_two_points_then_resume_gives_the_same_inventory(tiny_workspace, tmp_path):
    """A run killed inside reconstruct and then inside model resumes to the inventory a run
    never killed gives (the runs are deterministic)."""
    from vat.track import import_tracks
    runs = {}
    for name in ("killed", "clean"):
        ws = tmp_path / name
        ws.mkdir()
        (ws / "survey").symlink_to(tiny_workspace / "survey")
        import_tracks(ws, tiny_workspace / "truth" / "mot", log=lambda *a: None)
        runs[name] = ws
    killed = runs["killed"]
    assert _kill_when(killed, "reconstruct: ") == -signal.SIGKILL
    assert not (killed / ".vat" / "reconstruct.done").exists()
    assert _kill_when(killed, "run: model") == -signal.SIGKILL
    assert (killed / ".vat" / "reconstruct.done").exists() and not (killed / "models.json").exists()
    out, _ = _vat_run(killed).communicate()
    assert "run: reconstruct: already done" in out and "run: model (" in out
    _vat_run(runs["clean"]).communicate()
    assert (killed / "inventory.json").read_bytes() == (runs["clean"] / "inventory.json").read_bytes()
    assert not [p for p in killed.rglob(".*.tmp*")]
    inv = json.loads((killed / "inventory.json").read_text())
    assert inv["count"] == 2


@pytest.mark.parametrize("errno_, words", [(13, "permission denied (check the permissions"),
                                           (30, "read-only file system (the disk is read-only"),
                                           (28, "no space left on device (the disk is full")])
def test_file_system_refusals_are_one_line(finished, tmp_path, capsys, monkeypatch, errno_, words):
    """What the file system refuses (as a non-root user on a read-only or full disk would
    meet it) comes out as one line naming the path, with what to do."""
    import tempfile
    ws = tmp_path / "ws"
    shutil.copytree(finished, ws, symlinks=True)

    def refuse(*a, dir=None, **k):
        raise OSError(errno_, os.strerror(errno_), str(dir))
    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    assert main(["inventory", str(ws)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"vat: error: {ws}: ") and words in err, err
