"""External tracks in place of tracking: MOTChallenge files or CVAT "MOT 1.1" exports per
camera, copied into ``tracks/`` with IDs unique across cameras."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import VatError
from ..mot import read_mot, write_mot
from ..workspace import Workspace
from .sort import IdAllocator


def _find_source(src: Path, cam: str, fmt: str) -> Path | None:
    """The file (or CVAT export) for camera ``cam`` in an import folder, or None."""
    cands = [src / f"{cam}.txt", src / cam / "gt" / "gt.txt", src / cam / f"{cam}.txt"]
    if fmt == "cvat":
        cands = [src / f"{cam}.zip", src / cam, *cands]
    for c in cands:
        if c.is_file() or (fmt == "cvat" and c.is_dir() and c.name == cam
                           and ((c / "gt" / "gt.txt").is_file() or (c / "gt.txt").is_file())):
            return c
    return None


def import_tracks(workspace, src, fmt: str = "mot", label: str | None = None, log=print,
                  tracks_dir=None) -> dict:
    """Uses external tracks in place of tracking (the thesis did so with its ground-truth
    tracks): copies them per camera into ``WORKSPACE/tracks/``.

    in:  src: a folder with one source per camera: ``cN.txt`` (or ``cN/gt/gt.txt``);
         for ``fmt="cvat"`` also CVAT "MOT 1.1" exports ``cN.zip`` or a folder ``cN/``
         (see ``vat.mot.read_cvat_mot``).  Frames count from 1 (frame = survey frame index
         + 1), boxes in raw fisheye pixels.  label: CVAT only, keep that label's boxes.
         A CVAT box flagged "ignored" (conf 0) is left out.
    out: ``tracks/cN.txt`` per camera found, rows ``frame, id, x, y, w, h, score, -1, -1,
         -1``; the IDs are renumbered 1, 2, ... across all cameras (camera by camera, in
         order of first appearance), because per-camera files reuse IDs (ground truth
         numbers containers); ``tracks/import.json`` maps camera and source ID to the new
         ID.  Returns that mapping with counts.
    """
    import json

    from ..io import atomic_dir
    from ..mot import read_cvat_mot
    from ..survey import CAMERA_NAMES, load_survey

    if fmt not in ("mot", "cvat"):
        raise VatError("--format", f"unknown track format {fmt!r} (use mot or cvat)")
    workspace, src = Path(workspace), Path(src)
    if not src.exists():
        raise VatError(src, "tracks to import not found")
    cams = list(CAMERA_NAMES)
    n_frames = None
    if Workspace(workspace).survey.is_dir():
        survey = load_survey(workspace, check_images=False)
        cams = list(survey.cameras)
        n_frames = {f.index + 1 for f in survey.frames}
    found = {cam: _find_source(src, cam, fmt) for cam in cams}
    found = {c: p for c, p in found.items() if p is not None}
    if not found:
        raise VatError(src, f"no per-camera tracks found (expected {cams[0]}.txt .. {cams[-1]}.txt"
                       + (" or CVAT exports cN.zip" if fmt == "cvat" else "") + ")")
    ids = IdAllocator()
    out_rows, mapping = {}, {"source": str(src), "format": fmt, "cameras": {}}
    for cam, path in found.items():
        if fmt == "cvat":
            rows, _ = read_cvat_mot(path, label=label)
            rows = rows[rows[:, 6] != 0]
            score = np.ones(len(rows))
        else:
            rows = read_mot(path)
            score = np.where(rows[:, 6] == -1, 1.0, rows[:, 6])
        if n_frames is not None:
            bad = ~np.isin(rows[:, 0].astype(int), list(n_frames))
            if bad.any():
                raise VatError(path, f"frame {int(rows[bad][0, 0])} is not a survey frame "
                               f"(frames count from 1: survey frame index + 1)")
        order = np.lexsort((rows[:, 1], rows[:, 0]))
        rows, score = rows[order], score[order]
        new_id = {}
        for tid in rows[:, 1].astype(int):
            if tid not in new_id:
                new_id[tid] = ids.next_id()
        out = np.zeros((len(rows), 10))
        out[:, 0] = rows[:, 0]
        out[:, 1] = [new_id[int(t)] for t in rows[:, 1]]
        out[:, 2:6] = rows[:, 2:6]
        out[:, 6] = score
        out[:, 7:] = -1
        out_rows[cam] = out
        mapping["cameras"][cam] = {"file": str(path), "rows": int(len(out)),
                                   "ids": {str(k): v for k, v in new_id.items()}}
    missing = [c for c in cams if c not in out_rows]
    if missing:
        log(f"track: no tracks for {', '.join(missing)} in {src}: written empty")
    for cam in missing:
        out_rows[cam] = np.empty((0, 10))
    out_dir = Path(tracks_dir) if tracks_dir else Workspace(workspace).tracks
    with atomic_dir(out_dir) as tmp:
        for cam, rows in out_rows.items():
            write_mot(tmp / f"{cam}.txt", rows)
        (tmp / "import.json").write_text(json.dumps(mapping, indent=1) + "\n")
    log(f"track: imported {sum(len(r) for r in out_rows.values())} boxes of "
        f"{ids.peek - 1} tracks in {len(found)} cameras from {src} -> {out_dir}")
    return mapping
