"""The workspace contract: the one place that names every artifact a stage reads or
writes, reads them back with their shape checked, and keeps the stamps that say which
finished stage made them from what.

A workspace is a folder::

    survey/            the input (rig.yaml, frames.csv, images/)         vat.survey
    truth/             optional ground truth (simulated surveys)
    undistorted/       pinhole images (``vat undistort`` only)           vat.undistort
    detections/cN.json COCO results per camera                           vat.detect
    tracks/cN.txt      MOTChallenge tracks per camera (+ import.json)    vat.track
    tags.json          AprilTags per track; codes.json: ISO 6346 codes   vat.identify
    sparse/            the COLMAP model; clouds/: per-track PLY + index  vat.reconstruct
    models.json        container models                                  vat.model
    inventory.json     + .csv, .geojson, export/*.ply                    vat.inventory
    report/            pictures and metrics                              vat.view, vat.evaluate
    .vat/STAGE.done    stamps (JSON, see below)

A stage's stamp holds its key: a hash of its configuration section, its code version
(the source of its module or package, and for ``detect`` the model file) and the keys of
the stages it reads, down to the survey's own files.  So a change to any upstream
setting gives every stage downstream of it a new key, and ``vat run`` re-runs exactly
those (the way hloc puts the configuration in an output's name).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import shutil
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from .errors import VatError
from .io import read_json, write_json

SURVEY = "survey"
TRUTH = "truth"
UNDISTORTED = "undistorted"
DETECTIONS = "detections"
TRACKS = "tracks"
TRACK_IMPORT = "tracks/import.json"
TAGS = "tags.json"
CODES = "codes.json"
SPARSE = "sparse"
CLOUDS = "clouds"
CLOUD_INDEX = "clouds/index.json"
MODELS = "models.json"
INVENTORY = "inventory.json"
EXPORT = "export"
REPORT = "report"
STAMPS = ".vat"


@dataclass(frozen=True)
class Stage:
    name: str
    entry: str  # "module:function", called as function(workspace, cfg_section, log=...)
    reads: tuple  # the stages whose artifacts it reads (their keys are part of its key)
    needs: tuple  # artifacts (relative to the workspace) that must exist first
    makes: tuple  # artifacts it writes
    config_section: str | None  # the Config section it runs with (None: none)
    code: tuple  # vat modules or packages (relative to vat/) whose source is its code version


STAGES = (
    Stage("undistort", "vat.undistort:undistort_workspace", (), (SURVEY,), (UNDISTORTED,), "undistort",
          ("undistort.py",)),
    Stage("detect", "vat.detect:detect_workspace", (), (SURVEY,), (DETECTIONS,), "detect", ("detect", "undistort.py")),
    Stage("track", "vat.track:track_workspace", ("detect",), (DETECTIONS,), (TRACKS,), "track", ("track",)),
    Stage("identify", "vat.identify:identify_workspace", ("track",), (TRACKS,), (TAGS,), "identify",
          ("identify.py", "tags.py", "codes.py")),
    Stage("reconstruct", "vat.reconstruct:reconstruct", ("track",), (TRACKS,), (SPARSE, CLOUDS), "reconstruct",
          ("reconstruct",)),
    Stage("model", "vat.model:model_workspace", ("track", "identify", "reconstruct"), (CLOUDS,), (MODELS,),
          "model", ("model",)),
    Stage("inventory", "vat.inventory:inventory_workspace", ("reconstruct", "model"), (MODELS,), (INVENTORY,),
          None, ("inventory.py",)),
)
STAGE_BY_NAME = {s.name: s for s in STAGES}
SHARED_CODE = ("geometry.py", "io.py", "images.py", "survey.py", "mot.py", "iso6346.py", "unionfind.py")
"""Modules every stage runs code from: part of every stage's code version."""
PIPELINE = ("detect", "track", "identify", "reconstruct", "model", "inventory")
"""What ``vat run`` runs.  ``undistort`` is not in it: the detector undistorts in memory
when ``detect.image`` asks for it, so the pinhole images on disk are for people and other
tools (``vat undistort``), not for a later stage."""
IMPORTED_STAGES = ("detect", "track")  # replaced by imported tracks (tracks/import.json)

