"""vat's reconstruction stage against pycolmap's own SfM from scratch, side by side.

    nice -n 15 .venv/bin/python tools/bench_sfm_compare.py WORKSPACE [--tracks DIR] [--out DIR]
           [--masks] [--overlap 10] [--skip-vat] [--json PATH]

Runs, in one process and one after the other:

* **vat**: ``vat.reconstruct.reconstruct`` (masked SIFT in the track boxes, pairs from the
  tracks, epipolar verification with the known poses, ``estimate_triangulation``,
  structure-only BA) on ``WORKSPACE`` (its ``sparse/`` and ``clouds/`` are rewritten);
* **pycolmap SfM**, what a user would otherwise pick: ``pycolmap.extract_features`` (one
  call per ring camera, with that camera's factory intrinsics as ``OPENCV_FISHEYE``; whole
  images, or the enlarged track boxes as masks with ``--masks``), ``pycolmap.match_sequential``
  (``--overlap`` neighbours by image name, i.e. within each camera's sequence) and
  ``pycolmap.incremental_mapping`` (poses unknown; triangulation and BA interleaved, so only
  their sum is timed), into ``--out`` (default ``WORKSPACE/../<name>_sfm``).

and prints the time of each step, the images registered, the points, the mean
reprojection error, and for the SfM model whether it is metric and in the vision frame:
the similarity (scale, rotation, translation) that aligns its camera centres to the
survey's, and when ``truth/containers.json`` exists the distance of its points to the true
container surfaces before and after that alignment.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vat.reconstruct import distance_to_box_surface, load_tracks, reconstruct  # noqa: E402
from vat.reconstruct.features import _enlarge  # noqa: E402
from vat.survey import load_survey  # noqa: E402


def _surface_stats(X, truth):
    if not len(X):
        return None
    d = np.min([distance_to_box_surface(X, c["corners"]) for c in truth], axis=0)
    return {"median_m": float(np.median(d)), "p90_m": float(np.percentile(d, 90)), "within_5cm": float(np.mean(d < 0.05))}


def write_masks(survey, tracks_dir, mask_dir, margin=0.10):
    """One PNG per image (``<image name>.png``): white inside the enlarged track boxes."""
    import cv2
    mot = load_tracks(survey, tracks_dir, log=lambda m: None)
    frames = {f.index: f for f in survey.frames}
    boxes = {}
    for cam, rows in mot.items():
        for r in rows:
            f = frames.get(int(r[0]) - 1)
            if f is not None and cam in f.images:
                boxes.setdefault(f.images[cam], []).append((cam, r[2:6]))
    for f in survey.frames:
        for cam, name in f.images.items():
            c = survey.cameras[cam].camera
            m = np.zeros((c.height, c.width), np.uint8)
            for _, (x, y, w, h) in boxes.get(name, []):
                x0, y0, x1, y1 = _enlarge([x, y, x + w, y + h], margin, c.width, c.height)
                m[int(max(0, y0)):int(y1) + 1, int(max(0, x0)):int(x1) + 1] = 255
            p = mask_dir / f"{name}.png"
            p.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(p), m)


def run_sfm(ws: Path, out: Path, tracks_dir: Path, masks: bool, overlap: int, log=print) -> dict:
    import pycolmap
    survey = load_survey(ws)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    db = out / "database.db"
    t = {}
    reader_mask = None
    if masks:
        t0 = time.perf_counter()
        write_masks(survey, tracks_dir, out / "masks")
        reader_mask = out / "masks"
        t["masks"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    for cam, rc in survey.cameras.items():
        names = sorted(f.images[cam] for f in survey.frames if cam in f.images)
        params = list(rc.camera.params)
        params[2] += 0.5  # COLMAP pixel centres
        params[3] += 0.5
        ro = pycolmap.ImageReaderOptions()
        ro.camera_model = "OPENCV_FISHEYE"
        ro.camera_params = ",".join(f"{p:.10g}" for p in params)
        if reader_mask is not None:
            ro.mask_path = str(reader_mask)
        pycolmap.extract_features(db, survey.root, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=ro, device=pycolmap.Device.cpu)
    t["features"] = time.perf_counter() - t0
    log(f"sfm: features {t['features']:.1f} s")
    t0 = time.perf_counter()
    po = pycolmap.SequentialPairingOptions()
    po.overlap = int(overlap)
    pycolmap.match_sequential(db, pairing_options=po, device=pycolmap.Device.cpu)
    t["matching"] = time.perf_counter() - t0
    log(f"sfm: matching {t['matching']:.1f} s")
    t0 = time.perf_counter()
    (out / "sparse").mkdir()
    recs = pycolmap.incremental_mapping(db, survey.root, out / "sparse")
    t["mapping (triangulation + BA)"] = time.perf_counter() - t0
    log(f"sfm: incremental mapping {t['mapping (triangulation + BA)']:.1f} s, {len(recs)} model(s)")
    res = {"timings": {k: round(v, 2) for k, v in t.items()}, "num_models": len(recs),
           "num_images": survey.n_images}
    if not recs:
        return res
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    rec.update_point_3d_errors()
    res.update(registered_images=int(rec.num_reg_images()), num_points3D=int(rec.num_points3D()),
               mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
               models_registered=[int(r.num_reg_images()) for r in recs.values()])
    # metric? vision frame?  align its camera centres to the survey's
    by_name = {f.images[c]: (f, c) for f in survey.frames for c in f.images}
    names, C = [], []
    for im in rec.images.values():
        if im.has_pose and im.name in by_name:
            f, c = by_name[im.name]
            T = survey.cam_from_world(f, c)
            names.append(im.name)
            C.append(-T[:3, :3].T @ T[:3, 3])
    C = np.array(C)
    X = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
    truth_p = ws / "truth" / "containers.json"
    truth = json.loads(truth_p.read_text())["containers"] if truth_p.is_file() else None
    if truth is not None:
        res["surface_unaligned"] = _surface_stats(X, truth)
    ro = pycolmap.RANSACOptions()
    ro.max_error = 0.5
    sim = pycolmap.align_reconstruction_to_locations(rec, names, C, 3, ro) if len(names) >= 3 else None
    if sim is not None:
        R = sim.rotation.matrix()
        ang = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))
        rec.transform(sim)
        Ca = np.array([rec.find_image_with_name(n).projection_center() for n in names])
        err = np.linalg.norm(Ca - C, axis=1)
        res["alignment_to_survey"] = {"scale": float(sim.scale), "rotation_deg": ang,
                                      "translation_m": float(np.linalg.norm(sim.translation)),
                                      "centre_error_median_m": float(np.median(err)),
                                      "centre_error_p90_m": float(np.percentile(err, 90))}
        if truth is not None:
            Xa = np.array([p.xyz for p in rec.points3D.values()]).reshape(-1, 3)
            res["surface_after_alignment"] = _surface_stats(Xa, truth)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("workspace")
    ap.add_argument("--tracks", help="tracks folder (default WORKSPACE/tracks; truth/mot for ground truth)")
    ap.add_argument("--out", help="SfM working folder (default WORKSPACE/../<name>_sfm)")
    ap.add_argument("--masks", action="store_true", help="SfM features only inside the enlarged track boxes")
    ap.add_argument("--overlap", type=int, default=10, help="match_sequential overlap")
    ap.add_argument("--skip-vat", action="store_true", help="read vat's numbers from WORKSPACE/sparse/summary.json")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args(argv)
    ws = Path(a.workspace)
    tracks = Path(a.tracks) if a.tracks else ws / "tracks"
    out = Path(a.out) if a.out else ws.parent / f"{ws.name}_sfm"
    res = {}
    if a.skip_vat:
        s = json.loads((ws / "sparse" / "summary.json").read_text())
    else:
        s = reconstruct(ws, tracks_dir=tracks)
    res["vat"] = {"timings": s["timings"], "registered_images": s["num_images"], "num_images": s["num_images"],
                  "num_points3D": s["num_points3D"], "mean_reprojection_error": s["mean_reprojection_error"]}
    if (ws / "truth" / "containers.json").is_file():
        import pycolmap
        truth = json.loads((ws / "truth" / "containers.json").read_text())["containers"]
        X = np.array([p.xyz for p in pycolmap.Reconstruction(str(ws / "sparse")).points3D.values()]).reshape(-1, 3)
        res["vat"]["surface"] = _surface_stats(X, truth)
    res["sfm"] = run_sfm(ws, out, tracks, a.masks, a.overlap)
    v, f = res["vat"], res["sfm"]
    ft = f["timings"]
    rows = [
        ("features (s)", v["timings"].get("features"), ft.get("features")),
        ("matching (s)", v["timings"].get("matching"), ft.get("matching")),
        ("triangulation (s)", v["timings"].get("triangulation"), None),
        ("bundle adjustment (s)", v["timings"].get("bundle_adjustment"), None),
        ("mapping = triangulation + BA (s)", round(v["timings"].get("triangulation", 0) + v["timings"].get("bundle_adjustment", 0), 2),
         ft.get("mapping (triangulation + BA)")),
        ("total (s)", v["timings"].get("total"), round(sum(ft.values()), 2)),
        ("images registered", f"{v['registered_images']}/{v['num_images']}",
         f"{f.get('registered_images', 0)}/{f['num_images']} ({f['num_models']} models)"),
        ("points", v["num_points3D"], f.get("num_points3D")),
        ("mean reprojection error (px)", round(v["mean_reprojection_error"], 3),
         round(f["mean_reprojection_error"], 3) if "mean_reprojection_error" in f else None),
        ("metric, vision frame", "yes (survey poses)",
         ("no: scale {scale:.3f}, rotated {rotation_deg:.1f} deg, shifted {translation_m:.1f} m".format(**f["alignment_to_survey"])
          if "alignment_to_survey" in f else "no (no alignment)")),
    ]
    if "surface" in v:
        def fmt(d):
            return f"median {d['median_m']:.3f}, p90 {d['p90_m']:.3f}" if d else None
        rows.append(("point-to-true-surface (m)", fmt(v["surface"]),
                     f"as is: {fmt(f.get('surface_unaligned'))}; after Sim3 to survey: {fmt(f.get('surface_after_alignment'))}"))
    print("\n== vat reconstruct vs pycolmap SfM from scratch (" + ("masked" if a.masks else "whole images") + ")")
    w = max(len(r[0]) for r in rows)
    print(f"  {'':{w}}  {'vat':>22}  pycolmap SfM")
    for name, x, y in rows:
        print(f"  {name:{w}}  {str(x):>22}  {y}")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1) + "\n")
    return res


if __name__ == "__main__":
    main()
