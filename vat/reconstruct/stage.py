"""The reconstruction stage: ``reconstruct(workspace)``, the steps in order (features,
matching, triangulation, bundle adjustment, filtering), and writing ``sparse/`` and
``clouds/``."""
from __future__ import annotations

import copy
import shutil
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from ..config import ReconstructConfig
from ..geometry import camera_model_name, invert_T
from ..errors import VatError
from ..io import atomic_dir, write_cloud_ply, write_json
from ..parallel import Workers, chunks, task_survey
from ..survey import Survey, load_survey
from .bundle import bundle_adjust, resolve_ba_refine
from .features import ImageData, extract_features, load_descriptors, load_keypoints
from .matching import _cross_track_pairs, intra_track_pairs, match_pair
from .occluders import _filter_occluders, _point_tracks, memberships, observations
from .rig import build_rig_reconstruction
from ..workspace import Workspace, read_tracks
from .triangulate import build_feature_tracks, triangulate

OPTIONS = ("box_margin", "max_crop_side", "crop_scale", "max_features", "sift_contrast_threshold", "far_offsets",
           "cross_views", "cross_min_frac", "cross_max_angle_deg", "tri_max_error_px", "ba_loss_scale_px",
           "ba_function_tolerance", "max_error_px", "max_depth_m",
           "occluder_filter", "occluder_rel_tol", "ba_min_frame_obs", "ba_min_camera_obs",
           "ba_max_rotation_change_deg", "ba_max_position_change_m", "ref_sensor")
"""The ReconstructConfig fields the steps read from the ``opts`` dict (beside the thesis'
``ratio``, ``frame_window``, ``epipolar_px``, ``min_tri_angle_deg`` and the BA choice)."""
DEFAULTS = {k: getattr(ReconstructConfig(), k) for k in OPTIONS}
"""Their defaults (``configs/default.yaml``'s reconstruct section says what each means)."""


def _track_name(key) -> str:
    return f"{key[0]}:{key[1]}"


def load_tracks(survey: Survey, tracks_dir: Path, log=print) -> dict[str, np.ndarray]:
    """Per camera the MOT rows (frame, id, x, y, w, h, ...) of ``tracks_dir/<cam>.txt``."""
    return read_tracks(tracks_dir, survey.cameras)


