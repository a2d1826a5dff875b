"""``vat run``: the stages in order over one workspace, each a function from the previous
stage's artifact on disk to its own.

A finished stage leaves a stamp in ``WORKSPACE/.vat/`` (:mod:`vat.workspace`): its
configuration, its code version and its inputs' keys.  A re-run skips a stage whose stamp
matches and re-runs, saying why, every stage whose settings, code or inputs changed, so an
interrupted run resumes from the last finished stage and a changed setting never reuses
an output made without it.  A stage run on its own (``vat model WS``) goes through
:func:`run_stage` and stamps the same way."""
from __future__ import annotations

import importlib
import importlib.util
import time

from .config import Config
from .parallel import release_memory, workers_for
from .survey import load_survey
from .workspace import (IMPORTED_STAGES, PIPELINE, STAGE_BY_NAME, STAGES, Stage, clear_stamp, locked,  # noqa: F401 (STAGES: for tools)
                        read_stamp, stage_stamp, why_stale, workspace, write_stamp)


def stage_function(stage: Stage):
    """The stage's function, or None where this version of vat does not have it yet."""
    mod, func = stage.entry.split(":")
    if importlib.util.find_spec(mod) is None:
        return None
    return getattr(importlib.import_module(mod), func, None)


def _takes_workers(fn) -> bool:
    import inspect
    try:
        return "workers" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False


def _call(stage: Stage, fn, ws, cfg: Config, log, workers=None, **kwargs):
    if stage.name == "detect":
        kwargs.setdefault("undistort_cfg", cfg.undistort)
    if workers is not None and _takes_workers(fn):
        kwargs["workers"] = workers
    if stage.config_section:
        return fn(ws, getattr(cfg, stage.config_section), log=log, **kwargs)
    return fn(ws, log=log, **kwargs)


def run_stage(workspace_dir, name: str, cfg: Config | None = None, log=print, external_inputs: dict | None = None,
              fn=None, **kwargs):
    """Run one stage and stamp it.  ``external_inputs``: inputs that did not come from this
    workspace's stages (e.g. ``--tracks truth/mot``), recorded in the stamp so a later
    ``vat run`` sees that they differ from the workspace's own and re-runs the stage.
    ``fn`` replaces the stage's function (the same artifact made another way)."""
    ws = workspace(workspace_dir)
    cfg = cfg or Config()
    stage = STAGE_BY_NAME[name]
    stamp = stage_stamp(ws, stage, cfg, external=external_inputs)
    with locked(ws), workers_for(cfg.parallel, log) as workers:
        clear_stamp(ws, name)  # a stage killed from here on leaves no stamp behind
        out = _call(stage, fn or stage_function(stage), ws.root, cfg, log, workers=workers, **kwargs)
        write_stamp(ws, stamp)
    return out


def run(workspace_dir, cfg: Config | None = None, log=print) -> dict:
    """Run every available stage in order, holding the workspace's lock; returns
    {stage: 'ran' | 'cached' | reason}."""
    ws = workspace(workspace_dir)
    survey = load_survey(ws.root)  # before the lock: a wrong folder is named before anything is written to it
    cfg = cfg or Config()
    with locked(ws), workers_for(cfg.parallel, log) as workers:
        return _run(ws, survey, cfg, log, workers)


def _run(ws, survey, cfg: Config, log, workers=None) -> dict:
    log(f"run: survey {ws.survey}: {len(survey.frames)} frames, {survey.n_images} images, "
        f"cameras {', '.join(survey.cameras)}")
    report = {}
    imported = ws.track_import.is_file()
    for name in PIPELINE:
        stage = STAGE_BY_NAME[name]
        if imported and name in IMPORTED_STAGES:
            report[name] = f"skipped: the tracks were imported ({ws.track_import.relative_to(ws.root)})"
            continue
        fn = stage_function(stage)
        if fn is None:
            report[name] = "not available in this version"
            continue
        missing = [n for n in stage.needs if not (ws / n).exists()]
        if missing:
            report[name] = f"skipped: needs {', '.join(missing)}"
            continue
        stamp = stage_stamp(ws, stage, cfg)
        why = why_stale(read_stamp(ws, name), stamp)
        if why is None and not all((ws / m).exists() for m in stage.makes):
            why = "an output is missing"
        if why is None:
            report[name] = "cached"
            log(f"run: {name}: already done, skipped")
            continue
        log(f"run: {name} ({why}) ...")
        clear_stamp(ws, name)  # a stage killed from here on leaves no stamp behind
        t0 = time.time()
        _call(stage, fn, ws.root, cfg, log, workers=workers)
        if workers is not None:
            workers.forget()
        release_memory()
        write_stamp(ws, stamp)
        report[name] = "ran"
        log(f"run: {name} done in {time.time() - t0:.1f} s")
    ran = [s for s, r in report.items() if r in ("ran", "cached")]
    log("run: stages run: " + (", ".join(ran) if ran else "none beyond checking the survey"))
    for s, r in report.items():
        if r not in ("ran", "cached"):
            log(f"run: {s}: {r}")
    return report
