"""Benchmark and score the reconstruction stage.

    .venv/bin/python tools/bench_reconstruct.py WORKSPACE [--tracks DIR] [--set key=value ...]
    .venv/bin/python tools/bench_reconstruct.py --strecha SCENE_DIR WORKSPACE [--scale 0.5]

Runs ``vat.reconstruct.reconstruct`` and prints the time per step (features, matching,
triangulation, bundle adjustment), images/s, points and mean reprojection error.  When
the workspace has ``truth/containers.json`` (a simulated survey) it also prints the
distance of the points to the true container surfaces (all points and per track, whose
MOT id is the container index), the points per container, and, for every occluder of
type ``car`` in ``truth/scene.yaml``, how many points inside the car were assigned to a
track.  When it has ``truth/frames.csv`` and ``truth/rig.yaml`` (a survey simulated with
pose or calibration noise) it prints the model's camera pose error against the truth, next
to the survey's own.  ``--ba-refine focal,extra`` etc. sets ``ReconstructConfig.ba_refine``
(see docs/reconstruction.md).  ``--json PATH`` writes all of it.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vat.config import ReconstructConfig  # noqa: E402
from vat.geometry import box_corners  # noqa: E402
from vat.io import read_cloud_ply  # noqa: E402
from vat.reconstruct import DEFAULTS, distance_to_box_surface, reconstruct  # noqa: E402

CAR_SIZE = (4.4, 1.8, 1.5)  # the simulator's car (vat/simulate/__init__.py), metres


def _inside(points, corners, grow=0.2):
    C = np.asarray(corners, float)
    axes = np.stack([C[1] - C[0], C[3] - C[0], C[4] - C[0]])
    size = np.linalg.norm(axes, axis=1)
    q = (points - C[0]) @ (axes / size[:, None]).T
    return np.all((q >= -grow) & (q <= size + grow), axis=1)


def score_truth(ws: Path) -> dict:
    import pycolmap
    import yaml
    truth = json.loads((ws / "truth" / "containers.json").read_text())["containers"]
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    X = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    out = {}
    if len(X):
        D = np.stack([distance_to_box_surface(X, c["corners"]) for c in truth], axis=1)
        dmin = D.min(axis=1)
        out["all_points"] = {"n": int(len(X)), "median_m": float(np.median(dmin)),
                             "p90_m": float(np.percentile(dmin, 90)),
                             "within_5cm": float(np.mean(dmin < 0.05)), "within_25cm": float(np.mean(dmin < 0.25))}
    by_index = {c["index"]: c for c in truth}
    # `vat track --import` renumbers the truth tracks (ids unique across cameras); its
    # import.json maps them back to the truth MOT ids, i.e. the container indices
    back = {}
    imp = ws / "tracks" / "import.json"
    if imp.is_file():
        for cam, d in json.loads(imp.read_text()).get("cameras", {}).items():
            back.update({(cam, int(new)): int(old) for old, new in d.get("ids", {}).items()})

    def container_of(stem):
        cam, tid = stem.split("_")
        return by_index.get(back.get((cam, int(tid)), int(tid)))
    per_track, per_container = {}, defaultdict(int)
    all_track_points = {}
    for f in sorted((ws / "clouds").glob("c*_*.ply")):
        cl = read_cloud_ply(f)
        all_track_points[f.stem] = cl
        c = container_of(f.stem)
        if c is None or not len(cl["xyz"]):
            per_track[f.stem] = {"n": int(len(cl["xyz"])), "container": None}
            continue
        d = distance_to_box_surface(cl["xyz"], c["corners"])
        per_track[f.stem] = {"n": int(len(d)), "container": c["id"], "median_m": float(np.median(d)),
                             "within_10cm": float(np.mean(d < 0.10)), "beyond_50cm": float(np.mean(d > 0.5))}
        per_container[c["id"]] += len(d)
    out["per_track"] = per_track
    out["points_per_container"] = {c["id"]: int(per_container.get(c["id"], 0)) for c in truth}
    scene_p = ws / "truth" / "scene.yaml"
    cars = []
    if scene_p.is_file():
        doc = yaml.safe_load(scene_p.read_text())
        for o in doc.get("occluders") or []:
            if o.get("type") != "car":
                continue
            corners = box_corners([o["center"][0], o["center"][1], 0.0], CAR_SIZE, np.radians(o.get("yaw_deg", 0.0)))
            rec_in = {}
            for name, cl in all_track_points.items():
                n = int(_inside(cl["xyz"], corners).sum()) if len(cl["xyz"]) else 0
                if n:
                    c = container_of(name)
                    rec_in[name] = {"points_in_car": n, "container": c["id"] if c else None}
            cars.append({"center": o["center"], "assigned": rec_in,
                         "points_in_car_total": int(_inside(X, corners).sum()) if len(X) else 0})
    out["cars"] = cars
    return out


def _rot_deg(Ra, Rb):
    return np.degrees(np.arccos(np.clip((np.trace(Ra @ Rb.T) - 1) / 2, -1, 1)))


def score_poses(ws: Path) -> dict:
    """Camera centre (m) and rotation (deg) errors of every image of ``sparse/`` and of the
    survey against ``truth/frames.csv`` + ``truth/rig.yaml``; median and 90th percentile."""
    import pycolmap
    from vat.survey import load_frames, load_rig, load_survey
    survey = load_survey(ws, check_images=False)
    cams_t = load_rig(ws / "truth" / "rig.yaml")
    frames_t = {f.index: f for f in load_frames(ws / "truth" / "frames.csv", cams_t, survey.root, check_images=False)}
    by_name = {f.images[c]: (f, c) for f in survey.frames for c in f.images}
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    rows = {"model": ([], []), "survey": ([], [])}
    for im in rec.images.values():
        f, c = by_name[im.name]
        f_t = frames_t[f.index]
        Tt = np.linalg.inv(f_t.T_vision_body @ cams_t[c].T_body_camera)
        Ts = survey.cam_from_world(f, c)
        Tm = np.vstack([im.cam_from_world().matrix(), [0, 0, 0, 1]])
        for key, T in (("model", Tm), ("survey", Ts)):
            C, Ct = -T[:3, :3].T @ T[:3, 3], -Tt[:3, :3].T @ Tt[:3, 3]
            rows[key][0].append(np.linalg.norm(C - Ct))
            rows[key][1].append(_rot_deg(T[:3, :3], Tt[:3, :3]))
    out = {}
    for key, (dc, dr) in rows.items():
        out[key] = {"centre_median_m": float(np.median(dc)), "centre_p90_m": float(np.percentile(dc, 90)),
                    "rot_median_deg": float(np.median(dr)), "rot_p90_deg": float(np.percentile(dr, 90))}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace", nargs="?")
    ap.add_argument("--tracks", help="tracks folder (default WORKSPACE/tracks; truth/mot for ground truth)")
    ap.add_argument("--strecha", nargs=2, metavar=("SCENE_DIR", "WORKSPACE"), help="import a Strecha set first")
    ap.add_argument("--scale", type=float, default=1.0, help="Strecha image scale")
    ap.add_argument("--min-angle", type=float, default=None, help="min triangulation angle, degrees")
    ap.add_argument("--ba-refine", default=None, help="ReconstructConfig.ba_refine, e.g. focal,extra or positions")
    ap.add_argument("--prior-sigma", type=float, default=None, help="ReconstructConfig.ba_prior_sigma_m")
    ap.add_argument("--set", action="append", default=[], help="reconstruct option key=value (see DEFAULTS)")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args(argv)
    if a.strecha:
        from vat.import_strecha import import_strecha
        t = time.perf_counter()
        import_strecha(a.strecha[0], a.strecha[1], scale=a.scale)
        print(f"import: {time.perf_counter() - t:.1f} s")
        ws = Path(a.strecha[1])
    elif a.workspace:
        ws = Path(a.workspace)
    else:
        ap.error("give WORKSPACE or --strecha SCENE_DIR WORKSPACE")
    cfg = ReconstructConfig()
    if a.min_angle is not None:
        cfg.min_tri_angle_deg = a.min_angle
    if a.ba_refine is not None:
        cfg.ba_refine = a.ba_refine
    if a.prior_sigma is not None:
        cfg.ba_prior_sigma_m = a.prior_sigma
    opts = {}
    for s in a.set:
        k, v = s.split("=", 1)
        if k not in DEFAULTS:
            ap.error(f"unknown option {k} (known: {', '.join(DEFAULTS)})")
        import yaml
        opts[k] = yaml.safe_load(v)
    tracks = a.tracks
    t = time.perf_counter()
    s = reconstruct(ws, cfg, tracks_dir=tracks, **opts)
    wall = time.perf_counter() - t
    res = {k: s[k] for k in ("num_images", "num_tracks", "num_features", "num_matches", "num_points3D",
                             "mean_reprojection_error", "mean_track_length", "timings", "ba")}
    n_img_feat = s["num_images"]
    res["images_per_s_total"] = n_img_feat / wall
    res["images_per_s_features"] = n_img_feat / max(s["timings"]["features"], 1e-9)
    print("\n== reconstruct")
    for k, v in res.items():
        print(f"  {k}: {v}")
    if (ws / "truth" / "containers.json").is_file():
        res["truth"] = score_truth(ws)
        tr = res["truth"]
        print("== truth")
        if "all_points" in tr:
            print("  all points:", tr["all_points"])
        print("  points per container:", tr["points_per_container"])
        for k, v in tr["per_track"].items():
            print(f"  {k}: {v}")
        for car in tr["cars"]:
            print(f"  car at {car['center']}: {car['points_in_car_total']} points inside; assigned: {car['assigned']}")
    if (ws / "truth" / "frames.csv").is_file() and (ws / "truth" / "rig.yaml").is_file():
        res["poses"] = score_poses(ws)
        print("== camera poses against truth (centre m, rotation deg)")
        for k, v in res["poses"].items():
            print(f"  {k}: {v}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return res


if __name__ == "__main__":
    main()
