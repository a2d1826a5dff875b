"""Benchmark: vat on randomised yards it was never tuned on (issue #21, part 4).

    .venv/bin/python tools/bench_generalise.py N [--first-seed S] [--scale F] [--length M]
                                                 [--workdir DIR] [--config PRESET] [--set K=V ...]

Simulates N randomised yards (``vat simulate --random SEED``, seeds S, S+1, ..., S+N-1;
:mod:`vat.simulate.random_yard` says what is drawn), runs ``vat run`` and ``vat evaluate``
on each (fresh workspaces under ``--workdir``, each in a child process), and prints per
yard and in total: LA (of all containers, and of those the cameras showed in three images or
more: the truth's boxes; and how many containers any image shows at all), IDA, ISO codes
read, DM, count error, false containers, mean position and heading error, and size-class
accuracy (localized containers whose model has the true size class; and of the localized
containers whose length some image shows: ``length_shown``, column "size len").  The rows
and totals are also written to ``DIR/bench_generalise.json``.

**The default seeds (from 1000) were never used to choose any parameter**: the generator's
ranges and probabilities were set, and its tests written, on seeds below 100 and a few
hand-picked renders (0, 3, 7); its smoke runs used seeds below 1000.  Keep it that way: tune
on seeds below 1000, report on seeds from 1000.

``--scale 0.5`` halves every drawn image size (960x540 -> 480x270) and ``--length 10``
shortens the lane to 10 m: much faster, for checking that the benchmark runs; the figures
that count are those at ``--scale 1`` with the drawn lengths.  A yard's workspace is reused
when its ``truth/scene.yaml`` is the same draw (delete DIR to start afresh).

The yards are drawn without stacks unless ``--stacks`` is given (the rest of each yard is
the same either way): ``vat evaluate`` matches models to containers in the ground plane,
where a stacked container and the one under it share a footprint, so the upper one can
never count as localized and a model of it counts as a duplicate (DM).  Stacks are in the
simulator (``vat simulate --random SEED`` draws them) for the modelling work; score them
when evaluate matches in 3D.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

DEFAULT_FIRST_SEED = 1000
STAGES = ("detect", "track", "identify", "reconstruct", "model", "inventory")


def _vat() -> list[str]:
    exe = Path(sys.executable).parent / "vat"
    return [str(exe)] if exe.is_file() else [sys.executable, "-c", "import sys; from vat.cli import main; "
                                                                  "sys.exit(main(sys.argv[1:]))"]


def simulate_yard(seed: int, ws: Path, scale: float, length: float | None, workers: int | None,
                  stacks: bool = False) -> dict:
    """The randomised yard of ``seed`` in ``ws`` (rendered unless the same draw is there)."""
    from vat.simulate import simulate
    from vat.simulate.random_yard import random_scene, write_scene_yaml
    doc = random_scene(seed, image_factor=scale, length=length, stacks=stacks)
    have = ws / "truth" / "scene.yaml"
    if have.is_file():
        tmp = ws / ".bench_scene.yaml"
        write_scene_yaml(tmp, doc)
        same = tmp.read_text() == have.read_text()
        tmp.unlink()
        if same and (ws / "survey" / "frames.csv").is_file():
            return doc
    simulate(f"random:{seed}", ws, overwrite=True, workers=workers, log=lambda *a: None, scene_doc=doc)
    return doc


def run_vat(args: list[str], log_path: Path) -> int:
    with open(log_path, "a") as fh:
        fh.write(f"$ vat {' '.join(args)}\n")
        fh.flush()
        return subprocess.run(_vat() + args, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO).returncode


# A container counts as seen when the truth has its box (the thesis' VOC rule: at least
# 20 % of it visible) in this many images: the hits a track needs before it is reported
# (the thesis' T_min, ``track.min_hits``).  The rest no camera showed well enough to track.
SEEN_MIN_IMAGES = 3


def seen_containers(ws: Path, min_images: int = SEEN_MIN_IMAGES) -> set:
    """The containers of ``ws``'s truth that the cameras showed in ``min_images`` images or
    more (``truth/boxes.json``).  With ``min_images=1``, every container that any image
    shows by the truth's rule (20 % of it visible or more): all a pipeline can be expected to
    localize (a container seen only in smaller slivers may still be found)."""
    from collections import Counter
    boxes = json.loads((ws / "truth" / "boxes.json").read_text())
    n = Counter(a["container"] for a in boxes.get("annotations", []))
    return {c for c, k in n.items() if k >= min_images}


# A face counts as shown where the view ray is within arccos(1 / MAX_TILT) (64 degrees) of
# its normal: SIFT follows an affine tilt up to about 2.25 and fails beyond (Morel and Yu,
# "ASIFT", SIAM J. Imaging Sci. 2009), so a wall seen past it (down the 0.3 m gap between
# two containers side by side) gives no points to measure.
MAX_TILT = 2.25
FACE_STEP_M = 0.4  # face samples' spacing
SHOWN_FACE_SHARE = 0.5  # a face with a painted code counts as shown at this share of its samples


def _face_samples(box, face: str):
    """Sample points just outside one face of a simulated box (world), its outward normal
    and the samples' local x (along the container's length)."""
    import numpy as np
    L, W, H = box.size
    zs = box.z0 + np.arange(FACE_STEP_M / 2, H, FACE_STEP_M)
    sign = 1.0 if face[0] == "+" else -1.0
    if face[1] == "y":
        X, Z = np.meshgrid(np.arange(-L / 2 + FACE_STEP_M / 2, L / 2, FACE_STEP_M), zs)
        Y = np.full_like(X, sign * (W / 2 + 0.01))
    else:
        Y, Z = np.meshgrid(np.arange(-W / 2 + FACE_STEP_M / 2, W / 2, FACE_STEP_M), zs)
        X = np.full_like(Y, sign * (L / 2 + 0.01))
    Q = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    n = np.zeros(3)
    n["xy".index(face[1])] = sign
    return box.to_world(Q), box.dir_to_world(n[None])[0], Q[:, 0]


def length_shown(ws: Path) -> set:
    """The containers of ``ws``'s truth whose length some image shows: a side wall over half
    the container's length in one image, or a painted size-type code on a face (the door
    end, where the code is painted there too, or a side) that one image shows over
    ``SHOWN_FACE_SHARE`` of it.  A face sample counts where it is inside the image, unhidden
    by any box of the scene (containers, cars, the rest) and within ``MAX_TILT`` of face-on,
    with the true poses.  A container shown only by a plain end face (the front, or a door
    without a size-type code) shows nothing of its length: the model stage's ``length:
    unknown``, which ``vat evaluate`` does not count as a right size class."""
    import numpy as np

    from vat.geometry import invert_T, make_T, rot_z
    from vat.simulate import build_world
    from vat.simulate.scene import load_scene
    from vat.survey import load_frames, load_rig
    truth = ws / "truth"
    scene = load_scene(truth / "scene.yaml")
    world = build_world(scene)
    rig = load_rig(truth / "rig.yaml")
    frames = load_frames(truth / "frames.csv", rig, ws / "survey", check_images=False)
    vx, vy, vyaw = scene.vision_frame
    T_yard_vision = make_T(rot_z(vyaw), [vx, vy, 0.0])
    faces = {(b.owner, f): _face_samples(b, f) for b in world.boxes if b.owner >= 0 for f in ("-x", "+x", "-y", "+y")}
    share = dict.fromkeys(faces, 0.0)  # the largest share of a face that one image shows
    span = dict.fromkeys(faces, 0.0)  # the longest stretch of a side (m, along the length) one image shows
    for fr in frames:
        for cam in fr.images:
            rc = rig[cam]
            T_yard_cam = T_yard_vision @ fr.T_vision_body @ rc.T_body_camera
            T_cam_yard = invert_T(T_yard_cam)
            o = T_yard_cam[:3, 3]
            for key, (P, n, x) in faces.items():
                R = o - P
                dist = np.linalg.norm(R, axis=1)
                ok = R @ n >= dist / MAX_TILT
                if not ok.any():
                    continue
                uv, inside = rc.camera.project(P @ T_cam_yard[:3, :3].T + T_cam_yard[:3, 3])
                ok &= inside & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < rc.camera.width) & (uv[:, 1] < rc.camera.height)
                idx = np.nonzero(ok)[0]
                if not len(idx):
                    continue
                D = -R[idx] / dist[idx, None]
                for b in world.boxes:
                    keep = ~(b.intersect(o, D) < dist[idx] - 0.05)
                    idx, D = idx[keep], D[keep]
                if not len(idx):
                    continue
                share[key] = max(share[key], len(idx) / len(P))
                if key[1][1] == "y":
                    span[key] = max(span[key], float(x[idx].max() - x[idx].min()) + FACE_STEP_M)
    out = set()
    for k, c in enumerate(scene.containers):
        side = max(span[(k, "-y")], span[(k, "+y")])
        code = bool(c.code) and c.size_type_code is not None and (
            (c.markings.door_code and share[(k, "-x")] >= SHOWN_FACE_SHARE)
            or max(share[(k, "-y")], share[(k, "+y")]) >= SHOWN_FACE_SHARE)
        if side >= c.size[0] / 2 or code:
            out.add(c.id)
    return out


def yard_row(seed: int, doc: dict, metrics: dict, seconds: float, seen: set | None = None,
             shown: set | None = None, length: set | None = None) -> dict:
    """A yard's row; ``seen``: the containers shown in ``SEEN_MIN_IMAGES`` images or more,
    ``shown``: in one or more, ``length``: those whose length an image shows
    (``length_shown``; default: every container, for all three)."""
    from vat.evaluate import size_class_right
    w, h = int(round(1920 * doc["image_scale"])), int(round(1080 * doc["image_scale"]))
    per = metrics.get("per_asset") or []
    seen = {r["id"] for r in per} if seen is None else seen
    shown = {r["id"] for r in per} if shown is None else shown
    length = {r["id"] for r in per} if length is None else length
    pos = [r["position_error_m"] for r in per if r.get("position_error_m") is not None]
    head = [r["heading_error_deg"] for r in per if r.get("heading_error_deg") is not None]
    size_right = metrics.get("size_class_right", 0)  # evaluate's count: a length or height left unknown is not right
    layout = doc.get("_layout", {})
    return {
        "seed": seed, "image": f"{w}x{h}", "weather": doc["weather"], "assets": metrics["assets"],
        "localized": metrics["localized"], "seen": sum(1 for r in per if r["id"] in seen),
        "shown": sum(1 for r in per if r["id"] in shown),
        "localized_seen": sum(1 for r in per if r["id"] in seen and r.get("localized")),
        "localized_length_shown": sum(1 for r in per if r["id"] in length and r.get("localized")),
        "size_right_length_shown": sum(1 for r in per if r["id"] in length and size_class_right(r)),
        "tagged": metrics["tagged"], "identified": metrics["identified"],
        "coded": metrics["coded"], "codes_read": metrics["codes_read"], "DM": metrics["DM"],
        "count_error": metrics["count_error"], "false_containers": metrics["false_containers"],
        "position_errors_m": pos, "heading_errors_deg": head, "size_class_right": size_right,
        "size_class_unknown": metrics.get("size_class_unknown", 0),
        "mean_position_error_m": sum(pos) / len(pos) if pos else None,
        "mean_heading_error_deg": sum(head) / len(head) if head else None,
        "size_painted": sum(1 for c in doc["containers"] if (c.get("markings") or {}).get("size_code", True)),
        "layout": " ".join(f"{k}={v}" for k, v in layout.items() if v), "seconds": round(seconds, 1)}


def _f(v, fmt):
    return "-" if v is None else format(v, fmt)


def print_table(rows: list[dict], failed: list[dict]) -> dict:
    head = (f"{'seed':>5} {'image':>9} {'weather':>8} {'LA':>6} {'LA seen':>7} {'shown':>5} {'IDA':>5} {'codes':>6} "
            f"{'DM':>3} {'count':>6} {'false':>5} {'pos m':>6} {'head deg':>8} {'size':>6} {'size len':>8} {'painted':>7} "
            f"{'s':>6}  layout")
    print(head)
    for r in rows:
        print(f"{r['seed']:>5} {r['image']:>9} {r['weather']:>8} {r['localized']:>3}/{r['assets']:<2} "
              f"{r['localized_seen']:>4}/{r['seen']:<2} {r['shown']:>5} "
              f"{r['identified']:>2}/{r['tagged']:<2} {r['codes_read']:>3}/{r['coded']:<2} {r['DM']:>3} "
              f"{r['count_error']:>+6d} {r['false_containers']:>5} {_f(r['mean_position_error_m'], '6.3f')} "
              f"{_f(r['mean_heading_error_deg'], '8.2f')} {r['size_class_right']:>3}/{r['localized']:<2} "
              f"{r['size_right_length_shown']:>5}/{r['localized_length_shown']:<2} "
              f"{r['size_painted']:>3}/{r['assets']:<3} {r['seconds']:>6.0f}  {r['layout']}")
    for f in failed:
        print(f"{f['seed']:>5} FAILED at {f['stage']} (see {f['log']})")
    tot = {k: sum(r[k] for r in rows) for k in ("assets", "localized", "seen", "shown", "localized_seen", "tagged",
                                                "identified", "coded", "codes_read", "DM", "count_error",
                                                "false_containers", "size_class_right", "localized_length_shown",
                                                "size_right_length_shown")}
    pos = [e for r in rows for e in r["position_errors_m"]]
    hd = [e for r in rows for e in r["heading_errors_deg"]]
    tot.update({
        "yards": len(rows), "failed": len(failed), "yards_with_DM": sum(1 for r in rows if r["DM"]),
        "abs_count_error": sum(abs(r["count_error"]) for r in rows),
        "LA": tot["localized"] / tot["assets"] if tot["assets"] else None,
        "LA_seen": tot["localized_seen"] / tot["seen"] if tot["seen"] else None,
        "shown_share": tot["shown"] / tot["assets"] if tot["assets"] else None,
        "IDA": tot["identified"] / tot["tagged"] if tot["tagged"] else None,
        "size_class_accuracy": tot["size_class_right"] / tot["localized"] if tot["localized"] else None,
        "size_class_accuracy_length_shown": (tot["size_right_length_shown"] / tot["localized_length_shown"]
                                             if tot["localized_length_shown"] else None),
        "mean_position_error_m": sum(pos) / len(pos) if pos else None,
        "max_position_error_m": max(pos) if pos else None,
        "mean_heading_error_deg": sum(hd) / len(hd) if hd else None})
    print(f"total: {tot['yards']} yards ({tot['failed']} failed), {tot['assets']} containers: "
          f"LA {tot['localized']}/{tot['assets']} ({_f(tot['LA'], '.1%')}; of the {tot['seen']} seen in "
          f"{SEEN_MIN_IMAGES} images or more {tot['localized_seen']}, {_f(tot['LA_seen'], '.1%')}; "
          f"{tot['shown']} ({_f(tot['shown_share'], '.1%')}) shown in any image, 20 % visible or more), "
          f"IDA {tot['identified']}/{tot['tagged']} ({_f(tot['IDA'], '.1%')}), "
          f"codes {tot['codes_read']}/{tot['coded']}, DM {tot['DM']} (in {tot['yards_with_DM']} yards), "
          f"count error {tot['count_error']:+d} (|sum| per yard {tot['abs_count_error']}), "
          f"false containers {tot['false_containers']}, "
          f"position error mean {_f(tot['mean_position_error_m'], '.3f')} m "
          f"(max {_f(tot['max_position_error_m'], '.2f')}), "
          f"heading {_f(tot['mean_heading_error_deg'], '.2f')} deg, "
          f"size class {tot['size_class_right']}/{tot['localized']} ({_f(tot['size_class_accuracy'], '.1%')}; "
          f"of the {tot['localized_length_shown']} whose length an image shows {tot['size_right_length_shown']}, "
          f"{_f(tot['size_class_accuracy_length_shown'], '.1%')})")
    return tot


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("n", type=int, help="how many yards")
    ap.add_argument("--first-seed", type=int, default=DEFAULT_FIRST_SEED,
                    help=f"the first yard's seed (default {DEFAULT_FIRST_SEED}: seeds never tuned on)")
    ap.add_argument("--scale", type=float, default=1.0, help="multiplies the drawn image size (0.5: quick runs)")
    ap.add_argument("--length", type=float, default=None, help="lane length (m) instead of the drawn 18-32 m")
    ap.add_argument("--stacks", action="store_true",
                    help="keep the drawn stacks (scored in the ground plane: see above)")
    ap.add_argument("--workdir", default="/tmp/vat-generalise", help="where the yards' workspaces go")
    ap.add_argument("--workers", type=int, default=None, help="render processes")
    ap.add_argument("--config", default=None, help="vat run's preset")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="vat run's overrides")
    ap.add_argument("--from", dest="from_stage", choices=STAGES, default=None,
                    help="re-run this stage and the ones after it on yards already run (their earlier "
                         "stages' outputs kept), e.g. --from model after a change to the model stage")
    args = ap.parse_args()
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    opts = (["--config", args.config] if args.config else []) + [a for s in args.set for a in ("--set", s)]
    rows, failed = [], []
    for seed in range(args.first_seed, args.first_seed + args.n):
        ws = workdir / f"yard_{seed}"
        log = workdir / f"yard_{seed}.log"
        t0 = time.time()
        doc = simulate_yard(seed, ws, args.scale, args.length, args.workers, args.stacks)
        t_sim = time.time() - t0
        stage = "run"
        if args.from_stage and (ws / "report" / "metrics.json").is_file():
            rc = 0
            for stage in STAGES[STAGES.index(args.from_stage):]:
                rc = run_vat([stage, str(ws)] + opts, log)
                if rc:
                    break
        else:
            rc = run_vat(["run", str(ws)] + opts, log)
        if rc == 0:
            stage = "evaluate"
            rc = run_vat(["evaluate", str(ws)] + opts, log)
        if rc != 0:
            failed.append({"seed": seed, "stage": stage, "log": str(log)})
            print(f"yard {seed}: vat {stage} failed (exit {rc}); see {log}", flush=True)
            continue
        metrics = json.loads((ws / "report" / "metrics.json").read_text())
        rows.append(yard_row(seed, doc, metrics, time.time() - t0, seen_containers(ws), seen_containers(ws, 1),
                             length_shown(ws)))
        print(f"yard {seed}: {len(doc['containers'])} containers, {rows[-1]['image']}, simulated in {t_sim:.0f} s, "
              f"run and evaluated in {time.time() - t0 - t_sim:.0f} s", flush=True)
    print()
    tot = print_table(rows, failed)
    out = {"first_seed": args.first_seed, "n": args.n, "scale": args.scale, "length": args.length, "stacks": args.stacks,
           "yards": rows, "failed": failed, "total": tot}
    (workdir / "bench_generalise.json").write_text(json.dumps(out, indent=1))
    print(f"wrote {workdir / 'bench_generalise.json'}")


if __name__ == "__main__":
    main()
