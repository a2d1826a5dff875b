"""Step 4, bundle adjustment: structure only, then what ``ReconstructConfig.ba_refine``
frees (intrinsics, rig, frame poses under survey position priors), rejected when it
makes the model worse."""
from __future__ import annotations

import math
from collections import defaultdict

import numpy as np

from ..config import ReconstructConfig
from ..errors import VatError


BA_REFINE = ("points", "focal", "extra", "rig", "positions", "poses")
"""What ``ReconstructConfig.ba_refine`` may name (comma-separated): ``points`` structure
only (the default); ``focal`` / ``extra`` the focal lengths / distortion of every camera;
``rig`` the non-reference cameras' ``sensor_from_rig``; ``positions`` the frames'
positions (rotations kept) and ``poses`` the frames' whole poses, both under position
priors from the survey poses."""


AUTO_REFINE = "focal,extra,rig,poses"
"""What ``ba_refine: auto`` frees on a survey whose poses are not declared exact: the
setting that measured best under Spot-like odometry and calibration error
(docs/reconstruction.md)."""


def resolve_ba_refine(cfg: ReconstructConfig, survey) -> tuple[str, float]:
    """The refinement and the position prior's sigma for this survey: ``auto`` keeps
    everything fixed when rig.yaml declares the poses exact (``pose_sigma_m: 0``) and frees
    ``AUTO_REFINE`` otherwise; a declared ``pose_sigma_m`` > 0 is the prior's sigma.
    Raises VatError on a setting ``parse_ba_refine`` does not know."""
    declared = survey.pose_sigma_m
    refine = cfg.ba_refine
    if refine == "auto":
        refine = "points" if declared == 0 else AUTO_REFINE
    parse_ba_refine(refine)
    return refine, (declared if declared else cfg.ba_prior_sigma_m)


def parse_ba_refine(spec) -> set[str]:
    """``"focal,extra"`` -> {"focal", "extra"}; ``"points"`` or "" -> set() (structure only)."""
    items = spec if isinstance(spec, (list, tuple, set)) else str(spec).replace("+", ",").split(",")
    out = {str(i).strip().lower() for i in items if str(i).strip()}
    bad = out - set(BA_REFINE)
    if bad:
        raise VatError("reconstruct.ba_refine", f"unknown item(s) {', '.join(sorted(bad))} (known: {', '.join(BA_REFINE)})")
    if "positions" in out and "poses" in out:
        out.discard("positions")
    return out - {"points"}


def _ba_snapshot(rec):
    return ({fid: f.rig_from_world.matrix().copy() for fid, f in rec.frames.items() if f.has_pose()},
            {(rid, s): r.sensor_from_rig(s).matrix().copy() for rid, r in rec.rigs.items() for s in r.non_ref_sensors},
            {cid: np.array(c.params, float) for cid, c in rec.cameras.items()},
            {pid: np.array(p.xyz, float) for pid, p in rec.points3D.items()})


def _ba_restore(rec, snap):
    import pycolmap
    frames, sensors, cams, pts = snap
    for fid, M in frames.items():
        rec.frame(fid).rig_from_world = pycolmap.Rigid3d(M)
    for (rid, s), M in sensors.items():
        rec.rig(rid).set_sensor_from_rig(s, pycolmap.Rigid3d(M))
    for cid, prm in cams.items():
        rec.camera(cid).params = prm
    for pid, X in pts.items():
        rec.point3D(pid).xyz = X


def _image_centres(rec) -> dict[int, np.ndarray]:
    return {iid: np.asarray(im.projection_center(), float) for iid, im in rec.images.items() if im.has_pose}


def _rotation_change_deg(rec, frames_before) -> np.ndarray:
    out = []
    for fid, M in frames_before.items():
        R = rec.frame(fid).rig_from_world.matrix()[:, :3]
        c = (np.trace(R @ M[:, :3].T) - 1) / 2
        out.append(math.degrees(math.acos(max(-1.0, min(1.0, c)))))
    return np.array(out)


