"""After bundle adjustment: which tracks each point belongs to, and the occluder test that
drops a point from a track when it lies in front of the track's dominant face."""
from __future__ import annotations

from collections import defaultdict

import numpy as np

from .features import owners


def _point_tracks(rec, images, img_index):
    """point3D_id -> {track: number of observations inside that track's box}."""
    out = {}
    for pid, p in rec.points3D.items():
        tr = defaultdict(int)
        for el in p.track.elements:
            for key in owners(images[img_index[el.image_id]]).get(el.point2D_idx, ()):
                tr[key] += 1
        out[pid] = dict(tr)
    return out


def _filter_occluders(rec, images, img_index, centres, point_tracks, rel_tol=0.05):
    """Drops a point's assignment to a track when, in most of the track's images that test
    it, it lies in front of the plane of the track's dominant face (``_occluder_votes``);
    deletes points left with no track."""
    by_track = defaultdict(lambda: defaultdict(list))
    for pid, tr in point_tracks.items():
        p = rec.point3D(pid)
        for el in p.track.elements:
            li = img_index[el.image_id]
            holders = owners(images[li]).get(el.point2D_idx, ())
            for key in tr:
                if key in holders:
                    by_track[key][li].append((pid, p.xyz))
    dropped = 0
    for key, pt_rows in by_track.items():
        # a whole-image "track" (Strecha photographs) has no container filling its box
        cover = [np.prod(images[li].boxes[key][2:] - images[li].boxes[key][:2]) / images[li].area
                 for li in pt_rows]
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
    {image: [(point, xyz), ...]}, ``centres`` the images' camera centres.  Returns ({point: votes}, {point: images
    tested}) for this track."""
    votes, seen = defaultdict(int), defaultdict(int)
    rng = np.random.default_rng(0)  # deterministic: the same model gives the same clouds
    for li, rows in sorted(pt_rows.items()):
        if len(rows) < min_points:
            continue
        pids = [r[0] for r in rows]
        V = np.array([r[1] for r in rows]) - centres[li]
        r = np.linalg.norm(V, axis=1)
        d = V / r[:, None]
        s = _distinct_triples(rng, len(rows), iters)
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
        for k, p in enumerate(pids):
            seen[p] += 1
            if front[k]:
                votes[p] += 1
    return votes, seen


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
