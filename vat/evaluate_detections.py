"""Detection scores: COCO AP, AP50, AP75, AR (pycocotools) of ``WORKSPACE/detections/cN.json``
against ``WORKSPACE/truth/boxes.json``, per camera and overall, printed like the thesis'
table 4.1 / appendix A; and the same on a folder of labelled photos (the held-out part of
``yard-photos/train``).

::

    python -m vat.evaluate_detections WORKSPACE [WORKSPACE ...]
    python -m vat.evaluate_detections --photos /work/shared/data/containers/yard-photos/train

Scores are in raw fisheye pixels (the truth's coordinates) unless ``coords="undistorted"``,
which maps the truth boxes through :mod:`vat.undistort` (boundary sampled densely, bounding
box taken) and scores ``bbox_undistorted``.
"""
from __future__ import annotations

import contextlib
import io
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from .config import DetectConfig, UndistortConfig
from .errors import VatError
from .io import read_json
from .survey import CAMERA_NAMES
from .workspace import Workspace

METRICS = ("AP", "AP50", "AP75", "APs", "APm", "APl", "AR1", "AR10", "AR", "ARs", "ARm", "ARl")


def _coco_tools():
    try:
        from pycocotools.coco import COCO
        from pycocotools.cocoeval import COCOeval
    except ImportError:
        raise VatError("pycocotools", "not installed (pip install pycocotools): needed for COCO detection scores") from None
    return COCO, COCOeval


def coco_scores(truth: dict, dets: list, img_ids=None) -> dict:
    """The 12 COCO bbox metrics (None where COCO has no such object, its -1) of detections
    ``dets`` against the COCO dict ``truth``, over ``img_ids`` (default all images)."""
    COCO, COCOeval = _coco_tools()
    truth = dict(truth)
    truth.setdefault("info", {})
    truth.setdefault("categories", [{"id": 1, "name": "container"}])
    for a in truth.get("annotations", []):
        a.setdefault("iscrowd", 0)
        a.setdefault("area", float(a["bbox"][2] * a["bbox"][3]))
    ids = [im["id"] for im in truth["images"]] if img_ids is None else list(img_ids)
    if not ids:
        return {k: None for k in METRICS}
    idset = set(ids)
    dets = [d for d in dets if d["image_id"] in idset]
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = truth
        gt.createIndex()
        n_gt = len(gt.getAnnIds(imgIds=ids))
        if not dets or n_gt == 0:
            out = {k: (0.0 if dets or n_gt else None) for k in METRICS}
            if n_gt == 0:
                out = {k: None for k in METRICS}
            return out
        dt = gt.loadRes([{k: d[k] for k in ("image_id", "bbox", "score", "category_id")} for d in dets])
        ev = COCOeval(gt, dt, "bbox")
        ev.params.imgIds = ids
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return {k: (None if v < 0 else round(float(v), 4)) for k, v in zip(METRICS, ev.stats)}


def read_coco_results(workspace) -> list[dict]:
    """All ``WORKSPACE/detections/cN.json`` COCO results in one list (as they are on disk;
    the tracker's per-frame boxes are :func:`vat.track.load_detections`)."""
    ws = Workspace(workspace)
    d = ws.detections
    files = [ws.detections_file(c) for c in CAMERA_NAMES if ws.detections_file(c).is_file()]
    if not files:
        raise VatError(d, "no detections (run `vat detect WORKSPACE` first)")
    out = []
    for f in files:
        rows = read_json(f, "detections")
        if not isinstance(rows, list):
            raise VatError(f, "must be a COCO results list")
        for i, r in enumerate(rows):
            if not isinstance(r, dict) or not all(k in r for k in ("image_id", "bbox", "score")):
                raise VatError(f, f"entry {i}: needs image_id, bbox and score")
            r.setdefault("category_id", 1)
        out.extend(rows)
    return out


def _to_undistorted(workspace, truth: dict, dets: list, cfg: UndistortConfig | None):
    from .survey import load_survey
    from .undistort import undistorter
    survey = load_survey(workspace, check_images=False)
    cam_of = {im["id"]: im.get("camera") for im in truth["images"]}
    unds = {c: undistorter(rc.camera, cfg) for c, rc in survey.cameras.items()}
    anns = []
    for a in truth["annotations"]:
        u = unds[cam_of[a["image_id"]]]
        x, y, w, h = a["bbox"]
        b = u.boxes_to_undistorted([[x, y, x + w, y + h]])[0]
        if np.all(np.isfinite(b)):
            anns.append(dict(a, bbox=[float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])],
                             area=float((b[2] - b[0]) * (b[3] - b[1]))))
    out = []
    for d in dets:
        if "bbox_undistorted" in d:
            out.append(dict(d, bbox=d["bbox_undistorted"]))
            continue
        u = unds[cam_of.get(d["image_id"], d.get("camera"))]
        x, y, w, h = d["bbox"]
        b = u.boxes_to_undistorted([[x, y, x + w, y + h]])[0]
        if np.all(np.isfinite(b)):
            out.append(dict(d, bbox=[float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])]))
    return dict(truth, annotations=anns), out


