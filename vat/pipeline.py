"""``vat run``: the stages in order over one workspace, each a function from the previous
stage's artifact on disk to its own.  A finished stage leaves a stamp in
``WORKSPACE/.vat/`` holding the configuration it ran with; a re-run skips stages whose
stamp matches, so an interrupted run resumes from the last finished stage."""
from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import time
from dataclasses import dataclass
from pathlib import Path

from .config import Config
from .errors import VatError
from .io import write_text
from .survey import load_survey


@dataclass(frozen=True)
class Stage:
    name: str
    entry: str  # "module:function", called as function(workspace, cfg, log=...)
    needs: tuple  # artifacts (relative to the workspace) that must exist first
    makes: tuple  # artifacts it writes
    config_section: str | None  # the Config section passed to the stage (None: none)


STAGES = (
    Stage("undistort", "vat.undistort:undistort_workspace", ("survey",), ("undistorted",), "undistort"),
    Stage("detect", "vat.detect:detect_workspace", ("survey",), ("detections",), "detect"),
    Stage("track", "vat.track:track_workspace", ("detections",), ("tracks",), "track"),
    Stage("identify", "vat.identify:identify_workspace", ("tracks",), ("tags.json",), "identify"),
    Stage("reconstruct", "vat.reconstruct:reconstruct", ("tracks",), ("sparse", "clouds"), "reconstruct"),
    Stage("model", "vat.model:model_workspace", ("clouds",), ("models.json",), "model"),
    Stage("inventory", "vat.inventory:inventory_workspace", ("models.json",), ("inventory.json",), None),
)


def stage_function(stage: Stage):
    """The stage's function, or None where this version of vat does not have it yet."""
    mod, func = stage.entry.split(":")
    if importlib.util.find_spec(mod) is None:
        return None
    return getattr(importlib.import_module(mod), func, None)


def _stamp_key(stage: Stage, cfg: Config) -> str:
    section = cfg.to_dict()[stage.config_section] if stage.config_section else {}
    return hashlib.sha256(json.dumps(section, sort_keys=True).encode()).hexdigest()[:16]


def run(workspace, cfg: Config | None = None, log=print) -> dict:
    """Run every available stage in order; returns {stage: 'ran' | 'cached' | reason}."""
    workspace = Path(workspace)
    cfg = cfg or Config()
    survey = load_survey(workspace)
    log(f"run: survey {workspace / 'survey'}: {len(survey.frames)} frames, {survey.n_images} images, "
        f"cameras {', '.join(survey.cameras)}")
    stamps = workspace / ".vat"
    report = {}
    imported = workspace / "tracks" / "import.json"
    for stage in STAGES:
        if imported.is_file() and stage.name in ("undistort", "detect", "track"):
            report[stage.name] = "skipped: the tracks were imported (tracks/import.json)"
            continue
        fn = stage_function(stage)
        if fn is None:
            report[stage.name] = "not available in this version"
            continue
        missing = [n for n in stage.needs if not (workspace / n).exists()]
        if missing:
            report[stage.name] = f"skipped: needs {', '.join(missing)}"
            continue
        key = _stamp_key(stage, cfg)
        stamp = stamps / f"{stage.name}.done"
        if stamp.is_file() and stamp.read_text().strip() == key and all((workspace / m).exists() for m in stage.makes):
            report[stage.name] = "cached"
            log(f"run: {stage.name}: already done, skipped")
            continue
        log(f"run: {stage.name} ...")
        stamp.unlink(missing_ok=True)  # a stage killed from here on leaves no stamp behind
        t0 = time.time()
        if stage.config_section:
            fn(workspace, getattr(cfg, stage.config_section), log=log)
        else:
            fn(workspace, log=log)
        write_text(stamp, key + "\n")
        report[stage.name] = "ran"
        log(f"run: {stage.name} done in {time.time() - t0:.1f} s")
    ran = [s for s, r in report.items() if r in ("ran", "cached")]
    log("run: stages run: " + (", ".join(ran) if ran else "none beyond checking the survey"))
    for s, r in report.items():
        if r not in ("ran", "cached"):
            log(f"run: {s}: {r}")
    return report


def require(workspace, artifact: str, hint: str):
    p = Path(workspace) / artifact
    if not p.exists():
        raise VatError(p, f"not found ({hint})")
    return p
