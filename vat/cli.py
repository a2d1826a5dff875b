"""The ``vat`` command line: one sub-command per pipeline stage, plus simulate, run,
evaluate and demo.  User mistakes print one line (``vat: error: ...``) and exit 2."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from . import __version__
from .errors import VatError
from .workspace import Workspace

DESCRIPTION = """\
vat: shipping containers found, identified, counted and placed in 3D from a Spot CAM+
ring-camera survey.

Pipeline stages, in order (each reads the previous stage's files in the workspace):
  undistort -> detect -> track -> identify -> reconstruct -> model -> inventory
`vat run WORKSPACE` runs the stages this version has, skipping finished ones.
"""


def _log(msg: str) -> None:
    print(msg, flush=True)


def _cfg(args, preset=None):
    from .config import load_config
    cfg = load_config(preset or getattr(args, "config", None), getattr(args, "set", None))
    if getattr(args, "dask_workers", None) is not None:
        if args.dask_workers < 0:
            raise VatError("--workers", f"must be 0 (one per core) or more, got {args.dask_workers}")
        cfg.parallel.workers = args.dask_workers
    if getattr(args, "scheduler", None):
        cfg.parallel.scheduler = args.scheduler
    return cfg


def _run_stage(args, name: str, cfg=None, tracks_dir=None):
    """One stage on a workspace, stamped as ``vat run`` stamps it (so a later ``vat run``
    knows what it was made from); ``--tracks DIR`` is recorded as an outside input."""
    from .pipeline import run_stage
    cfg = cfg if cfg is not None else _cfg(args)
    kwargs, external = {}, {}
    if tracks_dir:
        kwargs["tracks_dir"] = tracks_dir
        external["track"] = f"external:{Path(tracks_dir).resolve()}"
    return run_stage(args.workspace, name, cfg, log=_log, external_inputs=external, **kwargs)


def cmd_simulate(args):
    from .config import scene_path
    from .simulate import simulate, simulate_random
    if args.random is not None:
        if args.workspace is not None:
            raise VatError("vat simulate", "with --random SEED give only the WORKSPACE (the scene is drawn from the seed)")
        simulate_random(args.random, args.scene, overwrite=args.overwrite, workers=args.workers, log=_log)
        return
    if args.workspace is None:
        raise VatError("vat simulate", "give SCENE.yaml and WORKSPACE (or --random SEED WORKSPACE)")
    simulate(scene_path(args.scene), args.workspace, overwrite=args.overwrite, workers=args.workers, log=_log)


def cmd_check(args):
    from .survey import load_survey
    _cfg(args)  # the settings are checked too: a misspelt --set fails here, not hours later
    s = load_survey(args.workspace)
    if args.full:
        from .survey import decode_all
        decode_all(s, log=_log)
    _log(f"check: {s.root}: OK, {len(s.frames)} frames, {s.n_images} images, cameras {', '.join(s.cameras)}; "
         f"{s.frames[-1].timestamp - s.frames[0].timestamp:.1f} s of survey")


def cmd_run(args):
    from .pipeline import run
    run(args.workspace, _cfg(args), log=_log)


def cmd_track(args):
    from .track import track_mot_file
    if args.mot_det:
        if not args.out:
            raise VatError("--out", "required with --mot-det (where to write the MOTChallenge tracks)")
        cfg = _cfg(args).track
        rows = track_mot_file(args.mot_det, args.out, preset=args.preset or cfg)
        _log(f"track: wrote {len(rows)} track rows to {args.out}")
        return
    if not args.workspace:
        raise VatError("track", "give a WORKSPACE, or --mot-det DET.txt --out TRACKS.txt")
    from .track import import_tracks
    if args.import_dir:
        from .workspace import locked
        with locked(args.workspace):
            import_tracks(args.workspace, args.import_dir, fmt=args.format, log=_log)
        return
    _run_stage(args, "track", _cfg(args, preset=args.preset))


def cmd_undistort(args):
    _run_stage(args, "undistort")


def cmd_detect(args):
    from .detect import detect_images
    cfg = _cfg(args)
    if args.images:
        if not args.out:
            raise VatError("--out", "required with --images (where to write the COCO results JSON)")
        detect_images(args.images, args.out, cfg.detect, log=_log)
        return
    if not args.workspace:
        raise VatError("detect", "give a WORKSPACE, or --images DIR --out results.json")
    _run_stage(args, "detect", cfg)


def cmd_identify(args):
    cfg = _cfg(args)
    if args.no_codes:
        cfg.identify.read_codes = False
    _run_stage(args, "identify", cfg, tracks_dir=args.tracks)


def cmd_tags(args):
    from .tags import tags_on_images
    doc = tags_on_images(args.images, args.out, family=args.family, backend=args.backend)
    n = sum(len(im["tags"]) for im in doc["images"])
    _log(f"tags: {n} tags in {len(doc['images'])} images -> {args.out}")


def cmd_read_codes(args):
    from .codes import codes_on_images
    doc = codes_on_images(args.images, args.out)
    n = sum(len(im["codes"]) for im in doc["images"])
    _log(f"read-codes: {n} valid ISO 6346 codes in {len(doc['images'])} images -> {args.out}")


def cmd_reconstruct(args):
    _run_stage(args, "reconstruct", tracks_dir=args.tracks)


def cmd_import(args):
    if args.kind == "strecha":
        from .import_strecha import import_strecha
        import_strecha(args.source, args.workspace, scale=args.scale, log=_log)
    elif args.kind == "rosbag":
        from .importers.rosbag import import_rosbag
        import_rosbag(args.source, args.workspace, cameras=args.cameras, pose_frame=args.pose_frame,
                      max_skew=args.max_skew, log=_log)
    elif args.kind == "spot":
        from .importers.spot import import_spot
        import_spot(args.source, args.workspace, cameras=args.cameras, pose_frame=args.pose_frame,
                    max_skew=args.max_skew, log=_log)


def cmd_model(args):
    cfg = _cfg(args)
    if args.kind:
        cfg.model.kind = args.kind
    _run_stage(args, "model", cfg, tracks_dir=args.tracks)


def cmd_inventory(args):
    _run_stage(args, "inventory")


def cmd_view(args):
    from .view import view
    view(args.workspace)


def cmd_render(args):
    from .view import render, topdown
    ws = Path(args.workspace)
    out = Path(args.out) if args.out else Workspace(ws).report / "scene.png"
    render(ws, out)
    top = out.with_name(out.stem + "_topdown.png")
    topdown(ws, top)
    _log(f"render: wrote {out} and {top}")


def cmd_diff(args):
    from .diff import diff_workspaces, evaluate_diff
    res = diff_workspaces(args.old, args.new, args.out, log=_log)
    if (Workspace(args.new).truth / "changes.json").is_file() and Workspace(args.old).truth.is_dir():
        ev = evaluate_diff(res, args.old, args.new)
        _log(f"diff: against truth: precision {ev['precision']:.2f}, recall {ev['recall']:.2f} "
             f"({ev['true_positives']} right, {ev['false_positives']} false, {ev['false_negatives']} missed)")


def cmd_evaluate(args):
    if args.mot_gt or args.mot_res:
        if not (args.mot_gt and args.mot_res):
            raise VatError("--mot-gt/--mot-res", "give both the ground truth and the results file")
        from .mot_metrics import format_mot_table, score_mot
        _log(format_mot_table({Path(args.mot_res).stem: score_mot(args.mot_gt, args.mot_res)}))
        return
    if not args.workspace:
        raise VatError("evaluate", "give a WORKSPACE (or --mot-gt GT.txt --mot-res RES.txt)")
    from .evaluate import evaluate_tracks, evaluate_workspace
    if args.detections:
        from .evaluate_detections import evaluate_detections, format_tables
        res = evaluate_detections(args.workspace)
        from .evaluate_detections import rows_of
        _log(format_tables(rows_of(Path(args.workspace).name, res)))
    elif args.tracks:
        evaluate_tracks(args.workspace, log=_log)
    else:
        evaluate_workspace(args.workspace, _cfg(args).evaluate, log=_log)


def cmd_demo(args):
    from .pipeline import run
    from .simulate import simulate
    ws = Path(args.workspace)
    if (Workspace(ws).survey / "frames.csv").is_file():
        _log(f"demo: reusing the simulated survey in {ws}")
    else:
        from .config import scene_path
        simulate(scene_path(args.scene), ws, overwrite=True, log=_log)
    run(ws, _cfg(args), log=_log)
    if Workspace(ws).inventory.is_file():
        from .evaluate import evaluate_workspace
        evaluate_workspace(ws, _cfg(args).evaluate, log=_log)
    else:
        _log("demo: no inventory yet (the stages that make it are not in this version), so nothing to evaluate; "
             f"the survey and its ground truth are in {ws}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vat", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"vat {__version__}")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", metavar="PRESET", help="a YAML preset (path or name in configs/); thesis values by default")
    common.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one setting, e.g. track.tracker=sort")
    par = argparse.ArgumentParser(add_help=False)
    par.add_argument("--workers", type=int, metavar="N", dest="dask_workers",
                     help="Dask worker processes for the stages' tasks (default: one per core; sets parallel.workers)")
    par.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                     help="send the tasks to this running Dask scheduler instead of a local cluster "
                          "(its workers must see the workspace at the same path; sets parallel.scheduler)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("simulate", parents=[common], help="render a simulated survey with exact ground truth",
                       description="Render SCENE.yaml into WORKSPACE/survey (the survey format) and WORKSPACE/truth; "
                                   "`vat simulate --random SEED WORKSPACE` renders a randomised yard drawn from SEED "
                                   "(its scene is written to WORKSPACE/truth/scene.yaml).")
    s.add_argument("scene", help="scene YAML, or a bundled scene's name (thesis_sunny, thesis_overcast, "
                                 "thesis_sunny_week2, yard_rows, tiny); with --random: the WORKSPACE")
    s.add_argument("workspace", nargs="?")
    s.add_argument("--random", type=int, metavar="SEED", default=None,
                   help="render a randomised yard drawn from SEED instead of a scene file")
    s.add_argument("--overwrite", action="store_true", help="replace an existing survey")
    s.add_argument("--workers", type=int, default=None, help="Dask worker processes that render (default: one per core, at most 4; 1: render here)")
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("check", parents=[common], help="validate a workspace's survey (rig, frames, images)",
                       description="Validate the survey (rig, frames, image headers) and the settings; "
                                   "--full also decodes every image (finds truncated or corrupt files).")
    s.add_argument("workspace")
    s.add_argument("--full", action="store_true", help="decode every image, not just its header")
    s.set_defaults(func=cmd_check)

    s = sub.add_parser("run", parents=[common, par], help="run all available stages in order, resuming finished work")
    s.add_argument("workspace")
    s.set_defaults(func=cmd_run)

    s = sub.add_parser("undistort", parents=[common], help="stage 1: fisheye -> pinhole images (cv2.fisheye maps)")
    s.add_argument("workspace")
    s.set_defaults(func=cmd_undistort)

    s = sub.add_parser("detect", parents=[common, par], help="stage 2: containers detected by the ONNX model",
                       description="Detect containers in a workspace's images (detections/cN.json, COCO results) "
                                   "or in a folder of plain images (--images DIR --out results.json); for "
                                   "photos of crowded yards, --set 'detect.tiles=[2, 3]' also runs the model on "
                                   "overlapping tiles of each image.")
    s.add_argument("workspace", nargs="?")
    s.add_argument("--images", metavar="DIR")
    s.add_argument("--out", metavar="JSON")
    s.set_defaults(func=cmd_detect)

    s = sub.add_parser("track", parents=[common, par], help="stage 3: per-camera SORT / ego-motion tracking",
                       description="Track a workspace's detections per camera (tracker: ego by default, "
                                   "--set track.tracker=sort for the paper's SORT), import tracks made elsewhere "
                                   "(--import), or track a MOTChallenge detection file (--mot-det).")
    s.add_argument("workspace", nargs="?")
    s.add_argument("--mot-det", metavar="DET.txt", help="MOTChallenge detections to track instead of a workspace")
    s.add_argument("--out", metavar="TRACKS.txt", help="output MOTChallenge tracks (with --mot-det)")
    s.add_argument("--preset", choices=["sort"], help="sort: the paper's max_age 1, min_hits 3, IoU 0.3")
    s.add_argument("--import", dest="import_dir", metavar="DIR",
                   help="import per-camera tracks (cN.txt MOTChallenge, or CVAT MOT 1.1 exports) instead of tracking")
    s.add_argument("--format", choices=["mot", "cvat"], default="mot", help="format of --import")
    s.set_defaults(func=cmd_track)

    s = sub.add_parser("identify", parents=[common, par], help="stage 4: AprilTags and ISO 6346 codes inside the track boxes")
    s.add_argument("workspace")
    s.add_argument("--tracks", metavar="DIR", help="per-camera tracks (default WORKSPACE/tracks)")
    s.add_argument("--no-codes", action="store_true", help="tags only (OCR takes about a second per box)")
    s.set_defaults(func=cmd_identify)

    s = sub.add_parser("tags", parents=[common], help="AprilTags on a folder of plain images")
    s.add_argument("--images", required=True, metavar="DIR")
    s.add_argument("--out", required=True, metavar="JSON")
    s.add_argument("--family", default="tag36h11")
    s.add_argument("--backend", default="auto", choices=["auto", "apriltag", "aruco"])
    s.set_defaults(func=cmd_tags)

    s = sub.add_parser("read-codes", parents=[common], help="ISO 6346 container codes on a folder of plain images")
    s.add_argument("--images", required=True, metavar="DIR")
    s.add_argument("--out", required=True, metavar="JSON")
    s.set_defaults(func=cmd_read_codes)

    s = sub.add_parser("reconstruct", parents=[common, par], help="stage 5: masked SIFT triangulated with the known poses (pycolmap)",
                       description="Features inside the track boxes, matched with the known rig poses, triangulated "
                                   "and bundle-adjusted in pycolmap: WORKSPACE/sparse (COLMAP model) and clouds/.")
    s.add_argument("workspace")
    s.add_argument("--tracks", metavar="DIR", help="per-camera MOTChallenge tracks (default WORKSPACE/tracks; "
                                                   "truth/mot for the ground-truth tracks)")
    s.set_defaults(func=cmd_reconstruct)

    s = sub.add_parser("model", parents=[common, par], help="stage 6: clean the clouds, fit and merge container models")
    s.add_argument("workspace")
    s.add_argument("--kind", choices=["cuboid", "sphere"], help="cuboid (default) or the thesis' sphere")
    s.add_argument("--tracks", metavar="DIR", help="the tracks the clouds came from (default WORKSPACE/tracks)")
    s.set_defaults(func=cmd_model)

    s = sub.add_parser("inventory", parents=[common], help="stage 7: inventory.json/.csv/.geojson and PLY exports")
    s.add_argument("workspace")
    s.set_defaults(func=cmd_inventory)

    s = sub.add_parser("view", parents=[common], help="interactive 3D view (Open3D window)")
    s.add_argument("workspace")
    s.set_defaults(func=cmd_view)

    s = sub.add_parser("render", parents=[common], help="draw the 3D scene and a top-down plot to PNG, offscreen")
    s.add_argument("workspace")
    s.add_argument("--out", metavar="PNG", help="default WORKSPACE/report/scene.png (+ _topdown.png)")
    s.set_defaults(func=cmd_render)

    s = sub.add_parser("import", parents=[common], help="make a workspace from another known-pose image set")
    s.add_argument("kind", choices=["strecha", "rosbag", "spot"],
                   help="strecha: Strecha et al. (fountain-P11, Herz-Jesus-P8); rosbag: a ROS 2 (sqlite3, MCAP) or "
                        "ROS 1 bag from the Spot ROS 2 driver; spot: a folder of Spot SDK ImageResponse files")
    s.add_argument("source", help="the set's folder, the bag (file or ROS 2 bag folder) or the ImageResponse folder")
    s.add_argument("workspace")
    s.add_argument("--scale", type=float, default=1.0, help="strecha: image scale (1.0 keeps the originals)")
    s.add_argument("--cameras", nargs="+", metavar="NAME",
                   help="rosbag: image topics, spot: image source names, in the order c0 c1 c2 c3 c4 "
                        "(default: the Spot body cameras left frontleft frontright right back)")
    s.add_argument("--pose-frame", choices=["vision", "odom"], default="vision",
                   help="rosbag, spot: the frame the body poses are given in (default vision)")
    s.add_argument("--max-skew", type=float, default=0.05, metavar="S",
                   help="rosbag, spot: images less than S seconds apart are one capture frame (default 0.05)")
    s.set_defaults(func=cmd_import)

    s = sub.add_parser("diff", parents=[common], help="what moved, what is new, what is gone between two surveys",
                       description="Match two workspaces' inventories (by tag/code, else by position) after aligning "
                                   "their vision frames if needed; writes NEW/diff/changes.json, .csv and .png.")
    s.add_argument("old")
    s.add_argument("new")
    s.add_argument("--out", metavar="DIR", help="default NEW/diff")
    s.set_defaults(func=cmd_diff)

    s = sub.add_parser("evaluate", parents=[common], help="score a workspace against its truth/ (thesis metrics)",
                       description="Inventory metrics (LA, LAGT, IDA, DM, errors) beside the thesis' table 4.3; "
                                   "--tracks for MOT metrics per camera; --mot-gt/--mot-res for two MOT files.")
    s.add_argument("workspace", nargs="?")
    s.add_argument("--tracks", action="store_true", help="score WORKSPACE/tracks against truth/mot")
    s.add_argument("--detections", action="store_true", help="COCO AP of WORKSPACE/detections against truth/boxes.json")
    s.add_argument("--mot-gt", metavar="GT.txt")
    s.add_argument("--mot-res", metavar="RES.txt")
    s.set_defaults(func=cmd_evaluate)

    s = sub.add_parser("demo", parents=[common, par], help="simulate the thesis' sunny survey once, then run and evaluate it")
    s.add_argument("--workspace", default="workspaces/demo", help="where the demo survey goes (default workspaces/demo)")
    s.add_argument("--scene", default="thesis_sunny", help="a scene name in configs/scenes/")
    s.set_defaults(func=cmd_demo)
    return p


def os_error_line(e: OSError) -> str:
    """One line for a file-system error: the path, what went wrong, what to do."""
    import errno
    path = e.filename or ""
    if e.filename2:
        path = f"{path} -> {e.filename2}"
    hint = {errno.EACCES: "check the permissions of this path (vat writes inside the workspace)",
            errno.EPERM: "check the permissions of this path (vat writes inside the workspace)",
            errno.EROFS: "the disk is read-only: copy the workspace somewhere writable",
            errno.ENOSPC: "the disk is full: free some space and run again (finished stages are kept)",
            errno.ENOTDIR: "a file stands where vat expects a folder: move it away",
            errno.EEXIST: "a file stands where vat writes a folder: move it away",
            errno.EISDIR: "a folder stands where vat writes a file: move it away"}.get(e.errno, "")
    what = e.strerror or type(e).__name__
    return f"{path}: {what.lower()}" + (f" ({hint})" if hint else "")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        args.func(args)
    except VatError as e:
        print(f"vat: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the file system said no: permissions, a read-only disk, a file where a folder goes, a full disk
        print(f"vat: error: {os_error_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vat: interrupted; finished stages are kept and a re-run resumes after them", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
