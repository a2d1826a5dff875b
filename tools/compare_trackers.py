"""Runs SORT and the ego-motion tracker side by side on workspaces and prints the thesis'
table 4.2 (MOTA, MOTP, IDF1, MT, PT, ML, ID switches per camera and overall).

    .venv/bin/python tools/compare_trackers.py WORKSPACE [WORKSPACE ...]
        [--noisy-truth-detections [--seed 0 --jitter 0.03 --miss 0.10 --fp 0.05]]
        [--trackers sort,ego] [--json OUT.json]

Detections: the workspace's ``detections/cN.json`` when present.  Without them, and only
with ``--noisy-truth-detections``, a stand-in detector made from ``truth/boxes.json`` is
used (this file's ``noisy_truth_detections``; never part of the pipeline): every true
box, each edge moved by Gaussian noise of ``jitter`` times the box's size, missed with
probability ``miss``, plus on average ``fp`` false boxes per image, seeded.

Trackers (``--trackers``, comma separated): ``sort`` (the paper's SORT, thesis
parameters), ``ego`` (the default tracker: ego-motion prediction with per-track depth),
``ego-rot`` (ego, rotation only), and either with ``-frames`` appended (one filter step
per frame instead of the real time step).  Tracks go to a temporary folder: the
workspaces are only read.

Besides the MOT metrics the tool reports, per tracker, how tracks fare through the
robot's turns: over consecutive frame pairs inside a turn (body yaw rate above 10 deg/s,
one frame either side), of the true containers a tracker covers (IoU >= 0.5) in the first
frame, how many it covers in the second with the same track ID ("turn kept").
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from vat.config import TrackConfig  # noqa: E402
from vat.errors import VatError  # noqa: E402
from vat.geometry import yaw_of  # noqa: E402
from vat.mot import read_mot  # noqa: E402
from vat.mot_metrics import OVERALL, score_mot_many  # noqa: E402
from vat.survey import CAMERA_NAMES, load_survey  # noqa: E402
from vat.track import iou_matrix, track_workspace, xywh_to_xyxy  # noqa: E402

TURN_RATE_DEG_S = 10.0


# ------------------------------------------------------------ noisy-truth detector (test only)

def noisy_truth_detections(workspace, out_dir, seed: int = 0, jitter: float = 0.03,
                           miss: float = 0.10, fp: float = 0.05) -> dict[str, int]:
    """A stand-in for the trained detector, for tests and benchmarks only.

    in:  workspace with ``truth/boxes.json`` (COCO, the visible box of every container
         at least 20 % visible, images with ``frame``, ``camera``, ``width``, ``height``);
         out_dir: where to write ``cN.json``; seed; jitter: sigma of each box edge's
         displacement as a fraction of the box's width (x edges) or height (y edges);
         miss: probability that a true box is not detected; fp: mean number of false
         boxes per image (Poisson), random place, 5-30 % of the image's size.
    out: ``out_dir/cN.json`` for every camera, in the detect stage's format (COCO results
         with ``frame`` and ``camera``, bbox ``[x, y, w, h]`` raw fisheye pixels, score,
         category 1); true boxes score 0.5-1.0, false ones 0.3-0.6.  Returns the number of
         detections per camera.
    """
    workspace, out_dir = Path(workspace), Path(out_dir)
    path = workspace / "truth" / "boxes.json"
    if not path.is_file():
        raise VatError(path, "no ground-truth boxes (needed for --noisy-truth-detections)")
    coco = json.loads(path.read_text())
    rng = np.random.default_rng(seed)
    images = {im["id"]: im for im in coco["images"]}
    anns: dict[int, list] = {}
    for a in coco["annotations"]:
        anns.setdefault(a["image_id"], []).append(a)
    out = {cam: [] for cam in CAMERA_NAMES}
    for iid in sorted(images):
        im = images[iid]
        W, H = float(im["width"]), float(im["height"])

        def emit(x1, y1, x2, y2, score):
            x1, x2 = np.clip([x1, x2], 0.0, W)
            y1, y2 = np.clip([y1, y2], 0.0, H)
            if x2 - x1 >= 2 and y2 - y1 >= 2:
                out.setdefault(im["camera"], []).append({
                    "image_id": iid, "frame": im["frame"], "camera": im["camera"],
                    "file_name": im["file_name"],
                    "bbox": [round(float(x1), 2), round(float(y1), 2),
                             round(float(x2 - x1), 2), round(float(y2 - y1), 2)],
                    "score": round(float(score), 4), "category_id": 1})

        for a in sorted(anns.get(iid, []), key=lambda a: a["id"]):
            x, y, w, h = a["bbox"]
            if rng.random() < miss:
                continue
            dx = rng.normal(0.0, jitter * w, 2)
            dy = rng.normal(0.0, jitter * h, 2)
            emit(x + dx[0], y + dy[0], x + w + dx[1], y + h + dy[1], rng.uniform(0.5, 1.0))
        for _ in range(rng.poisson(fp)):
            w, h = rng.uniform(0.05, 0.30) * W, rng.uniform(0.05, 0.30) * H
            x, y = rng.uniform(0, W - w), rng.uniform(0, H - h)
            emit(x, y, x + w, y + h, rng.uniform(0.3, 0.6))
    out_dir.mkdir(parents=True, exist_ok=True)
    for cam, dets in out.items():
        (out_dir / f"{cam}.json").write_text(json.dumps(dets) + "\n")
    return {cam: len(d) for cam, d in out.items()}


# ------------------------------------------------------------ turn continuity

def turn_frames(survey, rate_deg_s: float = TURN_RATE_DEG_S) -> list[int]:
    """Survey frame indices inside a turn: the body's yaw rate from the previous frame is
    above ``rate_deg_s``; one frame before each turning step is included."""
    frames = sorted(survey.frames, key=lambda f: f.index)
    out = set()
    for a, b in zip(frames, frames[1:]):
        dyaw = np.degrees(yaw_of(b.T_vision_body[:3, :3]) - yaw_of(a.T_vision_body[:3, :3]))
        dyaw = (dyaw + 180.0) % 360.0 - 180.0
        if abs(dyaw) / max(b.timestamp - a.timestamp, 1e-6) > rate_deg_s:
            out.update((a.index, b.index))
    return sorted(out)


def _cover(gt_rows, res_rows):
    """gt id -> tracker id for one frame (IoU >= 0.5, best first)."""
    if not len(gt_rows) or not len(res_rows):
        return {}
    iou = iou_matrix(xywh_to_xyxy(gt_rows[:, 2:6]), xywh_to_xyxy(res_rows[:, 2:6]))
    got = {}
    for flat in np.argsort(-iou, axis=None):
        g, r = np.unravel_index(flat, iou.shape)
        if iou[g, r] < 0.5:
            break
        gid, rid = int(gt_rows[g, 1]), int(res_rows[r, 1])
        if gid not in got and rid not in got.values():
            got[gid] = rid
    return got


def turn_continuity(gt_dir, tracks_dir, turn: list[int]) -> tuple[int, int]:
    """(kept, chances) over all cameras: see the module's doc."""
    turn_set = set(turn)
    kept = chances = 0
    for gt_path in sorted(Path(gt_dir).glob("c*.txt")):
        res_path = Path(tracks_dir) / gt_path.name
        if not res_path.is_file():
            continue
        gt, res = read_mot(gt_path), read_mot(res_path)
        for idx in turn:
            if idx + 1 not in turn_set:
                continue
            f1, f2 = idx + 1, idx + 2  # MOT frames
            g1, g2 = gt[gt[:, 0] == f1], gt[gt[:, 0] == f2]
            c1 = _cover(g1, res[res[:, 0] == f1])
            c2 = _cover(g2, res[res[:, 0] == f2])
            for gid, rid in c1.items():
                if gid in set(g2[:, 1].astype(int)):
                    chances += 1
                    kept += int(c2.get(gid) == rid)
    return kept, chances


