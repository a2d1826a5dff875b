"""``vat evaluate``: scores against ``truth/``.

Inventory metrics (thesis section 3.4.7, table 4.3), computed from ``inventory.json``:

* **LA**   localized assets / all assets (duplicates not counted)
* **LAGT** tagged assets whose model contains the true tag position / tagged assets
           (the thesis counted only tags it had detected; truth knows every tag)
* **IDA**  tagged assets whose model carries the right tag ID / tagged assets
* **DM**   duplicate models (a second or later model on an already localized asset)

plus the count error (models - assets), false containers (models on no asset), the mean
position error (m, footprint centres in the ground plane), the mean heading error
(degrees, modulo 180) and the size-class accuracy (localized assets whose model has the
true size class, 20ft | 40ft | 40ft_hc, / localized assets: ``size_class_right``,
``size_class_accuracy``; per asset ``size_class`` and ``size_class_found``).  A model whose
length or height the inventory marks ``unknown`` (a door end seen head-on, no size-type
code read) counts in ``size_class_unknown``, not as right, and is placed by the end face it shows
(``end_face``): its position error is the distance from that to the nearer of the true
container's end faces, where its centre, which assumes the shortest length, would be off
by the length it could not see.

A model belongs to the asset whose footprint lies nearest its centre, if that is within
``EvaluateConfig.match_gate_m``; of several models on one asset, the nearest to its centre
is the localization and the others are duplicates.

``inventory.json`` schema (what the model stage writes; fields beyond these are kept)::

    {"containers": [{"id": "V001", "center": [x, y, z], "tag_id": 1 | null,
                     "iso_code": "MSKU9070323" | null, "size_class": "20ft" | ...,
                     "heading_deg": 12.0 | null, "footprint": [[x, y] x 4] | null,
                     "radius": 1.4 | null}]}          # radius: sphere models
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .config import EvaluateConfig
from .errors import VatError
from .geometry import heading_error_deg, point_polygon_distance
from .io import read_json, write_json
from .workspace import Workspace, read_inventory

THESIS_TABLE_4_3 = {
    # weather: (LA, LAGT, IDA, DM) with generated SORT tracks (GTT = no)
    "sunny": (4 / 5, 2 / 2, 2 / 4, 1),
    "overcast": (4 / 5, 1 / 2, 2 / 4, 1),
}


def load_inventory(path) -> list[dict]:
    """The rows of an inventory.json (its shape checked: :func:`vat.workspace.read_inventory`)."""
    return read_inventory(path)["containers"]


def _model_contains(model: dict, point, tol: float) -> bool:
    p = np.asarray(point, float)
    if model.get("footprint"):
        return point_polygon_distance(p[:2], model["footprint"]) <= tol
    if model.get("radius"):
        return float(np.linalg.norm(p - np.asarray(model["center"], float)[:3])) <= model["radius"] + tol
    return False


def _size_undecided(row: dict) -> bool:
    return "unknown" in (row.get("length_found"), row.get("height_found"))


def size_class_right(row: dict) -> bool:
    """Whether one of ``score_inventory``'s asset rows counts in ``size_class_right``:
    localized, with the true size class, and neither its length nor its height unknown."""
    return bool(row.get("localized") and row.get("size_class") and row.get("size_class_found") == row["size_class"]
                and not _size_undecided(row))


def score_inventory(models: list[dict], truth_containers: list[dict], truth_tags: list[dict],
                    cfg: EvaluateConfig | None = None) -> dict:
    cfg = cfg or EvaluateConfig()
    n = len(truth_containers)
    assign = []  # (model index, asset index or -1, distance to asset centre)
    for mi, m in enumerate(models):
        c = np.asarray(m["center"], float)[:2]
        dists = [point_polygon_distance(c, t["footprint"]) for t in truth_containers]
        k = int(np.argmin(dists)) if dists else -1
        if k >= 0 and dists[k] <= cfg.match_gate_m:
            assign.append((mi, k, float(np.linalg.norm(c - np.asarray(truth_containers[k]["center"][:2])))))
        else:
            assign.append((mi, -1, np.inf))
    primary: dict[int, int] = {}
    duplicates = 0
    for mi, k, d in sorted(assign, key=lambda a: a[2]):
        if k < 0:
            continue
        if k in primary:
            duplicates += 1
        else:
            primary[k] = mi
    false_containers = sum(1 for _, k, _ in assign if k < 0)
    tags_by_container = {t["container"]: t for t in truth_tags}
    tagged = [k for k, t in enumerate(truth_containers) if t.get("tag_id") is not None]
    lagt = ida = 0
    per_asset = []
    pos_err, head_err = [], []
    for k, t in enumerate(truth_containers):
        row = {"id": t["id"], "localized": k in primary, "model": None, "position_error_m": None,
               "heading_error_deg": None, "tag_id": t.get("tag_id"), "tag_found": None, "code": t.get("code"),
               "code_found": None, "size_class": t.get("size_class"), "size_class_found": None,
               "length_found": None, "height_found": None, "size_source": None}
        if k in primary:
            m = models[primary[k]]
            row["model"] = m.get("id", primary[k])
            e = float(np.linalg.norm(np.asarray(m["center"], float)[:2] - np.asarray(t["center"][:2])))
            row["length_found"] = m.get("length")
            row["height_found"] = m.get("height")
            row["size_source"] = m.get("size_source")
            if m.get("length") == "unknown" and m.get("end_face") and t.get("size") and t.get("yaw_deg") is not None:
                e = _end_face_error(m["end_face"], t)
            row["position_error_m"] = round(e, 4)
            pos_err.append(e)
            if m.get("heading_deg") is not None:
                h = heading_error_deg(np.radians(m["heading_deg"]), np.radians(t["yaw_deg"]))
                row["heading_error_deg"] = round(h, 3)
                head_err.append(h)
            row["tag_found"] = m.get("tag_id")
            row["code_found"] = m.get("iso_code")
            row["size_class_found"] = m.get("size_class")
            if t.get("tag_id") is not None:
                tag = tags_by_container.get(t["id"])
                if tag is not None and _model_contains(m, tag["center"], cfg.tag_tolerance_m):
                    lagt += 1
                if m.get("tag_id") == t["tag_id"]:
                    ida += 1
        per_asset.append(row)
    coded = [t for t in truth_containers if t.get("code")]
    codes_read = sum(1 for r in per_asset if r["code"] and r["code_found"] == r["code"])
    size_right = sum(1 for r in per_asset if size_class_right(r))
    size_unknown = sum(1 for r in per_asset if r["localized"] and _size_undecided(r))
    return {
        "assets": n, "models": len(models),
        "LA": len(primary) / n if n else 0.0, "localized": len(primary),
        "LAGT": lagt / len(tagged) if tagged else None, "localized_with_tag": lagt, "tagged": len(tagged),
        "IDA": ida / len(tagged) if tagged else None, "identified": ida,
        "DM": duplicates, "count_error": len(models) - n, "false_containers": false_containers,
        "codes_read": codes_read, "coded": len(coded),
        "mean_position_error_m": float(np.mean(pos_err)) if pos_err else None,
        "mean_heading_error_deg": float(np.mean(head_err)) if head_err else None,
        "size_class_right": size_right, "size_class_accuracy": size_right / len(primary) if primary else None,
        "size_class_unknown": size_unknown,
        "per_asset": per_asset,
    }


def _end_face_error(end_face, truth: dict) -> float:
    """Ground-plane distance from a model's end face centre to the nearer end face of the
    true container (``center``, ``yaw_deg``, ``size`` [L, W, H])."""
    L = float(truth["size"][0])
    a = np.radians(float(truth["yaw_deg"]))
    axis = np.array([np.cos(a), np.sin(a)])
    c = np.asarray(truth["center"][:2], float)
    p = np.asarray(end_face[:2], float)
    return float(min(np.linalg.norm(p - (c + sgn * axis * L / 2)) for sgn in (1.0, -1.0)))


def _fmt(v, frac_of=None):
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def format_inventory_table(m: dict, weather: str | None = None) -> str:
    th = THESIS_TABLE_4_3.get(weather or "")
    lines = [f"{'metric':<26}{'vat':>10}{'thesis (table 4.3)':>22}"]
    rows = [("LA (localized / all)", f"{m['localized']}/{m['assets']}", th and f"{th[0]:.2f}"),
            ("LAGT (model holds tag)", f"{m['localized_with_tag']}/{m['tagged']}", th and f"{th[1]:.2f}"),
            ("IDA (identified / tagged)", f"{m['identified']}/{m['tagged']}", th and f"{th[2]:.2f}"),
            ("DM (duplicate models)", str(m["DM"]), th and str(th[3])),
            ("count error", str(m["count_error"]), None),
            ("false containers", str(m["false_containers"]), None),
            ("ISO codes read", f"{m['codes_read']}/{m['coded']}", None),
            ("mean position error (m)", _fmt(m["mean_position_error_m"]), None),
            ("mean heading error (deg)", _fmt(m["mean_heading_error_deg"]), None),
            ("size class right", f"{m.get('size_class_right', 0)}/{m['localized']}"
             + (f" ({m['size_class_unknown']} unknown)" if m.get("size_class_unknown") else ""), None)]
    for name, ours, theirs in rows:
        lines.append(f"{name:<26}{ours:>10}{(theirs or '-'):>22}")
    return "\n".join(lines)


def load_truth(workspace) -> tuple[list[dict], list[dict], str | None]:
    truth = Workspace(workspace).truth
    if not truth.is_dir():
        raise VatError(truth, "no ground truth in this workspace (simulated surveys have one)")
    containers = read_json(truth / "containers.json", "truth containers")["containers"]
    tags = read_json(truth / "tags.json", "truth tags").get("tags", []) if (truth / "tags.json").is_file() else []
    weather = None
    scene = truth / "scene.yaml"
    if scene.is_file():
        import yaml
        weather = (yaml.safe_load(scene.read_text()) or {}).get("weather")
    return containers, tags, weather


def evaluate_workspace(workspace, cfg: EvaluateConfig | None = None, log=print) -> dict:
    """Score ``WORKSPACE/inventory.json`` against ``WORKSPACE/truth``; writes
    ``report/metrics.json`` and prints the table beside the thesis' table 4.3."""
    workspace = Path(workspace)
    containers, tags, weather = load_truth(workspace)
    ws = Workspace(workspace)
    metrics = score_inventory(load_inventory(ws.inventory), containers, tags, cfg)
    metrics["weather"] = weather
    write_json(ws.report / "metrics.json", metrics)
    log(format_inventory_table(metrics, weather))
    log(f"evaluate: wrote {ws.report / 'metrics.json'}")
    return metrics


def evaluate_tracks(workspace, tracks_dir=None, log=print) -> dict:
    """MOT metrics of ``WORKSPACE/tracks/cN.txt`` against ``truth/mot/cN.txt``, per camera
    and overall (the thesis' table 4.2)."""
    from .mot_metrics import format_mot_table, score_mot_many
    workspace = Path(workspace)
    gt_dir = Workspace(workspace).truth / "mot"
    res_dir = Path(tracks_dir) if tracks_dir else Workspace(workspace).tracks
    if not gt_dir.is_dir():
        raise VatError(gt_dir, "no ground-truth tracks")
    if not res_dir.is_dir():
        raise VatError(res_dir, "no tracks to score (run `vat track` first)")
    seqs = {}
    for gt in sorted(gt_dir.glob("c*.txt")):
        res = res_dir / gt.name
        if res.is_file():
            seqs[gt.stem] = (gt, res)
    if not seqs:
        raise VatError(res_dir, "holds no per-camera track files c0.txt .. c4.txt")
    rows = score_mot_many(seqs)
    write_json(Workspace(workspace).report / "tracking.json", rows)
    log(format_mot_table(rows))
    return rows
