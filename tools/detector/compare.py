"""Side-by-side detection scores of several models in one run: for each model, a
workspace per survey (symlinks to the survey's ``survey/`` and ``truth/``) gets
``detections/`` from ``vat.detect.detect_workspace`` (skipped where they are already
there), then COCO AP / AP50 / AP75 / AR from ``vat.evaluate_detections`` on those
workspaces and on the held-out photos (``held_out_photos``: every 5th by sorted name), pooled
and apart by ``photo_crowding`` (photos holding at most 20 containers, and the crowded ones)::

    python -m tools.detector compare --out /tmp/det16/score \\
        --model vat/models/container_detector_448.onnx --model vat/models/container_detector_lite0.onnx \\
        /tmp/det_ws/sunny /tmp/det_ws/overcast /tmp/det_ws/yard_rows
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from . import td

KEYS = ("AP", "AP50", "AP75", "AR")


def cmd_compare(a):
    from vat.config import DetectConfig
    from vat.detect import detect_workspace
    from vat.evaluate_detections import evaluate_detections, evaluate_photos_by_crowding, format_tables, held_out_photos
    out = Path(a.out)
    scores, rows = {}, []
    for model in a.model:
        tag = Path(model).stem
        short = tag.replace("container_detector", "cd")[:8]
        scores[tag] = {}
        cfg = DetectConfig(model=str(Path(model).resolve()), tiles=a.tiles)
        for src in a.workspaces:
            src = Path(src).resolve()
            ws = out / tag / src.name
            ws.mkdir(parents=True, exist_ok=True)
            for sub in ("survey", "truth"):
                if not (ws / sub).exists():
                    os.symlink(src / sub, ws / sub)
            if not (ws / "detections").is_dir() or a.redetect:
                info = detect_workspace(ws, cfg, log=lambda *m: None)
                print(f"{tag} {src.name}: {info['images']} images, {info['detections']} detections, "
                      f"{info['ms_per_image']:.1f} ms per image (whole call, this machine as it was)", flush=True)
            res = evaluate_detections(ws)
            scores[tag][src.name] = res["overall"]
            rows += [(f"{src.name}", short, res["overall"])]
        if a.photos:
            # the pooled score, then apart: photos holding a ring-camera view's few containers,
            # and the crowded ones (stacks from above, ships' decks) whose many small boxes
            # weigh most in the pooled one
            for key, res in evaluate_photos_by_crowding(a.photos, cfg, held_out_photos(a.photos)).items():
                scores[tag][key] = res["overall"]
                rows.append((key, short, res["overall"]))
    print(format_tables(rows))
    sets = list(next(iter(scores.values())))
    print("\nAP / AP50 / AP75 / AR")
    print(f"{'set':<12}" + "".join(f"{t:>34}" for t in scores))
    for s in sets:
        cells = ["{AP:.3f} / {AP50:.3f} / {AP75:.3f} / {AR:.3f}".format(**{k: scores[t][s][k] or 0.0 for k in KEYS})
                 for t in scores]
        print(f"{s:<12}" + "".join(f"{c:>34}" for c in cells))
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.json").write_text(json.dumps(scores, indent=1))


def add_args(c):
    c.add_argument("workspaces", nargs="*", help="simulated survey workspaces with truth/")
    c.add_argument("--model", action="append", required=True, help="ONNX model (repeatable)")
    c.add_argument("--out", default="/tmp/vat_det_compare")
    c.add_argument("--photos", default=str(td.PHOTOS), help="labelled photos ('' to skip)")
    c.add_argument("--tiles", type=int, nargs="+", default=[], metavar="N",
                   help="also run each model on N x N tiles of every image (detect.tiles)")
    c.add_argument("--redetect", action="store_true", help="run the detector again where detections exist")
