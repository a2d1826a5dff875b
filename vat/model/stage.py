"""The model stage: ``clouds/`` (+ tracks, survey, identities) -> ``models.json``."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..config import ModelConfig
from ..errors import VatError
from ..geometry import invert_T
from ..io import read_cloud_ply, write_json
from ..workspace import Workspace, read_cloud_index, read_identities, read_tracks
from .clouds import Observation, TrackCloud
from .cuboid import fit_cuboid
from .merge import _absorb_supported, _drop_non_containers, _separate, _size_hint, group_tracks, seen_apart
from .points import _own_points, claim_shared_points
from .size import align_headings, seen_end, settle_sizes, size_fields
from .sphere import merge_spheres

SPOT_BODY_HEIGHT = 0.52  # m: Spot's body frame above the ground while walking


def _ground_z(survey) -> float:
    z = np.median([f.T_vision_body[2, 3] for f in survey.frames])
    return float(z - SPOT_BODY_HEIGHT)


def load_track_clouds(workspace, survey, tracks_dir=None) -> list[TrackCloud]:
    """Track clouds from ``clouds/`` with their observations from the tracks and survey."""
    ws = Workspace(workspace)
    index = read_cloud_index(ws)
    rows = read_tracks(Path(tracks_dir) if tracks_dir else ws.tracks, survey.cameras, require_any=False)
    frames = {f.index: f for f in survey.frames}
    out = []
    for name, meta in sorted(index.items()):
        cl = read_cloud_ply(ws.clouds / meta["file"])
        cam, tid = meta["camera"], int(meta["track_id"])
        obs, fr = [], []
        r = rows.get(cam)
        if r is not None:
            for row in r[r[:, 1] == tid]:
                f = frames.get(int(row[0]) - 1)
                if f is None or cam not in f.images:
                    continue
                cfw = survey.cam_from_world(f, cam)
                obs.append(Observation(survey.cameras[cam].camera, cfw,
                                       np.array([row[2], row[3], row[2] + row[4], row[3] + row[5]]),
                                       invert_T(cfw)[:3, 3]))
                fr.append(f.index)
        out.append(TrackCloud(name, cl["xyz"], cl["point3D_id"], obs, frames=fr))
    return out


def attach_identities(workspace, tracks: list[TrackCloud]) -> None:
    """Per-track tag IDs and ISO codes from the identify stage's ``tags.json``/``codes.json``."""
    ws = Workspace(workspace)
    by_name = {t.name: t for t in tracks}
    for path, key, attr in ((ws.tags, "tag_id", "tag_id"), (ws.codes, "code", "iso_code")):
        for tr in read_identities(path):
            t = by_name.get(tr.get("track"))
            if t is None:
                continue
            if tr.get(key) is not None:
                setattr(t, attr, tr[key])
            if attr == "tag_id":
                t.tag_votes = {int(k): int(v) for k, v in (tr.get("votes") or {}).items()}
            if attr == "iso_code":
                t.code_votes = dict(tr.get("votes") or ({tr[key]: 1} if tr.get(key) else {}))
                t.size_type = tr.get("size_type")
                t.size_type_votes = dict(tr.get("size_type_votes") or {})


def track_task(t: TrackCloud, keep: np.ndarray, ground_z: float, min_points: int, fit: bool):
    """One task of the model stage: a track's own points (those ``keep`` leaves it, cleaned
    and split into objects: ``_own_points``) and, with ``fit``, the cuboid fitted to its
    object where that has ``min_points`` (else None)."""
    own = _own_points(t if keep.all() else replace(t, xyz=t.xyz[keep], point_ids=t.point_ids[keep]), ground_z,
                      min_points)
    parts = own[1]
    ok = fit and parts and len(parts[0]) >= min_points
    return own, (fit_cuboid(parts[0], t.observations, ground_z, size_class=_size_hint([t]), turned=True) if ok else None)