def reconstruct(workspace, cfg: ReconstructConfig | None = None, tracks_dir=None, log=print, workers=None,
                **options) -> dict:
    """Runs the reconstruction stage on ``workspace`` (see the package docstring).

    in:  workspace with ``survey/`` and ``tracks/`` (or ``tracks_dir``); cfg (thesis
         defaults); ``options`` override single ReconstructConfig fields (e.g.
         ``max_crop_side=1600``; benchmarks use it); ``workers``: where the features'
         image chunks and the matching's pair chunks run (:mod:`vat.parallel`; default
         here, in order).
    out: ``sparse/`` and ``clouds/`` written atomically; returns a summary dict with
         ``num_points3D``, ``mean_reprojection_error``, ``timings`` (s per step),
         ``track_links`` and the paths.
    """
    cfg = cfg or ReconstructConfig()
    unknown = set(options) - set(OPTIONS)
    if unknown:
        raise TypeError(f"reconstruct: unknown option(s) {', '.join(sorted(unknown))}")
    opts = {k: options.get(k, getattr(cfg, k)) for k in OPTIONS}
    if not 0.0 < float(opts["crop_scale"]) <= 1.0:
        raise VatError("reconstruct.crop_scale", f"must lie in (0, 1], got {opts['crop_scale']}")
    ws = Path(workspace)
    workers = workers or Workers.here(log)
    timings = {}
    t_all = time.perf_counter()
    survey = load_survey(ws)
    refine, prior_sigma = resolve_ba_refine(cfg, survey)  # fails before the slow steps on a bad setting
    tdir = Path(tracks_dir) if tracks_dir is not None else Workspace(ws).tracks
    mot = load_tracks(survey, tdir, log)

    rec, image_ids, cam_ids = build_rig_reconstruction(survey, opts["ref_sensor"])
    images = _images_with_boxes(survey, mot, image_ids, log)
    n_boxes = sum(len(im.boxes) for im in images)
    log(f"reconstruct: {len(survey.frames)} frames, {len(images)} images, {n_boxes} track boxes "
        f"from {tdir}")

    # 1. features
    t0 = time.perf_counter()
    desc_dir = Path(tempfile.mkdtemp(prefix=".descriptors.", suffix=".tmp", dir=ws))  # a killed run's is cleaned
    try:
        extract_features(images, survey, opts, ws, desc_dir, log, workers)
        timings["features"] = time.perf_counter() - t0
        n_feat = sum(len(im.xy) for im in images)
        log(f"reconstruct: {n_feat} features in {timings['features']:.1f} s")
        tracks = _track_views(images)

        # 2. matching and 3. triangulation
        centres = np.array([invert_T(im.cfw)[:3, 3] for im in images])
        matches, pts = _match_and_triangulate(images, tracks, survey, rec, cam_ids, centres, cfg, opts, timings,
                                              workers, ws, log)
    finally:
        shutil.rmtree(desc_dir, ignore_errors=True)
    _add_points(rec, images, pts)

    # 4. bundle adjustment (structure only unless cfg.ba_refine says more), then filtering
    t0 = time.perf_counter()
    ba_summary = bundle_adjust(rec, opts, log, refine=refine, prior_sigma_m=prior_sigma)
    timings["bundle_adjustment"] = time.perf_counter() - t0
    point_tracks, mre = _filter_points(rec, images, centres, opts, log)
    links, per_track = _track_links(point_tracks)

    # write
    timings["total"] = time.perf_counter() - t_all
    summary = {
        "num_images": len(images), "num_tracks": len(tracks), "num_features": n_feat,
        "num_matches": int(sum(len(m) for m in matches.values())),
        "num_points3D": int(rec.num_points3D()), "mean_reprojection_error": mre,
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "camera_model": sorted({camera_model_name(rc.camera) for rc in survey.cameras.values()}),
        "ref_sensor": opts["ref_sensor"] if opts["ref_sensor"] in survey.cameras else next(iter(survey.cameras)),
        "tracks_dir": str(tdir), "timings": {k: round(v, 3) for k, v in timings.items()},
        "ba": ba_summary, "config": {**{k: getattr(cfg, k) for k in ("ratio", "frame_window", "epipolar_px", "min_tri_angle_deg",
                                                                      "ba_refine", "ba_prior_sigma_m")},
                                     **{k: (list(v) if isinstance(v, tuple) else v) for k, v in opts.items()}},
        "points_per_track": {_track_name(k): n for k, n in sorted(per_track.items())},
    }
    _write_sparse(Workspace(ws).sparse, rec, links, point_tracks, summary)
    n_clouds = _write_clouds(Workspace(ws).clouds, rec, point_tracks)
    summary["sparse"] = str(Workspace(ws).sparse)
    summary["clouds"] = str(Workspace(ws).clouds)
    summary["track_links"] = links
    log(f"reconstruct: wrote {ws / 'sparse'} and {ws / 'clouds'} ({n_clouds} track clouds, "
        f"{sum(1 for l in links if l['cross_camera'])} cross-camera links) in {timings['total']:.1f} s")
    return summary