def _robust_error(errs, max_error):
    """(mean reprojection error of the points within max_error, number of points beyond)."""
    e = np.asarray(errs, float)
    ok = e <= max_error
    return (float(np.mean(e[ok])) if ok.any() else float("nan")), int(np.sum(~ok))


def bundle_adjust(rec, opts, log=print, refine="points", prior_sigma_m=0.05) -> dict:
    """Bundle adjustment with Cauchy loss.  Structure only by default (poses, rig and
    intrinsics constant).  ``refine`` (see :data:`BA_REFINE`) frees, after a first
    structure-only pass: intrinsics per camera (``focal``, ``extra``; cameras with fewer
    than ``ba_min_camera_obs`` observations stay constant), the rig (``rig``), the frames'
    positions or poses (``positions``, ``poses``; frames with fewer than
    ``ba_min_frame_obs`` observations stay constant) under position priors: every image's
    projection centre before BA (the survey's) with ``prior_sigma_m`` per axis.  The pose
    prior BA first aligns the model to the priors (a similarity, RANSAC).  A refinement is
    rejected, and everything restored to the structure-only result, when the mean error of
    the points within ``max_error_px`` grows by more than 20 %, more points than before
    (plus 1 %) exceed it (intrinsics that diverged), it turned a frame by more than
    ``ba_max_rotation_change_deg`` or moved a camera centre by more than
    ``ba_max_position_change_m`` (e.g. the roll flip about a straight route)."""
    import pycolmap
    if rec.num_points3D() == 0:
        return {"skipped": True}
    free = parse_ba_refine(refine)

    def robust():  # (mean error of the points within max_error, points beyond) as rec now stands
        return _robust_error([p.error for p in rec.points3D.values()], opts["max_error_px"])
    rec.update_point_3d_errors()
    before = rec.compute_mean_reprojection_error()
    good_before, _ = robust()

    def options(sel):
        o = pycolmap.BundleAdjustmentOptions()
        o.refine_rig_from_world = bool(sel & {"positions", "poses"})
        o.constant_rig_from_world_rotation = "positions" in sel
        o.refine_sensor_from_rig = "rig" in sel
        o.refine_focal_length = "focal" in sel
        o.refine_extra_params = "extra" in sel
        o.refine_principal_point = False
        o.print_summary = False
        o.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
        o.ceres.loss_function_scale = float(opts["ba_loss_scale_px"])
        o.ceres.solver_options.max_num_iterations = 50 if not sel else 100
        o.ceres.solver_options.function_tolerance = float(opts["ba_function_tolerance"])
        return o

    def config(sel):
        c = pycolmap.BundleAdjustmentConfig()
        n_frame, n_cam = defaultdict(int), defaultdict(int)
        for iid, im in rec.images.items():
            if im.num_points3D > 0:
                c.add_image(iid)
                n_frame[im.frame_id] += im.num_points3D
                n_cam[im.camera_id] += im.num_points3D
        for fid in rec.frames:
            if not sel & {"positions", "poses"} or n_frame[fid] < opts["ba_min_frame_obs"]:
                c.set_constant_rig_from_world_pose(fid)
        if "rig" not in sel:
            for rig in rec.rigs.values():
                for s in rig.non_ref_sensors:
                    c.set_constant_sensor_from_rig_pose(s)
        for cid in rec.cameras:
            if not sel & {"focal", "extra"} or n_cam[cid] < opts["ba_min_camera_obs"]:
                c.set_constant_cam_intrinsics(cid)
        return c, sum(1 for fid in rec.frames if not c.has_constant_rig_from_world_pose(fid))

    # pass 1: structure only (also the start of any refinement)
    priors_xyz = _image_centres(rec)
    c, _ = config(set())
    s = pycolmap.create_default_bundle_adjuster(options(set()), c, rec).solve()
    rec.update_point_3d_errors()
    after = mid = rec.compute_mean_reprojection_error()
    good_mid, bad_mid = robust()
    out = {"refine": sorted(free) or ["points"], "mean_error_before": float(before),
           "mean_error_structure_only": float(mid), "termination": str(getattr(s, "termination_type", ""))}
    if free:
        n_mid = rec.num_points3D()
        snap = _ba_snapshot(rec)
        c, n_free_frames = config(free)
        o = options(free)
        if free & {"positions", "poses"}:
            po = pycolmap.PosePriorBundleAdjustmentOptions()
            po.prior_position_fallback_stddev = float(prior_sigma_m)
            po.alignment_ransac.random_seed = 0
            cov = np.eye(3) * float(prior_sigma_m) ** 2
            priors = [pycolmap.PosePrior(corr_data_id=rec.image(iid).data_id, position=X, position_covariance=cov,
                                         coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN)
                      for iid, X in priors_xyz.items() if c.has_image(iid)]
            ba = pycolmap.create_pose_prior_bundle_adjuster(o, po, c, priors, rec)
        else:
            ba = pycolmap.create_default_bundle_adjuster(o, c, rec)
        s = ba.solve()
        rec.update_point_3d_errors()
        after = rec.compute_mean_reprojection_error()
        rot = _rotation_change_deg(rec, snap[0])
        moved = np.array([np.linalg.norm(np.asarray(rec.image(i).projection_center()) - X) for i, X in priors_xyz.items()])
        out.update(termination=str(getattr(s, "termination_type", "")), free_frames=n_free_frames,
                   max_rotation_change_deg=float(rot.max()) if len(rot) else 0.0,
                   median_position_change_m=float(np.median(moved)), max_position_change_m=float(moved.max()))
        # judged on the points that survive the max_error filter (one diverging point
        # dominates the plain mean) and on how many do not
        good_after, bad_after = robust()
        out.update(robust_error_structure_only=good_mid, robust_error_refined=good_after,
                   points_over_max_error_refined=bad_after)
        ok = bool(np.isfinite(good_after) and good_after <= good_mid * 1.2 + 1e-9
                  and bad_after <= bad_mid + max(5, 0.01 * n_mid))
        ok &= out["max_rotation_change_deg"] <= opts["ba_max_rotation_change_deg"]
        ok &= out["max_position_change_m"] <= opts["ba_max_position_change_m"]
        if free & {"focal", "extra"}:
            out["focal_change_rel"] = {int(cid): float(rec.camera(cid).params[0] / prm[0] - 1)
                                       for cid, prm in snap[2].items()}
        if not ok:
            log(f"reconstruct: bundle adjustment refining {','.join(sorted(free))} rejected (error {good_after:.3f} px "
                f"over {bad_after} points beyond {opts['max_error_px']:g} px, "
                f"rotation change up to {out['max_rotation_change_deg']:.2f} deg, camera centres moved up to "
                f"{out['max_position_change_m']:.3f} m); kept the structure-only result")
            _ba_restore(rec, snap)
            rec.update_point_3d_errors()
            after = rec.compute_mean_reprojection_error()
        out["accepted"] = bool(ok)
    rec.update_point_3d_errors()
    good_end, n_bad = robust()
    what = "structure only" if not free else "points + " + ",".join(sorted(free))
    # the means over the points within max_error: a few diverged points (left for the
    # filter that follows) would otherwise make the plain mean say nothing
    log(f"reconstruct: bundle adjustment ({what}, Cauchy {opts['ba_loss_scale_px']:g} px): mean reprojection "
        f"error of the points within {opts['max_error_px']:g} px {good_before:.3f} -> {good_mid:.3f}"
        + (f" -> {good_end:.3f}" if free else "") + f" px; {n_bad} points beyond it (dropped next), "
        f"mean over all {before:.3f} -> {after:.4g} px")
    out.update(mean_error_after=float(after), points_over_max_error=n_bad)
    return out