def group_task(xyz: np.ndarray, observations: list, ground_z: float, size_class: str | None, min_points: int,
               max_residual: float, avoid=None):
    """One group's cuboid from its tracks' objects together (a task of the model stage):
    ``(fit, xyz)``, or ``(None, None)`` where too few points or no container explains them."""
    if len(xyz) < min_points:
        return None, None  # a few stray points that no container explains
    fit = fit_cuboid(xyz, observations, ground_z, size_class=size_class, avoid=avoid)
    if fit is None or fit.residual_m > max_residual:
        return None, None
    return fit, xyz


def build_models(tracks: list[TrackCloud], ground_z: float, cfg: ModelConfig, log=print, workers=None) -> list[dict]:
    """Models (dicts, the inventory's rows before formatting) from the track clouds.  The
    independent pieces (each track's points and fit, each group's fit, each model's size
    decision in a round) are tasks on ``workers`` (:mod:`vat.parallel`; default here, in
    order), combined in the same order whoever ran them."""
    from ..parallel import Workers
    workers = workers or Workers.here(log)
    # the thesis' spheres (``kind: sphere``) take each track's points as they are
    apart = seen_apart(tracks) if cfg.kind == "cuboid" else set()
    keep = claim_shared_points(tracks, apart)
    per_track = workers.map(track_task, [(t, k, ground_z, cfg.cuboid_min_points, cfg.kind == "cuboid")
                                         for t, k in zip(tracks, keep)], "model: track clouds", unit="tracks")
    own = [o for o, _ in per_track]
    cleaned = [xyz for xyz, _, _ in own]
    if cfg.kind == "sphere":
        clouds = []
        for x, parts, _ in own:
            clouds.append(parts[0] if parts else x[:0])
        out = []
        for s, idx in merge_spheres(clouds, cfg):
            out.append(_model_dict([tracks[i] for i in idx], s.centre, None, None, None, s.inliers, radius=s.radius))
        log(f"model: {len(tracks)} track clouds -> {len(out)} sphere models (thesis method)")
        return out
    if cfg.kind != "cuboid":
        raise VatError("model.kind", f"{cfg.kind!r} is not 'cuboid' or 'sphere'")
    # the track's object (DBSCAN's largest) and its fit
    mains = [parts[0] if parts else xyz[:0] for xyz, parts, _ in own]
    fits = [f for _, f in per_track]
    groups = group_tracks(tracks, fits, cleaned, apart=apart)
    # An object found only at a sparse cloud's own spacing (``sparse_eps``) is weak
    # evidence: a far face, or a few stray points that a wider neighbourhood joins.  It is
    # a container only where a second camera saw it too.
    dense = [bool(parts) and not sparse for _, parts, sparse in own]
    n_groups = len(groups)
    groups = [g for g in groups if any(dense[i] for i in g)
              or len({tracks[i].name.split(":")[0] for i in g if own[i][1]}) >= 2]
    fates = {"with only sparse points from one camera": n_groups - len(groups)}  # why groups made no model

    def observations(g):
        return [o for i in g for o in tracks[i].observations]

    def group_args(g, avoid=None, points=None):
        # the tracks' objects together (or ``points`` where given); not split again, since
        # a container's face seen from afar is sparse and DBSCAN would cut it into pieces
        return (np.concatenate([mains[i] for i in g]) if points is None else points, observations(g), ground_z,
                _size_hint([tracks[i] for i in g]), cfg.cuboid_min_points, cfg.cuboid_max_residual, avoid)

    def fit_group(g, avoid=None, points=None):
        return group_task(*group_args(g, avoid, points))
    args = [group_args(g) for g in groups]
    fitted = [(g, *r) for g, r in zip(groups, workers.map(group_task, args, "model: groups", unit="groups"))]
    few, none_fit = f"with under {cfg.cuboid_min_points} points", f"that no cuboid fits within {cfg.cuboid_max_residual:g} m"
    fates[few] = sum(1 for a in args if len(a[0]) < cfg.cuboid_min_points)
    fates[none_fit] = sum(1 for f in fitted if f[1] is None) - fates[few]
    fitted = [f for f in fitted if f[1] is not None]
    n_fitted = len(fitted)
    lent = []  # groups fitted to a neighbour's points only
    fitted = _absorb_supported(fitted, tracks, fit_group, apart, dropped=lent)
    fates["part of a bigger model"] = n_fitted - len(fitted) - len(lent)
    fates["fitted to the points of a neighbour seen apart"] = len(lent)
    n_fitted = len(fitted)
    fitted = _drop_non_containers(fitted, tracks, ground_z, clouds=cleaned)
    fates["no container (lower than one, or unplaced beside a placed one)"] = n_fitted - len(fitted)
    fitted = _separate(fitted, fit_group)
    left = [f"{n} {why}" for why, n in fates.items() if n]
    log(f"model: {n_groups} groups of tracks -> {len(fitted)} models"
        + (f"; no model of their own: {', '.join(left)}" if left else ""))

    # the size class from every class's fit among the other models, the codes as evidence
    decided = settle_sizes(fitted, observations, lambda g: _size_hint([tracks[i] for i in g]), ground_z,
                           workers=workers)
    decided = align_headings(decided, observations, ground_z)
    models = []
    for g, fit, _, dec in decided:
        models.append(_model_dict([tracks[i] for i in g], fit.centre, fit, fit.yaw, fit.size_class, fit.n_points,
                                  size=(dec, seen_end(fit, observations(g)))))
    log(f"model: {len(tracks)} track clouds -> {len(models)} container models ({cfg.kind})")
    return models