VAT_DIR = Path(__file__).resolve().parent


class Workspace:
    """Paths of one workspace's artifacts."""

    def __init__(self, root):
        self.root = Path(root)

    def __truediv__(self, rel) -> Path:
        return self.root / rel

    @property
    def survey(self) -> Path:
        return self.root / SURVEY

    @property
    def truth(self) -> Path:
        return self.root / TRUTH

    @property
    def undistorted(self) -> Path:
        return self.root / UNDISTORTED

    @property
    def detections(self) -> Path:
        return self.root / DETECTIONS

    def detections_file(self, cam: str) -> Path:
        return self.detections / f"{cam}.json"

    @property
    def tracks(self) -> Path:
        return self.root / TRACKS

    def tracks_file(self, cam: str) -> Path:
        return self.tracks / f"{cam}.txt"

    @property
    def track_import(self) -> Path:
        return self.root / TRACK_IMPORT

    @property
    def tags(self) -> Path:
        return self.root / TAGS

    @property
    def codes(self) -> Path:
        return self.root / CODES

    @property
    def sparse(self) -> Path:
        return self.root / SPARSE

    @property
    def clouds(self) -> Path:
        return self.root / CLOUDS

    @property
    def cloud_index(self) -> Path:
        return self.root / CLOUD_INDEX

    @property
    def models(self) -> Path:
        return self.root / MODELS

    @property
    def inventory(self) -> Path:
        return self.root / INVENTORY

    @property
    def export(self) -> Path:
        return self.root / EXPORT

    @property
    def report(self) -> Path:
        return self.root / REPORT

    @property
    def stamps(self) -> Path:
        return self.root / STAMPS

    def stamp(self, stage: str) -> Path:
        return self.stamps / f"{stage}.done"


def workspace(root) -> Workspace:
    return root if isinstance(root, Workspace) else Workspace(root)


# ------------------------------------------------------------------------- readers


def _read(path: Path, stage: str):
    """A stage's JSON artifact; VatError naming the file when it is missing or not JSON."""
    if path.is_dir():
        raise VatError(path, "is a folder, expected a JSON file")
    if not path.is_file():
        raise VatError(path, f"not found: run `vat {stage}` first")
    return read_json(path, "file")


def _require(doc, path, key: str, kind: type, what: str):
    if not isinstance(doc, dict) or key not in doc:
        raise VatError(path, f"not a {what} file (no '{key}' field)")
    if not isinstance(doc[key], kind):
        raise VatError(f"{path}: field '{key}'", f"expected a {kind.__name__}, got {type(doc[key]).__name__}")
    return doc[key]


def read_models(root) -> dict:
    """``models.json``: ``{"kind", "containers": [model, ...]}``."""
    p = workspace(root).models
    doc = _read(p, "model")
    containers = _require(doc, p, "containers", list, "models")
    for i, m in enumerate(containers):
        if not isinstance(m, dict) or not isinstance(m.get("center"), list):
            raise VatError(f"{p}: containers[{i}]", "not a container model (needs a 'center' list)")
    return doc


def read_inventory(path) -> dict:
    """An ``inventory.json`` (a workspace folder or the file itself)."""
    p = Path(path)
    if p.is_dir():
        p = workspace(p).inventory
    doc = _read(p, "inventory")
    items = _require(doc, p, "containers", list, "inventory")
    for i, it in enumerate(items):
        if not isinstance(it, dict) or not isinstance(it.get("center"), list) or len(it["center"]) != 3:
            raise VatError(f"{p}: containers[{i}]", "not an inventory row (needs a 3-value 'center')")
    return doc


def read_cloud_index(root) -> dict:
    """``clouds/index.json``'s ``tracks``: track name -> {"file", ...}."""
    p = workspace(root).cloud_index
    doc = _read(p, "reconstruct")
    tracks = _require(doc, p, "tracks", dict, "cloud index")
    for name, meta in tracks.items():
        if not isinstance(meta, dict) or not isinstance(meta.get("file"), str):
            raise VatError(f"{p}: tracks.{name}", "needs a 'file' naming the track's PLY")
        if not isinstance(meta.get("camera"), str) or not isinstance(meta.get("track_id"), int):
            raise VatError(f"{p}: tracks.{name}", "needs its 'camera' (c0..c4) and integer 'track_id'")
        if not (p.parent / meta["file"]).is_file():
            raise VatError(f"{p}: tracks.{name}", f"its cloud {meta['file']} is missing from {p.parent}")
    return tracks


