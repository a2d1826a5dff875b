"""After bundle adjustment: which tracks each point belongs to, and the occluder test that
drops a point from a track when it lies in front of the track's dominant face.

Both read the points' observations as flat arrays (``observations``) joined with every
image's track memberships (``memberships``): a point's tracks are those whose enlarged box
holds one of its observations' features."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Memberships:
    """Every (image, feature, track) of the track boxes: ``code`` = image list index *
    ``stride`` (one more than the largest feature index in a box) + feature, sorted (a
    feature in several boxes: in its image's ``members`` order), ``track`` the index into
    ``tracks`` of each."""
    code: np.ndarray
    track: np.ndarray
    tracks: list
    stride: int


def memberships(images) -> Memberships:
    tracks, index = [], {}
    li, f, k, rank = [], [], [], []
    for i, im in enumerate(images):
        for r, (key, idx) in enumerate(im.members.items()):
            if key not in index:
                index[key] = len(tracks)
                tracks.append(key)
            idx = np.asarray(idx, np.int64)
            li.append(np.full(len(idx), i, np.int64))
            f.append(idx)
            k.append(np.full(len(idx), index[key], np.int64))
            rank.append(np.full(len(idx), r, np.int64))
    if not li:
        return Memberships(np.empty(0, np.int64), np.empty(0, np.int64), tracks, 1)
    li, f, k, rank = (np.concatenate(a) for a in (li, f, k, rank))
    stride = int(f.max(initial=-1)) + 1
    code = li * stride + f
    order = np.lexsort((rank, code))
    return Memberships(code[order], k[order], tracks, stride)


@dataclass
class Observations:
    """The points of a reconstruction in its iteration order (``pids``, ``xyz``) and their
    observations one after another: ``point`` (index into ``pids``), ``image`` (list
    index), ``feature``."""
    pids: np.ndarray
    xyz: np.ndarray
    point: np.ndarray
    image: np.ndarray
    feature: np.ndarray


def observations(rec, img_index) -> Observations:
    pids, xyz, n, image_ids, feats = [], [], [], [], []
    for pid, p in rec.points3D.items():
        els = p.track.elements
        pids.append(pid)
        xyz.append(p.xyz)
        n.append(len(els))
        for el in els:
            image_ids.append(el.image_id)
            feats.append(el.point2D_idx)
    lookup = np.full(max(img_index, default=0) + 1, -1, np.int64)
    lookup[list(img_index)] = list(img_index.values())
    return Observations(np.array(pids, np.int64), np.array(xyz, float).reshape(-1, 3),
                        np.repeat(np.arange(len(pids)), n), lookup[np.array(image_ids, np.int64)],
                        np.array(feats, np.int64))


def holders(image: np.ndarray, feature: np.ndarray, mem: Memberships):
    """Each (observation, track whose box holds its feature) of the observations
    ``image`` (list index), ``feature``, in observation order: (observation index, track
    index) arrays."""
    feature = np.asarray(feature, np.int64)
    code = np.asarray(image, np.int64) * mem.stride + feature
    lo = np.searchsorted(mem.code, code, "left")
    cnt = np.where(feature < mem.stride, np.searchsorted(mem.code, code, "right") - lo, 0)  # beyond every box
    o = np.repeat(np.arange(len(code)), cnt)
    t = lo[o] + np.arange(len(o)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    return o, mem.track[t]


def _point_tracks(obs: Observations, mem: Memberships, alive=None) -> dict:
    """point3D_id -> {track: number of observations inside that track's box}, for every
    point (``alive``: a mask over ``obs.pids`` of those still in the reconstruction)."""
    o, k = holders(obs.image, obs.feature, mem)
    p = obs.point[o]
    nk = max(len(mem.tracks), 1)
    pair, n = np.unique(p * nk + k, return_counts=True)
    out = {}
    keep = np.ones(len(obs.pids), bool) if alive is None else alive
    for i in np.flatnonzero(keep).tolist():
        out[int(obs.pids[i])] = {}
    pids, tracks = obs.pids.tolist(), mem.tracks
    for code, c in zip(pair.tolist(), n.tolist()):
        i = code // nk
        if keep[i]:
            out[pids[i]][tracks[code % nk]] = c
    return out


def _filter_occluders(rec, images, obs: Observations, mem: Memberships, centres, point_tracks, rel_tol=0.05):
    """Drops a point's assignment to a track when, in most of the track's images that test
    it, it lies in front of the plane of the track's dominant face (``_occluder_votes``);
    deletes points left with no track; returns the assignments dropped."""
    o, k = holders(obs.image, obs.feature, mem)
    p, li = obs.point[o], obs.image[o]
    order = np.lexsort((np.arange(len(o)), li, k))  # by track, then image, then point
    k, li, p = k[order], li[order], p[order]
    cuts = np.flatnonzero((np.diff(k) != 0) | (np.diff(li) != 0)) + 1
    starts = np.r_[0, cuts] if len(o) else np.empty(0, np.int64)
    stops = np.r_[cuts, len(o)] if len(o) else np.empty(0, np.int64)
    by_track: dict = {}
    for s, e in zip(starts.tolist(), stops.tolist()):
        by_track.setdefault(int(k[s]), {})[int(li[s])] = (obs.pids[p[s:e]], obs.xyz[p[s:e]])
    dropped = 0
    for kid, pt_rows in by_track.items():
        key = mem.tracks[kid]
        # a whole-image "track" (Strecha photographs) has no container filling its box
        cover = [np.prod(images[i].boxes[key][2:] - images[i].boxes[key][:2]) / images[i].area for i in pt_rows]
        if np.median(cover) > 0.9:
            continue
        votes, seen = _occluder_votes(pt_rows, centres, rel_tol=rel_tol)
        for pid, n in votes.items():
            if n * 2 > seen[pid] and key in point_tracks[pid]:
                del point_tracks[pid][key]
                dropped += 1
    for pid in [pid for pid, tr in point_tracks.items() if not tr]:
        rec.delete_point3D(pid)
        del point_tracks[pid]
    return dropped


def _occluder_votes(pt_rows, centres, rel_tol=0.05, iters=200, min_points=8):
    """Per track and image: the dominant plane of the track's points (RANSAC in inverse
    range, ``1 / r = w . ray``, residual ``|r (w . ray) - 1| < rel_tol``) is the container's
    largest visible face, since a container fills its box.  A container is convex, so all
    of its visible surface lies on or behind the plane of any of its visible faces; a
    point nearer than that plane by more than ``rel_tol`` of its range is in front of the
    container (a car, a pallet, the ground before it): an occluder vote.  ``pt_rows`` is
    {image: (points (n,), their xyz (n, 3))}, ``centres`` the images' camera centres.
    Returns ({point: votes} where any, {point: images tested}) for this track."""
    tested, hit = [], []
    rng = np.random.default_rng(0)  # deterministic: the same model gives the same clouds
    for li, (pids, xyz) in sorted(pt_rows.items()):
        if len(pids) < min_points:
            continue
        V = np.asarray(xyz, float) - centres[li]
        r = np.linalg.norm(V, axis=1)
        d = V / r[:, None]
        s = _distinct_triples(rng, len(pids), iters)
        A, b = d[s], 1.0 / r[s]
        ok = np.abs(np.linalg.det(A)) > 1e-9
        if not ok.any():
            continue
        W = np.linalg.solve(A[ok], b[ok][..., None])[..., 0]           # (k, 3) plane hypotheses
        inl = np.abs(r[None] * (W @ d.T) - 1.0) < rel_tol               # (k, N)
        best = inl[np.argmax(inl.sum(axis=1))]
        w, *_ = np.linalg.lstsq(d[best], 1.0 / r[best], rcond=None)      # refit on its inliers
        pred = d @ w                                                       # 1 / plane range per ray
        front = (pred > 0) & (r * pred < 1.0 - rel_tol)
        tested.append(np.asarray(pids))
        hit.append(np.asarray(pids)[front])
    if not tested:
        return {}, {}
    u, n = np.unique(np.concatenate(tested), return_counts=True)
    seen = dict(zip(u.tolist(), n.tolist()))
    u, n = np.unique(np.concatenate(hit), return_counts=True)
    return dict(zip(u.tolist(), n.tolist())), seen


def _distinct_triples(rng, n: int, k: int) -> np.ndarray:
    """``k`` draws of three distinct indices below ``n`` (each triple uniform over the
    ordered triples), drawn at once: the second index from the ``n - 1`` others, the third
    from the ``n - 2`` left (``n >= 3``)."""
    a = rng.integers(0, n, k)
    b = rng.integers(0, n - 1, k)
    b += b >= a
    c = rng.integers(0, n - 2, k)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    c += c >= lo
    c += c >= hi
    return np.stack([a, b, c], axis=1)