def _summed_votes(per_track) -> dict:
    """Frames per value over tracks, from (votes, value) pairs; a track without vote counts
    gives its value one vote."""
    out: dict = {}
    for votes, value in per_track:
        for k, n in (votes or ({value: 1} if value is not None else {})).items():
            out[k] = out.get(k, 0) + n
    return out


def _model_dict(tracks, centre, fit, yaw, size_class, n_points, radius=None, size=None) -> dict:
    tags = _summed_votes((t.tag_votes, t.tag_id) for t in tracks)
    tag = max(tags, key=lambda k: (tags[k], -k)) if tags else None
    votes = _summed_votes((t.code_votes, t.iso_code) for t in tracks)
    code = max(votes, key=lambda c: (votes[c], c)) if votes else None
    code_votes = votes.get(code, 0) if code else 0
    frames = sorted({f for t in tracks for f in t.frames})
    d = {"center": [round(float(v), 4) for v in centre], "tag_id": tag, "iso_code": code, "iso_code_votes": code_votes,
         "size_class": size_class, "heading_deg": None if yaw is None else round(float(np.degrees(yaw)), 3),
         "footprint": None, "n_points": int(n_points), "tracks": sorted(t.name for t in tracks),
         "cameras": sorted({t.name.split(":")[0] for t in tracks}),
         "first_frame": frames[0] if frames else None, "last_frame": frames[-1] if frames else None,
         "uncertainty_m": None, "radius": None if radius is None else round(float(radius), 4)}
    if fit is not None:
        d["footprint"] = fit.footprint().round(4).tolist()
        d["size"] = [float(v) for v in fit.size]
        d["uncertainty_m"] = round(fit.reported_uncertainty_m, 3)
    if size is not None:
        dec, end = size
        d.update(size_fields(dec, end))
    return d


def model_workspace(workspace, cfg: ModelConfig | None = None, log=print, tracks_dir=None, workers=None) -> list[dict]:
    """The model stage: ``clouds/`` (+ tracks, survey, identities) -> ``models.json``.
    ``workers``: where its tasks run (:mod:`vat.parallel`; default here, in order)."""
    from ..survey import load_survey
    cfg = cfg or ModelConfig()
    ws = Path(workspace)
    survey = load_survey(ws, check_images=False)
    tracks = load_track_clouds(ws, survey, tracks_dir)
    attach_identities(ws, tracks)
    models = build_models(tracks, _ground_z(survey), cfg, log=log, workers=workers)
    for i, m in enumerate(models):
        m["id"] = f"V{i + 1:03d}"
    write_json(Workspace(ws).models, {"kind": cfg.kind, "containers": models})
    return models