def evaluate_detections(workspace, coords: str = "fisheye", undistort_cfg: UndistortConfig | None = None) -> dict:
    """COCO scores of the workspace's detections: ``{"overall": {AP, AP50, AP75, APs, APm,
    APl, AR1, AR10, AR, ARs, ARm, ARl}, "per_camera": {cam: {...}}, "images", "truth_boxes",
    "detections", "coords"}`` (a metric is None where the truth has no such box)."""
    workspace = Path(workspace)
    truth = read_json(workspace / "truth" / "boxes.json", "truth boxes, COCO")
    if not isinstance(truth, dict) or "images" not in truth or "annotations" not in truth:
        raise VatError(workspace / "truth" / "boxes.json", "not a COCO file (needs images and annotations)")
    dets = read_coco_results(workspace)
    if coords == "undistorted":
        truth, dets = _to_undistorted(workspace, truth, dets, undistort_cfg)
    elif coords != "fisheye":
        raise VatError("coords", f"{coords!r} is not fisheye or undistorted")
    known = {im["id"] for im in truth["images"]}
    stray = sum(1 for d in dets if d["image_id"] not in known)
    per_cam = {}
    for cam in CAMERA_NAMES:
        ids = [im["id"] for im in truth["images"] if im.get("camera") == cam]
        if ids:
            per_cam[cam] = coco_scores(truth, dets, ids)
    return {"overall": coco_scores(truth, dets), "per_camera": per_cam, "images": len(truth["images"]),
            "truth_boxes": len(truth["annotations"]), "detections": len(dets) - stray, "stray_detections": stray,
            "coords": coords}


# ------------------------------------------------------------------ labelled photos


def photo_truth(photos_dir, names=None) -> dict:
    """COCO truth of labelled photos (``<name>__labels.json`` beside ``<name>.jpg``; boxes
    as centre and size in pixels): the ``container`` boxes only (other classes are just
    background); image ids 1.. in sorted file order, as :func:`vat.detect.detect_images`."""
    import cv2
    photos_dir = Path(photos_dir)
    files = sorted(p for p in photos_dir.glob("*.jpg") if (p.parent / f"{p.stem}__labels.json").is_file())
    if names is not None:
        wanted = set(names)
        files = [p for p in files if p.name in wanted]
    if not files:
        raise VatError(photos_dir, "no labelled photos (<name>.jpg with <name>__labels.json)")
    images, anns = [], []
    for i, p in enumerate(files):
        img = cv2.imread(str(p))
        if img is None:
            raise VatError(p, "cannot be read as an image")
        images.append({"id": i + 1, "file_name": p.name, "width": img.shape[1], "height": img.shape[0]})
        lab = read_json(p.parent / f"{p.stem}__labels.json", "labels")
        for obj in lab.get("labels", []):
            if obj.get("label_type") != "box" or obj.get("label_class") != "container":
                continue
            w, h = float(obj["size"]["x"]), float(obj["size"]["y"])
            x, y = float(obj["centre"]["x"]) - w / 2, float(obj["centre"]["y"]) - h / 2
            anns.append({"id": len(anns) + 1, "image_id": i + 1, "category_id": 1, "bbox": [x, y, w, h],
                         "area": w * h, "iscrowd": 0})
    return {"info": {}, "images": images, "annotations": anns, "categories": [{"id": 1, "name": "container"}]}


def photo_split(photos_dir) -> tuple[list[str], list[str]]:
    """The one fixed split of the labelled photos (``NAME.jpg`` with ``NAME__labels.json``):
    (trained on, held out).  Sorted by file name, every 5th (index 4, 9, 14, ...) is held out
    and never trained on; the detector trainer reads its photos through this function."""
    names = sorted(p.name for p in Path(photos_dir).glob("*.jpg") if (p.parent / f"{p.stem}__labels.json").is_file())
    return [n for i, n in enumerate(names) if i % 5 != 4], [n for i, n in enumerate(names) if i % 5 == 4]


def held_out_photos(photos_dir) -> list[str]:
    """The held-out part of :func:`photo_split`."""
    return photo_split(photos_dir)[1]


# A photo with more labelled containers than this is a crowded scene (a terminal's stacks
# from above, a ship's deck): no ring-camera view of the simulated surveys holds more than 8
# (their ``truth/boxes.json``), and 11 of the 45 held-out photos hold 22 to 176, 704 of their
# 835 boxes.  Pooled COCO scores weigh every box alike, so those photos decide the pooled AP.
CROWDED_PHOTO_BOXES = 20


def photo_crowding(photos_dir, names=None, most: int = CROWDED_PHOTO_BOXES) -> tuple[list[str], list[str]]:
    """The labelled photos ``names`` (default all) split by how many containers they hold:
    (at most ``most``, more than ``most``), each in sorted order."""
    truth = photo_truth(photos_dir, names)
    count = {im["id"]: 0 for im in truth["images"]}
    for a in truth["annotations"]:
        count[a["image_id"]] += 1
    few = [im["file_name"] for im in truth["images"] if count[im["id"]] <= most]
    crowded = [im["file_name"] for im in truth["images"] if count[im["id"]] > most]
    return few, crowded