def read_tracks(tracks_dir, cameras, require_any: bool = True) -> dict:
    """Per camera the MOTChallenge rows (frame, id, x, y, w, h, ...) of ``tracks_dir/cN.txt``
    (:func:`vat.mot.read_mot`); cameras without a file are absent.  VatError when the folder
    is missing, or (``require_any``) holds no file for any of ``cameras``."""
    from .mot import read_mot
    tracks_dir = Path(tracks_dir)
    if not tracks_dir.is_dir():
        raise VatError(tracks_dir, "tracks folder not found (expected one MOTChallenge file per camera, c0.txt ...)")
    out = {cam: read_mot(tracks_dir / f"{cam}.txt") for cam in cameras if (tracks_dir / f"{cam}.txt").is_file()}
    if require_any and not out:
        raise VatError(tracks_dir, f"no track files for the rig's cameras ({', '.join(f'{c}.txt' for c in cameras)})")
    return out


def read_identities(path) -> list[dict]:
    """``tags.json`` or ``codes.json``'s per-track rows (an empty list when absent)."""
    p = Path(path)
    if not p.exists():
        return []
    doc = _read(p, "identify")
    rows = _require(doc, p, "tracks", list, "identities")
    for i, r in enumerate(rows):
        if not isinstance(r, dict):
            raise VatError(f"{p}: tracks[{i}]", "expected an object")
    return rows


# -------------------------------------------------------------------------- stamps