def _images_with_boxes(survey: Survey, mot: dict, image_ids: dict, log=print) -> list[ImageData]:
    """Every image of the survey, in frame then camera order, with its pose and the track
    boxes that fall on it (clipped to the image; boxes under 4 px a side are left out)."""
    frames_by_index = {f.index: f for f in survey.frames}
    images: list[ImageData] = []
    lookup = {}
    for fr in survey.frames:
        for c in survey.cameras:
            if c in fr.images:
                im = ImageData(image_ids[(fr.index, c)], fr.index, c, survey.image_path(fr, c))
                im.cfw = survey.cam_from_world(fr, c)
                im.area = float(survey.cameras[c].camera.width * survey.cameras[c].camera.height)
                lookup[(fr.index, c)] = len(images)
                images.append(im)
    skipped = 0
    for c, rows in mot.items():
        cam = survey.cameras[c].camera
        for r in rows:
            fi = int(r[0]) - 1
            key = lookup.get((fi, c))
            if key is None or fi not in frames_by_index:
                skipped += 1
                continue
            x0, y0 = max(0.0, r[2]), max(0.0, r[3])
            x1, y1 = min(cam.width - 1.0, r[2] + r[4]), min(cam.height - 1.0, r[3] + r[5])
            if x1 - x0 < 4 or y1 - y0 < 4:
                continue
            images[key].boxes[(c, int(r[1]))] = np.array([x0, y0, x1, y1])
    if skipped:
        log(f"reconstruct: {skipped} track boxes name frames or images the survey lacks; ignored")
    return images


def _track_views(images) -> dict:
    """Track -> the indices (in ``images``) of the views holding its features, in frame order."""
    tracks = defaultdict(list)
    for li, im in enumerate(images):
        for key in im.members:
            tracks[key].append(li)
    for key in tracks:
        tracks[key].sort(key=lambda li: images[li].frame_index)
    return tracks


PAIRS_PER_TASK = 64
"""View pairs per matching task (a few ms to tens of ms a pair)."""


def match_chunk(workspace: str, pairs: list, views: dict, cfg, opts: dict) -> list:
    """One task: :func:`match_pair` for ``pairs`` [(image a, image b, track a, track b)];
    ``views`` holds those images without descriptors, keypoints and rays, read here from
    their files; returns the (M, 2) match arrays in order."""
    survey = task_survey(workspace)
    loaded = {}  # this task's own copies: the views it was given stay as they came
    for li, v in views.items():
        w = copy.copy(v)
        if w.desc is None:
            w.desc = load_descriptors(v.desc_file)
        if w.xy is None:
            w.xy, w.rays = load_keypoints(v.desc_file)
        loaded[li] = w
    return [match_pair(loaded[a], loaded[a].members[ka], loaded[b], loaded[b].members[kb], survey, cfg, opts)
            for a, b, ka, kb in pairs]


def _views_for(images, pairs) -> dict:
    """The views a matching task needs, without descriptors, keypoints and rays where
    they are on disk (the task reads them from their files: a task's arguments pass
    through this process's Dask scheduler), with only those tracks' members."""
    need = defaultdict(set)
    for a, b, ka, kb in pairs:
        need[a].add(ka)
        need[b].add(kb)
    out = {}
    for li, keys in need.items():
        im = images[li]
        v = ImageData(im.image_id, im.frame_index, im.cam, im.path)
        v.cfw, v.area, v.desc, v.desc_file = im.cfw, im.area, im.desc, im.desc_file
        if im.desc_file is None:  # features set here, not read from files
            v.xy, v.rays = im.xy, im.rays
        v.members = {k: im.members[k] for k in keys}
        out[li] = v
    return out