# ------------------------------------------------------------ running and printing

def _tracker_cfg(name: str) -> tuple[TrackConfig, dict]:
    unit_steps = name.endswith("-frames")
    base = name[: -len("-frames")] if unit_steps else name
    kw = {"time_scaled": not unit_steps}
    if base == "sort":
        return TrackConfig(tracker="sort"), kw
    if base == "ego":
        return TrackConfig(tracker="ego"), kw
    if base == "ego-rot":
        return TrackConfig(tracker="ego"), {**kw, "ego_depth": False}
    raise SystemExit(f"compare_trackers: unknown tracker {name!r} (sort, ego, ego-rot, [-frames])")


def weather_of(workspace: Path) -> str:
    import yaml
    p = workspace / "truth" / "scene.yaml"
    try:
        return str(yaml.safe_load(p.read_text()).get("weather", workspace.name))
    except (OSError, AttributeError, yaml.YAMLError):
        return workspace.name


def format_table42(blocks: list[tuple[str, dict]], overall: dict | None) -> str:
    """Thesis table 4.2 layout: Weather, Camera, MOTA, MOTP, IDF1, MT, PT, ML, IDs (MT, PT,
    ML as fractions of the true tracks; '-' where a camera sees no container)."""
    head = ["Weather", "Camera", "MOTA", "MOTP", "IDF1", "MT", "PT", "ML", "IDs", "FP", "FN"]
    lines = []

    def row(weather, cam, r):
        n = r["num_gt_tracks"]
        if n == 0:
            return [weather, cam, "-", "-", "-", "0", "0", "0", str(r["id_switches"]),
                    str(r["false_positives"]), "0"]
        return [weather, cam, f"{r['mota']:.3f}", f"{r['motp_overlap']:.3f}", f"{r['idf1']:.3f}",
                f"{r['mostly_tracked'] / n:.3f}", f"{r['partially_tracked'] / n:.3f}",
                f"{r['mostly_lost'] / n:.3f}", str(r["id_switches"]),
                str(r["false_positives"]), str(r["false_negatives"])]

    for weather, rows in blocks:
        for i, (cam, r) in enumerate(rows.items()):
            lines.append(row(weather if i == 0 else "", "all" if cam == OVERALL else cam, r))
    if overall is not None:
        lines.append(row("Overall", "-", overall))
    widths = [max(len(x) for x in col) for col in zip(head, *lines)]
    fmt = lambda cells: "  ".join(c.ljust(w) if i < 2 else c.rjust(w)
                                  for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join(fmt(c) for c in [head, *lines])


def compare(workspaces, trackers=("sort", "ego"), noisy_truth: bool = False, seed: int = 0,
            jitter: float = 0.03, miss: float = 0.10, fp: float = 0.05, log=print) -> dict:
    """Runs every tracker on every workspace; returns the metrics and prints the tables."""
    results = {t: {"blocks": [], "seqs": {}, "turn": [0, 0], "ms_per_frame": []} for t in trackers}
    with tempfile.TemporaryDirectory(prefix="vat_compare_") as tmp:
        tmp = Path(tmp)
        for k, ws in enumerate(map(Path, workspaces)):
            gt_dir = ws / "truth" / "mot"
            if not gt_dir.is_dir():
                raise VatError(gt_dir, "no ground-truth tracks to score against")
            det_dir = ws / "detections"
            if not det_dir.is_dir():
                if not noisy_truth:
                    raise VatError(det_dir, "no detections: run `vat detect`, or pass "
                                   "--noisy-truth-detections to use the stand-in detector")
                det_dir = tmp / f"det{k}"
                counts = noisy_truth_detections(ws, det_dir, seed=seed, jitter=jitter,
                                                miss=miss, fp=fp)
                log(f"{ws}: noisy-truth detections (seed {seed}, jitter {jitter}, miss {miss}, "
                    f"fp {fp}/image): {sum(counts.values())} boxes")
            else:
                log(f"{ws}: detections from {det_dir}")
            survey = load_survey(ws, check_images=False)
            turn = turn_frames(survey)
            weather = weather_of(ws)
            for name in trackers:
                cfg, kw = _tracker_cfg(name)
                out = tmp / f"tracks{k}_{name}"
                summary = track_workspace(ws, cfg, log=lambda *a: None, detections_dir=det_dir,
                                          tracks_dir=out, **kw)
                seqs = {g.stem: (g, out / g.name) for g in sorted(gt_dir.glob("c*.txt"))
                        if (out / g.name).is_file()}
                rows = score_mot_many(seqs)
                R = results[name]
                R["blocks"].append((weather, rows))
                R["seqs"].update({f"{weather}/{c}": v for c, v in seqs.items()})
                kept, chances = turn_continuity(gt_dir, out, turn)
                R["turn"][0] += kept
                R["turn"][1] += chances
                R["ms_per_frame"].append((weather, summary["ms_per_frame"], summary["frames"]))
            # score before the temporary tracks vanish
        for name in trackers:
            R = results[name]
            R["overall"] = score_mot_many(R["seqs"])[OVERALL] if len(workspaces) > 1 else None
            del R["seqs"]
    for name in trackers:
        R = results[name]
        log(f"\n== {name} ==")
        log(format_table42(R["blocks"], R["overall"]))
        kept, chances = R["turn"]
        timing = ", ".join(f"{w} {ms:.1f} ms/frame ({n} frames x 5 cameras)"
                           for w, ms, n in R["ms_per_frame"])
        log(f"turn kept: {kept}/{chances}; tracking time: {timing}")
    if "sort" in trackers and "ego" in trackers:
        log("\n== issue targets (ego vs sort) ==")
        for (w, rs), (_, re_) in zip(results["sort"]["blocks"], results["ego"]["blocks"]):
            s, e = rs[OVERALL], re_[OVERALL]
            log(f"{w}: IDs {e['id_switches']} vs {s['id_switches']} "
                f"(target <= {s['id_switches'] / 3:.1f}: "
                f"{'ok' if e['id_switches'] <= s['id_switches'] / 3 else 'MISSED'}); "
                f"MOTA {e['mota']:.3f} vs {s['mota']:.3f} "
                f"({'ok' if e['mota'] > s['mota'] else 'MISSED'})")
        ks, cs = results["sort"]["turn"]
        ke, ce = results["ego"]["turn"]
        log(f"through turns: ego kept {ke}/{ce}, sort kept {ks}/{cs}")
    return results


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspaces", nargs="+", type=Path)
    ap.add_argument("--noisy-truth-detections", action="store_true",
                    help="without detections/, use the stand-in detector made from truth/boxes.json")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jitter", type=float, default=0.03, help="box edge noise, fraction of size")
    ap.add_argument("--miss", type=float, default=0.10, help="probability of missing a true box")
    ap.add_argument("--fp", type=float, default=0.05, help="false boxes per image (mean)")
    ap.add_argument("--trackers", default="sort,ego")
    ap.add_argument("--json", type=Path, help="write the metrics here")
    args = ap.parse_args(argv)
    try:
        res = compare(args.workspaces, [t.strip() for t in args.trackers.split(",") if t.strip()],
                      args.noisy_truth_detections, args.seed, args.jitter, args.miss, args.fp)
    except VatError as e:
        print(f"compare_trackers: {e}", file=sys.stderr)
        return 1
    if args.json:
        args.json.write_text(json.dumps(res, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