def _detect_photos(photos_dir, cfg: DetectConfig | None, file_names: list, log=None) -> list:
    """:func:`vat.detect.detect_images` on the photos ``file_names``: its results list."""
    from .detect import detect_images
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "det.json"
        detect_images(photos_dir, out, cfg, log=log or (lambda *a: None), names=file_names)
        return json.loads(out.read_text())


def evaluate_photos(photos_dir, detections=None, cfg: DetectConfig | None = None, names=None, log=None) -> dict:
    """COCO scores on labelled photos: ``detections`` a results list or JSON path (matched by
    ``file_name``); None runs :func:`vat.detect.detect_images` with ``cfg`` first."""
    truth = photo_truth(photos_dir, names)
    if detections is None:
        detections = _detect_photos(photos_dir, cfg, [im["file_name"] for im in truth["images"]], log)
    elif not isinstance(detections, list):
        detections = read_json(Path(detections), "detections")
    id_of = {im["file_name"]: im["id"] for im in truth["images"]}
    dets = [dict(d, image_id=id_of[d["file_name"]]) for d in detections if d.get("file_name") in id_of]
    return {"overall": coco_scores(truth, dets), "images": len(truth["images"]), "truth_boxes": len(truth["annotations"]),
            "detections": len(dets)}


def evaluate_photos_by_crowding(photos_dir, cfg: DetectConfig | None = None, names=None, log=None) -> dict:
    """:func:`evaluate_photos` of the labelled photos ``names`` (default all) pooled
    (``"photos"``) and apart by :func:`photo_crowding` (``"photos<=20"``, ``"photos>20"``; a
    part that no photo falls in is left out), the detector run once over them all."""
    few, crowded = photo_crowding(photos_dir, names)
    dets = _detect_photos(photos_dir, cfg, sorted(few + crowded), log)
    parts = {"photos": few + crowded, f"photos<={CROWDED_PHOTO_BOXES}": few, f"photos>{CROWDED_PHOTO_BOXES}": crowded}
    return {key: evaluate_photos(photos_dir, dets, names=part) for key, part in parts.items() if part}


# ------------------------------------------------------------------ printing


def _f(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def format_tables(rows: list[tuple[str, str, dict]]) -> str:
    """Thesis appendix A layout: (weather or set, camera, metrics) rows -> the precision
    table A.1 and the recall table A.2 (table 4.1's AP, AR, AP50 are in them)."""
    out = ["Table A.1: container detection precision metrics",
           f"{'Weather':<10} {'Camera':<8} " + " ".join(f"{k:>6}" for k in METRICS[:6])]
    for w, c, m in rows:
        out.append(f"{w:<10} {c:<8} " + " ".join(f"{_f(m.get(k)):>6}" for k in METRICS[:6]))
    out += ["", "Table A.2: container detection recall metrics",
            f"{'Weather':<10} {'Camera':<8} " + " ".join(f"{k:>6}" for k in METRICS[6:])]
    for w, c, m in rows:
        out.append(f"{w:<10} {c:<8} " + " ".join(f"{_f(m.get(k)):>6}" for k in METRICS[6:]))
    return "\n".join(out)


def rows_of(name: str, res: dict) -> list[tuple[str, str, dict]]:
    rows = [(name, cam, m) for cam, m in res.get("per_camera", {}).items()]
    return rows + [(name, "all", res["overall"])]


def main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(prog="python -m vat.evaluate_detections", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workspaces", nargs="*")
    ap.add_argument("--coords", default="fisheye", choices=("fisheye", "undistorted"))
    ap.add_argument("--photos", help="labelled photo folder: score the held-out photos (runs the detector)")
    ap.add_argument("--all-photos", action="store_true", help="score every photo, not only the held-out ones")
    ap.add_argument("--model", default="", help="ONNX model for --photos (default: the shipped one)")
    ap.add_argument("--tiles", type=int, nargs="+", default=[], metavar="N",
                    help="with --photos: also run the detector on N x N tiles of each photo (detect.tiles)")
    ap.add_argument("--json", help="also write the scores here")
    a = ap.parse_args(argv)
    rows, everything = [], {}
    try:
        for ws in a.workspaces:
            res = evaluate_detections(ws, coords=a.coords)
            name = Path(ws).resolve().name
            everything[name] = res
            rows += rows_of(name, res)
        if a.photos:
            names = None if a.all_photos else held_out_photos(a.photos)
            # pooled, then apart: the photos holding few containers, and the crowded ones
            cfg = DetectConfig(model=a.model, tiles=a.tiles)
            for key, res in evaluate_photos_by_crowding(a.photos, cfg, names).items():
                everything[key] = res
                rows.append(("photos", key[len("photos"):] or ("held-out" if names else "all"), res["overall"]))
    except VatError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_tables(rows))
    if a.json:
        from .io import write_json
        write_json(a.json, everything)
    return 0


if __name__ == "__main__":
    sys.exit(main())