def _run_matching(pairs, matches, label, images, cfg, opts, workers, workspace, log=print) -> int:
    """Matches the track views of every pair ``(image a, image b, track a, track b)`` into
    ``matches`` ({(a, b) with a < b: (M, 2) feature indices}), in chunks of pairs on
    ``workers``; returns the matches added."""
    parts = chunks(pairs, max(1, -(-len(pairs) // PAIRS_PER_TASK)))
    tasks = [(str(workspace), part, _views_for(images, part), cfg, opts) for part in parts]
    n = 0
    results = [m for part in workers.map(match_chunk, tasks, f"reconstruct: {label}",
                                         sizes=[len(t[1]) for t in tasks], unit="pairs") for m in part]
    for (a, b, ka, kb), m in zip(pairs, results):
        if len(m):
            key = (a, b) if a < b else (b, a)
            if a > b:
                m = m[:, ::-1]
            matches[key] = np.unique(np.concatenate([matches[key], m]), axis=0) if key in matches else m
            n += len(m)
    return n


def _match_and_triangulate(images, tracks, survey, rec, cam_ids, centres, cfg, opts, timings, workers, workspace,
                           log=print):
    """Steps 2 and 3: matches within tracks, a first triangulation, from it the pairs across
    tracks and cameras and their matches, then the triangulation of all of them.  Adds the
    steps' times to ``timings``; returns (matches, [(xyz, obs (k, 2)), ...])."""
    import pycolmap
    pc_cameras = {c: rec.camera(cid) for c, cid in cam_ids.items()}
    rigid = [pycolmap.Rigid3d(im.cfw[:3, :]) for im in images]

    # 2a. matching within tracks
    t0 = time.perf_counter()
    matches: dict[tuple[int, int], np.ndarray] = {}
    pairs = intra_track_pairs(images, tracks, cfg, opts)
    n_m = _run_matching(pairs, matches, "matching within tracks", images, cfg, opts, workers, workspace, log)
    timings["matching"] = time.perf_counter() - t0
    log(f"reconstruct: {len(pairs)} pairs within {len(tracks)} tracks, {n_m} verified matches")

    # 3a. first triangulation (also what the cross-track pairs are found from)
    t0 = time.perf_counter()
    pts = triangulate(images, build_feature_tracks(images, matches), pc_cameras, rigid, centres, cfg, opts, log,
                      workers)
    timings["triangulation"] = time.perf_counter() - t0

    # 2b. cross-camera (and cross-track) pairs
    t0 = time.perf_counter()
    cross = _cross_track_pairs(images, tracks, pts, survey, opts)
    n_c = _run_matching(cross, matches, "matching across tracks", images, cfg, opts, workers, workspace, log)
    timings["matching"] += time.perf_counter() - t0
    log(f"reconstruct: {len(cross)} cross-track pairs, {n_c} verified matches")

    # 3b. triangulate everything
    t0 = time.perf_counter()
    comps = build_feature_tracks(images, matches)
    pts = triangulate(images, comps, pc_cameras, rigid, centres, cfg, opts, log, workers)
    timings["triangulation"] += time.perf_counter() - t0
    log(f"reconstruct: {len(comps)} feature tracks, {len(pts)} points triangulated "
        f"(min angle {cfg.min_tri_angle_deg:g} deg)")
    return matches, pts


def _add_points(rec, images, pts) -> None:
    """The keypoints (in COLMAP's pixel convention, +0.5) and triangulated points into
    ``rec``, each point coloured by the mean of its observations' colours (bilinear at the
    keypoints, taken when the features were found: no image is read again)."""
    import pycolmap
    for im in images:
        rec.image(im.image_id).points2D = pycolmap.Point2DList([pycolmap.Point2D(xy) for xy in im.xy + 0.5])
    if not pts:
        return
    flat = np.concatenate([obs for _, obs in pts])
    offs = np.cumsum([0] + [len(im.rgb) for im in images])
    rgb = np.concatenate([im.rgb for im in images])[offs[flat[:, 0]] + flat[:, 1]].astype(float)
    n = np.array([len(obs) for _, obs in pts])
    colours = np.round(np.add.reduceat(rgb, np.r_[0, np.cumsum(n)[:-1]], axis=0) / n[:, None]).astype(np.uint8)
    for (X, obs), colour in zip(pts, colours):
        t = pycolmap.Track()
        for i, f in obs.tolist():
            t.add_element(images[i].image_id, f)
        rec.add_point3D(X, t, colour)


def _filter_points(rec, images, centres, opts, log=print):
    """Drops the points with a large reprojection error, then (``occluder_filter``) the
    occluders' track assignments; returns ({point3D_id: {track: observations}}, mean
    reprojection error of what is left, px)."""
    img_index = {im.image_id: li for li, im in enumerate(images)}
    rec.update_point_3d_errors()
    dropped_err = [pid for pid, p in rec.points3D.items() if p.error > opts["max_error_px"]]
    for pid in dropped_err:
        rec.delete_point3D(pid)
    obs, mem = observations(rec, img_index), memberships(images)
    point_tracks = _point_tracks(obs, mem)
    dropped_occ = 0
    if opts["occluder_filter"]:
        dropped_occ = _filter_occluders(rec, images, obs, mem, centres, point_tracks, opts["occluder_rel_tol"])
        # What the filter leaves is the points some track kept, each with all the tracks
        # that hold it (docs/reconstruction.md, step 5): keeping only the kept assignments
        # moved yard_rows' models 0.096 -> 0.083 m but 0.333 -> 0.443 deg, so not done.
        point_tracks = _point_tracks(obs, mem, alive=np.isin(obs.pids, list(point_tracks)))
    rec.update_point_3d_errors()
    mre = float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else float("nan")
    log(f"reconstruct: {rec.num_points3D()} points after BA ({len(dropped_err)} dropped for error > "
        f"{opts['max_error_px']:g} px, {dropped_occ} track assignments dropped as occluders), "
        f"mean reprojection error {mre:.3f} px")
    return point_tracks, mre


def _track_links(point_tracks):
    """Which tracks share points: (links, most shared first, as written to
    ``track_links.json``; {track: points})."""
    shared = defaultdict(int)
    per_track = defaultdict(int)
    for pid, tr in point_tracks.items():
        ks = sorted(tr)
        for k in ks:
            per_track[k] += 1
        for a in range(len(ks)):
            for b in range(a + 1, len(ks)):
                shared[(ks[a], ks[b])] += 1
    links = [{"a": _track_name(a), "b": _track_name(b), "shared_points": n,
              "cross_camera": a[0] != b[0]} for (a, b), n in sorted(shared.items(), key=lambda kv: -kv[1])]
    return links, per_track


def _write_sparse(path, rec, links, point_tracks, summary) -> None:
    """``sparse/``: the COLMAP model, ``track_links.json``, ``point_tracks.json`` and
    ``summary.json``, atomically."""
    with atomic_dir(path) as tmp:
        rec.write(str(tmp))
        write_json(tmp / "track_links.json", {"links": links, "points_per_track": summary["points_per_track"]})
        write_json(tmp / "point_tracks.json", {str(pid): sorted([_track_name(k), n] for k, n in tr.items())
                                               for pid, tr in sorted(point_tracks.items())}, indent=None)
        write_json(tmp / "summary.json", summary)


def _write_clouds(path, rec, point_tracks) -> int:
    """``clouds/``: one PLY per track, ``all.ply`` and ``index.json``, atomically; returns
    the number of track clouds."""
    with atomic_dir(path) as tmp:
        index = {}
        by_track = defaultdict(list)
        for pid, tr in point_tracks.items():
            for k in tr:
                by_track[k].append(pid)

        def arrays(pids):
            pids = sorted(pids)
            P = [rec.point3D(p) for p in pids]
            xyz = np.array([p.xyz for p in P]).reshape(-1, 3)
            rgb = np.array([p.color for p in P], dtype=np.uint8).reshape(-1, 3)
            err = np.array([p.error for p in P], dtype=float)
            ntr = np.array([len(point_tracks[p]) for p in pids], dtype=int)
            return xyz, rgb, np.array(pids, dtype=int), err, ntr

        for k, pids in sorted(by_track.items()):
            name = f"{k[0]}_{k[1]}.ply"
            write_cloud_ply(tmp / name, *arrays(pids))
            index[_track_name(k)] = {"file": name, "camera": k[0], "track_id": k[1], "points": len(pids)}
        write_cloud_ply(tmp / "all.ply", *arrays(list(point_tracks)))
        write_json(tmp / "index.json", {"tracks": index, "all": "all.ply"})
    return len(by_track)