def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _file_digest(paths) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(str(p.name).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


_CODE_CACHE: dict[str, str] = {}


def code_version(stage: Stage, cfg=None) -> str:
    """Hash of the stage's source files (and, for detect, of the model file it runs)."""
    from . import __version__
    files = []
    for rel in stage.code + SHARED_CODE:
        p = VAT_DIR / rel
        if not p.exists() and not p.suffix:
            p = p.with_suffix(".py")  # a stage module not (yet) a package
        files += sorted(p.rglob("*.py")) if p.is_dir() else [p]
    key = stage.name + ":" + ",".join(str(f) for f in files)
    if key not in _CODE_CACHE:
        _CODE_CACHE[key] = _file_digest([f for f in files if f.is_file()])
    parts = [__version__, _CODE_CACHE[key]]
    if stage.name == "detect" and cfg is not None:
        from .detect import model_path
        m = model_path(cfg.detect)
        parts.append(_file_digest([m]) if m.is_file() else f"missing:{m}")
    return "-".join(parts)


def survey_key(root) -> str:
    """The survey's own files (rig and frame list; the images are named by them)."""
    s = workspace(root).survey
    return _file_digest([p for p in (s / "rig.yaml", s / "frames.csv") if p.is_file()])


def imported_tracks_key(root) -> str:
    """Key of imported tracks: their content."""
    t = workspace(root).tracks
    return "import-" + _file_digest(sorted(t.glob("*.txt")) + [t / "import.json"])


def config_section(stage: Stage, cfg) -> dict:
    """The settings a stage runs with: its section (detect on undistorted images also
    depends on the undistortion's)."""
    section = dataclasses.asdict(getattr(cfg, stage.config_section)) if stage.config_section else {}
    if stage.name == "detect" and section.get("image") == "undistorted":
        section["undistort"] = dataclasses.asdict(cfg.undistort)
    return section


def stage_stamp(root, stage: Stage, cfg, external: dict | None = None) -> dict:
    """The stamp a run of ``stage`` with ``cfg`` over the workspace's current inputs would
    write: the input stages' keys come from their stamps; ``external`` names inputs that
    came from elsewhere (``{"track": "external:DIR"}`` for ``--tracks DIR``)."""
    ws = workspace(root)
    inputs = {name: current_key(ws, name) for name in stage.reads}
    inputs.update(external or {})
    stamp = {"stage": stage.name, "config": config_section(stage, cfg), "code": code_version(stage, cfg),
             "survey": survey_key(ws), "inputs": inputs}
    stamp["key"] = _hash(stamp)
    return stamp


def read_stamp(root, name: str) -> dict | None:
    p = workspace(root).stamp(name)
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return {"key": "unreadable"}
    return doc if isinstance(doc, dict) and "key" in doc else {"key": "unreadable"}


def current_key(root, name: str) -> str | None:
    """The key of the artifacts stage ``name`` left in the workspace: its stamp's key, or
    for imported tracks their content's hash; None when it has not run."""
    ws = workspace(root)
    if name in IMPORTED_STAGES and ws.track_import.is_file():
        return imported_tracks_key(ws) if name == "track" else "imported"
    s = read_stamp(ws, name)
    return s["key"] if s else None


def write_stamp(root, stamp: dict) -> None:
    write_json(workspace(root).stamp(stamp["stage"]), stamp)


def clear_stamp(root, name: str) -> None:
    workspace(root).stamp(name).unlink(missing_ok=True)


def why_stale(old: dict | None, new: dict) -> str | None:
    """Why a stage must run again (None: its stamp matches)."""
    if old is None:
        return "not run yet"
    if old.get("key") == new["key"]:
        return None
    if "config" not in old:
        return "stamp from an older vat"
    if old["config"] != new["config"]:
        changed = [f"{new['stage']}.{k}: {old['config'].get(k)!r} -> {v!r}"
                   for k, v in new["config"].items() if old["config"].get(k) != v]
        return "settings changed (" + ", ".join(changed) + ")"
    if old.get("survey") != new["survey"]:
        return "the survey changed"
    for k, v in new["inputs"].items():
        if old.get("inputs", {}).get(k) != v:
            return f"its input from {k} changed"
    if old.get("code") != new["code"]:
        return "vat's code for it changed" + (" (or the detector model)" if new["stage"] == "detect" else "")
    return "stamp differs"


# ------------------------------------------------------------------------- the lock

_HELD: dict[str, list] = {}  # lock path -> [open file, depth]: re-entrant within one process
TEMP_NAME = re.compile(r"^\..+\.(tmp(\.\w+)?|old)$")  # io.atomic_path / atomic_dir's temporary names
INPUT_FOLDERS = (SURVEY, TRUTH)  # the user's: never cleaned


@contextmanager
def locked(root):
    """Hold the workspace's lock (``.vat/lock``, an fcntl lock) while stages write to it:
    a second vat on the same workspace exits with "workspace busy (pid N)" instead of
    running the same stages at once.  The kernel drops the lock when its process dies, so
    a killed run's lock is simply taken over.  On taking it, temporary files that a killed
    stage left behind are removed."""
    import fcntl
    ws = workspace(root)
    path = ws.stamps / "lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    key = str(path.resolve())
    if key in _HELD:
        _HELD[key][1] += 1
        try:
            yield
        finally:
            _HELD[key][1] -= 1
        return
    fh = open(path, "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        pid = fh.read().strip() or "unknown"
        fh.close()
        raise VatError(ws.root, f"workspace busy (pid {pid} is running vat on it); wait for it to finish") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"{os.getpid()}\n")
    fh.flush()
    _HELD[key] = [fh, 1]
    try:
        clean_temporaries(ws)
        yield
    finally:
        del _HELD[key]
        fh.close()


def clean_temporaries(root) -> list[Path]:
    """Remove the temporary files and folders (``.NAME.XXXX.tmp``, ``.NAME.old``) a killed
    stage left in the workspace and its stage folders (never in survey/ or truth/)."""
    ws = workspace(root)
    removed = []
    folders = [ws.root] + [p for p in ws.root.iterdir() if p.is_dir() and not p.is_symlink()
                           and p.name not in INPUT_FOLDERS and not TEMP_NAME.match(p.name)]
    for d in folders:
        for p in d.iterdir():
            if TEMP_NAME.match(p.name):
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
                else:
                    p.unlink(missing_ok=True)
                removed.append(p)
    return removed
