"""``vat diff OLD NEW``: what changed in the yard between two surveys.

in:  two workspaces with ``inventory.json`` (and their surveys, for the robot's paths).
out: ``NEW/diff/changes.json``, ``changes.csv``, ``changes.png`` (top-down, arrows for moves).

Every container is reported as ``unchanged``, ``moved`` (distance, new heading), ``new``
or ``missing``, with a confidence.

1. **Frames.**  Two surveys share the ``vision`` frame only when the robot started from the
   same fiducial.  vat estimates a rigid 2D transform NEW -> OLD from the containers
   themselves: from pairs that carry the same identity where there are two or more, else
   by RANSAC over pairs of containers of the same size class; the transform that puts the
   most containers on top of each other wins (changed containers are the outliers).  When
   the identity transform does as well, the frames are taken as shared.  The report says
   which.
2. **Matching.**  Containers with the same tag ID or ISO 6346 code are the same container,
   wherever they are.  The rest are matched by an optimal assignment (Hungarian) on the
   distance between centres, with a penalty for a different size class or heading,
   gated at ``gate_m``.
3. **Status.**  A matched pair is ``unchanged`` when it moved less than ``max(0.5 m, 3 x
   the combined position uncertainty)`` and turned less than 10 degrees, else ``moved``.
   Unmatched old containers are ``missing``, unmatched new ones ``new``.  A container the
   new survey never came near (its route passed farther than ``coverage_m``) is reported
   ``missing`` with a low confidence: it was not looked at.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from .geometry import heading_error_deg, point_polygon_distance
from .io import read_json, write_json, write_text
from .workspace import Workspace, read_inventory

GATE_M = 2.0  # position-only matches farther apart than this are not the same container
COVERAGE_M = 15.0  # a survey that passed farther than this from a place did not look at it
UNCHANGED_M = 0.5
UNCHANGED_DEG = 10.0


def _load(ws: Path):
    items = read_inventory(ws)["containers"]
    path = None
    if (Workspace(ws).survey / "frames.csv").is_file():
        from .survey import load_survey
        s = load_survey(ws, check_images=False)
        path = np.array([f.T_vision_body[:2, 3] for f in s.frames])
    return items, path


def _ident(m):
    return m.get("tag_id"), m.get("iso_code")


def _same_identity(a, b) -> bool:
    ta, ca = _ident(a)
    tb, cb = _ident(b)
    return (ta is not None and ta == tb) or (ca is not None and ca == cb)


def _rigid_2d(P, Q):
    """R, t minimising |R p + t - q| (Kabsch in 2D)."""
    pc, qc = P.mean(axis=0), Q.mean(axis=0)
    H = (P - pc).T @ (Q - qc)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1, d]) @ U.T
    return R, qc - R @ pc


def _xy(items):
    return np.array([m["center"][:2] for m in items], float).reshape(-1, 2)


def _inliers(R, t, new_xy, old_xy, tol):
    if not len(new_xy) or not len(old_xy):
        return 0, 0.0
    moved = new_xy @ R.T + t
    d = np.linalg.norm(moved[:, None] - old_xy[None], axis=2).min(axis=1)
    ok = d < tol
    return int(ok.sum()), float(d[ok].mean()) if ok.any() else np.inf


def align(old, new, tol=1.0, iterations=2000, seed=0):
    """Rigid 2D transform (R, t) mapping NEW's vision frame onto OLD's, and how it was found."""
    old_xy, new_xy = _xy(old), _xy(new)
    R0, t0 = np.eye(2), np.zeros(2)
    base = _inliers(R0, t0, new_xy, old_xy, tol)
    pairs = [(i, j) for j, b in enumerate(new) for i, a in enumerate(old) if _same_identity(a, b)]
    best = (base, R0, t0, "shared")
    if len(pairs) >= 2:
        R, t = _rigid_2d(new_xy[[j for _, j in pairs]], old_xy[[i for i, _ in pairs]])
        best = max(best, (_inliers(R, t, new_xy, old_xy, tol), R, t, f"aligned on {len(pairs)} identified containers"),
                   key=lambda b: (b[0][0], -b[0][1]))
    rng = np.random.default_rng(seed)
    cand = [(i, j) for i, a in enumerate(old) for j, b in enumerate(new)
            if a.get("size_class") is None or b.get("size_class") is None or a["size_class"] == b["size_class"]]
    if len(cand) >= 2 and len(old) >= 2 and len(new) >= 2:
        for _ in range(iterations):
            (i1, j1), (i2, j2) = [cand[k] for k in rng.choice(len(cand), 2, replace=False)]
            if i1 == i2 or j1 == j2:
                continue
            dp = np.linalg.norm(old_xy[i1] - old_xy[i2])
            dq = np.linalg.norm(new_xy[j1] - new_xy[j2])
            if dp < 2.0 or abs(dp - dq) > tol:
                continue
            R, t = _rigid_2d(new_xy[[j1, j2]], old_xy[[i1, i2]])
            score = _inliers(R, t, new_xy, old_xy, tol)
            if (score[0], -score[1]) > (best[0][0], -best[0][1]):
                best = (score, R, t, "aligned by RANSAC on container positions")
    score, R, t, how = best
    if how != "shared":
        # refine on all inliers
        moved = new_xy @ R.T + t
        d = np.linalg.norm(moved[:, None] - old_xy[None], axis=2)
        j_in = np.nonzero(d.min(axis=1) < tol)[0]
        if len(j_in) >= 2:
            R, t = _rigid_2d(new_xy[j_in], old_xy[d[j_in].argmin(axis=1)])
        if _inliers(R, t, new_xy, old_xy, tol)[0] <= base[0]:
            R, t, how = R0, t0, "shared"
    return R, t, how


def diff_inventories(old, new, old_path=None, new_path=None, gate_m=GATE_M, coverage_m=COVERAGE_M) -> dict:
    R, t, how = align(old, new)
    yaw = float(np.arctan2(R[1, 0], R[0, 0]))
    new_xy = _xy(new) @ R.T + t if new else np.zeros((0, 2))
    old_xy = _xy(old)
    new_path_old = None if new_path is None else new_path @ R.T + t
    pairs, how_matched = {}, {}
    for j, b in enumerate(new):
        for i, a in enumerate(old):
            if i not in pairs and j not in pairs.values() and _same_identity(a, b):
                pairs[i] = j
                how_matched[i] = "identity"
    rest_old = [i for i in range(len(old)) if i not in pairs]
    rest_new = [j for j in range(len(new)) if j not in pairs.values()]
    if rest_old and rest_new:
        C = np.full((len(rest_old), len(rest_new)), 1e6)
        for a, i in enumerate(rest_old):
            for b, j in enumerate(rest_new):
                if any(x is not None and y is not None and x != y for x, y in zip(_ident(old[i]), _ident(new[j]))):
                    continue  # known to be different containers
                d = float(np.linalg.norm(old_xy[i] - new_xy[j]))
                if d > gate_m:
                    continue
                pen = 0.0
                if old[i].get("size_class") and new[j].get("size_class") and old[i]["size_class"] != new[j]["size_class"]:
                    pen += 1.0
                C[a, b] = d + pen
        ra, cb = linear_sum_assignment(C)
        for a, b in zip(ra, cb):
            if C[a, b] < 1e6:
                pairs[rest_old[a]] = rest_new[b]
                how_matched[rest_old[a]] = "position"
    out = []
    for i, a in enumerate(old):
        if i in pairs:
            j = pairs[i]
            b = new[j]
            d = float(np.linalg.norm(old_xy[i] - new_xy[j]))
            unc = float(np.hypot(a.get("uncertainty_m") or 0.1, b.get("uncertainty_m") or 0.1))
            dh = None
            new_heading = None
            if a.get("heading_deg") is not None and b.get("heading_deg") is not None:
                new_heading = (b["heading_deg"] + np.degrees(yaw) + 180) % 360 - 180
                dh = heading_error_deg(np.radians(a["heading_deg"]), np.radians(new_heading))
            moved = d > max(UNCHANGED_M, 3 * unc) or (dh is not None and dh > UNCHANGED_DEG)
            conf = 0.95 if how_matched[i] == "identity" else max(0.3, 1 - d / (2 * gate_m))
            out.append({"status": "moved" if moved else "unchanged", "old": a.get("id"), "new": b.get("id"),
                        "tag_id": a.get("tag_id") or b.get("tag_id"), "iso_code": a.get("iso_code") or b.get("iso_code"),
                        "matched_by": how_matched[i], "distance_m": round(d, 3),
                        "heading_change_deg": None if dh is None else round(dh, 2),
                        "new_heading_deg": None if new_heading is None else round(float(new_heading), 2),
                        "old_center": old_xy[i].round(3).tolist(), "new_center": new_xy[j].round(3).tolist(),
                        "confidence": round(conf, 2)})
        else:
            seen = True
            if new_path_old is not None and len(new_path_old):
                seen = float(np.linalg.norm(new_path_old - old_xy[i], axis=1).min()) <= coverage_m
            out.append({"status": "missing", "old": a.get("id"), "new": None, "tag_id": a.get("tag_id"),
                        "iso_code": a.get("iso_code"), "matched_by": None, "old_center": old_xy[i].round(3).tolist(),
                        "new_center": None, "confidence": 0.8 if seen else 0.2,
                        "note": None if seen else "the new survey did not pass near it"})
    for j, b in enumerate(new):
        if j not in pairs.values():
            out.append({"status": "new", "old": None, "new": b.get("id"), "tag_id": b.get("tag_id"),
                        "iso_code": b.get("iso_code"), "matched_by": None, "old_center": None,
                        "new_center": new_xy[j].round(3).tolist(), "confidence": 0.8})
    counts = {s: sum(1 for r in out if r["status"] == s) for s in ("unchanged", "moved", "new", "missing")}
    return {"frames": how, "new_to_old": {"yaw_deg": round(float(np.degrees(yaw)), 3),
                                           "translation": [round(float(v), 3) for v in t]},
            "counts": counts, "containers": out}


def _new_to_old(res, P):
    a = np.radians(res["new_to_old"]["yaw_deg"])
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return np.asarray(P) @ R.T + res["new_to_old"]["translation"]


def diff_workspaces(old_ws, new_ws, out_dir=None, log=print) -> dict:
    old_ws, new_ws = Path(old_ws), Path(new_ws)
    old, old_path = _load(old_ws)
    new, new_path = _load(new_ws)
    res = diff_inventories(old, new, old_path, new_path)
    res["old"], res["new"] = str(old_ws), str(new_ws)
    out = Path(out_dir) if out_dir else new_ws / "diff"
    write_json(out / "changes.json", res)
    buf = io.StringIO()
    w = csv.writer(buf)
    cols = ["status", "old", "new", "tag_id", "iso_code", "matched_by", "distance_m", "new_heading_deg", "confidence"]
    w.writerow(cols)
    for r in res["containers"]:
        w.writerow(["" if r.get(c) is None else r.get(c) for c in cols])
    write_text(out / "changes.csv", buf.getvalue())
    _plot(res, old_path, None if new_path is None else _new_to_old(res, new_path), out / "changes.png")
    c = res["counts"]
    log(f"diff: frames {res['frames']}; {c['unchanged']} unchanged, {c['moved']} moved, {c['new']} new, "
        f"{c['missing']} missing -> {out / 'changes.json'}")
    for r in res["containers"]:
        if r["status"] != "unchanged":
            name = r.get("old") or r.get("new")
            extra = f" {r['distance_m']:.2f} m" if r["status"] == "moved" else ""
            log(f"diff:   {r['status']:<8} {name}{extra} (tag {r['tag_id']}, code {r['iso_code']}, "
                f"confidence {r['confidence']})")
    return res


def _plot(res, old_path, new_path, out: Path):
    import os

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(9, 7))
    if old_path is not None:
        ax.plot(old_path[:, 0], old_path[:, 1], "-", color="0.6", lw=1, label="old route")
    if new_path is not None:
        ax.plot(new_path[:, 0], new_path[:, 1], "-", color="tab:orange", lw=1, label="new route (aligned)")
    colours = {"unchanged": "0.3", "moved": "tab:blue", "new": "tab:green", "missing": "tab:red"}
    for r in res["containers"]:
        c = colours[r["status"]]
        if r["status"] == "moved":
            (x0, y0), (x1, y1) = r["old_center"], r["new_center"]
            ax.annotate("", (x1, y1), (x0, y0), arrowprops=dict(arrowstyle="->", color=c, lw=2))
        p = r["new_center"] or r["old_center"]
        ax.plot(*p, "o", color=c)
        ax.annotate(f"{r.get('new') or r.get('old')} {r['status']}", p, color=c, fontsize=8,
                    xytext=(4, 4), textcoords="offset points")
    ax.set_aspect("equal")
    ax.set_title(f"changes ({res['frames']})")
    ax.legend(loc="best", fontsize=8)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, out)


def evaluate_diff(res, old_ws, new_ws) -> dict:
    """Precision and recall of the reported changes against both surveys' truth: each model
    is assigned to the true container it sits on, so the reported status of every true
    container can be compared with ``truth/changes.json``."""
    from .evaluate import load_truth
    old_truth, _, _ = load_truth(old_ws)
    new_truth, _, _ = load_truth(new_ws)
    true_changes = read_json(Workspace(new_ws).truth / "changes.json", "truth changes")["changes"]
    truth_status = {c["id"]: c["change"] for c in true_changes}
    old_items, _ = _load(Path(old_ws))
    new_items, _ = _load(Path(new_ws))

    def owner(items, truth, mid):
        m = next((x for x in items if x.get("id") == mid), None)
        if m is None:
            return None
        d = [point_polygon_distance(np.asarray(m["center"][:2]), t["footprint"]) for t in truth]
        k = int(np.argmin(d))
        return truth[k]["id"] if d[k] <= 1.5 else None
    reported = {}
    for r in res["containers"]:
        cid = owner(old_items, old_truth, r["old"]) if r["old"] else owner(new_items, new_truth, r["new"])
        if cid is not None:
            reported[cid] = r["status"]
    ids = {c["id"] for c in old_truth} | {c["id"] for c in new_truth}
    tp = fp = fn = 0
    rows = []
    for cid in sorted(ids):
        truth = truth_status.get(cid, "unchanged")
        got = reported.get(cid, "unchanged")
        rows.append({"id": cid, "truth": truth, "reported": got})
        if got != "unchanged" and got == truth:
            tp += 1
        else:
            if got != "unchanged":
                fp += 1
            if truth != "unchanged":
                fn += 1
    return {"precision": tp / (tp + fp) if tp + fp else 1.0, "recall": tp / (tp + fn) if tp + fn else 1.0,
            "true_positives": tp, "false_positives": fp, "false_negatives": fn, "containers": rows}
