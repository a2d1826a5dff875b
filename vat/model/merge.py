"""Which track models are one container: grouping fitted tracks by footprint overlap
(never across identities, nor across tracks one camera saw side by side), absorbing
partial views into the container they lie on, dropping models that are no container, and
refitting models left standing inside one another clear of each other."""
from __future__ import annotations

import numpy as np

from ..geometry import convex_overlap_area, footprint
from ..unionfind import UnionFind
from .clouds import FIRM_READS, TrackCloud
from .cuboid import AVOID_WEIGHT, FLAT_SHARE, GROUP_REACH_M, OVERLAP_REACH_M, REFIT_REACH_M, Cuboid, fit_cuboid, interpenetration

MAX_REFIT_RISE = 1.0  # a refit that worsens its own fit by more than the cost's whole scale found no other place
# A container's walls rise to its roof, 2.59 m, and a camera on the ground sees their top
# edge; points that stay below 60 % of that (1.55 m) belong to something lower than any
# container: a car (about 1.5 m), a stack of pallets.
MIN_HEIGHT_SHARE = 0.6
# a track's point lies on a model when it stands within this of its footprint (the support
# rule of ``group_tracks``)
SUPPORT_MARGIN_M = 0.3


def _footprint_iou(a: Cuboid, b: Cuboid, of_smaller: bool = False) -> float:
    """IoU of two footprints; with ``of_smaller`` the intersection over the smaller
    footprint instead."""
    inter = convex_overlap_area(a.footprint(), b.footprint())
    area_a, area_b = a.size[0] * a.size[1], b.size[0] * b.size[1]
    den = min(area_a, area_b) if of_smaller else area_a + area_b - inter
    return inter / den if den > 0 else 0.0


def _identity_conflict(ta, tb) -> bool:
    return any(x is not None and y is not None and x != y for x, y in zip(ta, tb))


def seen_apart(tracks: list[TrackCloud], min_frames: int = 2, max_share: float = 0.1) -> set[tuple[int, int]]:
    """Pairs of tracks (i < j) that show two objects: the same camera saw both at once, in
    at least ``min_frames`` frames, side by side (in the median frame less than
    ``max_share`` of the smaller box overlaps the other).  The detector and tracker kept
    them apart, so no chain of overlapping 3D fits may join them: in a row standing end to
    end, a box that spans two neighbours overlaps the fits of both.  A box inside another
    (a part and the whole) is not apart.  Measured with the shipped detector: neighbours
    standing end to end 0.3 m apart (``yard_rows`` row B) overlap by 0 to 2 % of the smaller
    box; two tracks on parts of one container (``thesis_sunny``) by 12 to 35 %."""
    by_cam: dict[str, list[int]] = {}
    for i, t in enumerate(tracks):
        by_cam.setdefault(t.name.split(":")[0], []).append(i)
    boxes = [{f: o.box for f, o in zip(t.frames, t.observations)} for t in tracks]
    out = set()
    for idx in by_cam.values():
        for a, i in enumerate(idx):
            for j in idx[a + 1:]:
                common = boxes[i].keys() & boxes[j].keys()
                if len(common) < min_frames:
                    continue
                shares = [_overlap_of_smaller(boxes[i][f], boxes[j][f]) for f in common]
                if float(np.median(shares)) < max_share:
                    out.add((min(i, j), max(i, j)))
    return out


def _overlap_of_smaller(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    small = min((a[2] - a[0]) * (a[3] - a[1]), (b[2] - b[0]) * (b[3] - b[1]))
    return ix * iy / max(small, 1e-9)


def _groups_apart(apart: set, ga, gb) -> bool:
    return any((min(i, j), max(i, j)) in apart for i in ga for j in gb)


def _best_support(cloud: np.ndarray, fits: list, candidates: list) -> tuple[float, int]:
    """(share, j): the share of ``cloud``'s points on ``fits[j]``'s footprint (grown by
    ``SUPPORT_MARGIN_M``), for the candidate ``j`` holding the most (the last on a tie)."""
    return max((float(fits[j].contains_xy(cloud[:, :2], margin=SUPPORT_MARGIN_M).mean()), j) for j in candidates)


def group_tracks(tracks: list[TrackCloud], fits: list[Cuboid | None], clouds: list[np.ndarray] | None = None,
                 overlap: float = 0.30, support: float = 0.5, apart: set | None = None) -> list[list[int]]:
    """Which tracks show the same container (union-find).

    Two fitted tracks are one container when their footprints overlap (IoU > ``overlap``):
    neighbours in a tight row do not overlap at all.  Shared 3D points alone are not
    enough, because a keypoint inside two overlapping track boxes belongs to both tracks
    whichever container it lies on.  A track too small to fit joins the container whose
    footprint holds at least ``support`` of its points, and so does a track whose fit is
    open in its orientation (``Cuboid.orientation_open``) where a fit sure of its axes
    holds them; tracks left alone and unfitted that carry one firm identity (tag ID, ISO
    code) are one container.  Tracks with different identities are never joined, nor two
    groups holding tracks ``seen_apart``."""
    n = len(tracks)
    sets = UnionFind(n)
    ident = [[t.firm_tag, t.strong_code] for t in tracks]  # per set (at its root): its tag and code
    members = {i: [i] for i in range(n)}  # root -> the set's tracks
    apart = apart or set()

    def union(a, b):
        ra, rb = sets.find(a), sets.find(b)
        if ra == rb or _identity_conflict(ident[ra], ident[rb]) or _groups_apart(apart, members[ra], members[rb]):
            return
        # no conflict: where both sets carry an identity it is the same one
        joined = [x if x is not None else y for x, y in zip(ident[ra], ident[rb])]
        both = members.pop(ra) + members.pop(rb)
        root = sets.union(ra, rb)
        ident[root], members[root] = joined, both

    fitted = [i for i in range(n) if fits[i] is not None]
    # A track fit that, turned by a right angle, explains its evidence as well
    # (``Cuboid.orientation_open``: its few points on one corner of a container) says
    # little of where that container's footprint lies; where its points lie on the
    # footprint of a fit that is sure of its axes, it joins that one as a track too sparse
    # to fit would, instead of by its own footprint.
    led = {}  # such a track -> the sure fit it joins
    sure = [j for j in fitted if not fits[j].orientation_open]
    for i in fitted:
        if clouds is not None and sure and fits[i].orientation_open and len(clouds[i]):
            best, j = _best_support(clouds[i], fits, sure)
            if best >= support:
                led[i] = j
    fitted = [i for i in fitted if i not in led]
    pairs = []
    for a, i in enumerate(fitted):
        for j in fitted[a + 1:]:
            if np.linalg.norm(fits[i].centre[:2] - fits[j].centre[:2]) > GROUP_REACH_M:
                continue
            iou = _footprint_iou(fits[i], fits[j])
            if iou > overlap:
                pairs.append((iou, i, j))
    for _, i, j in sorted(pairs, reverse=True):
        union(i, j)
    for i, j in sorted(led.items()):
        union(j, i)
    if clouds is not None:
        for i in range(n):
            if fits[i] is not None or not len(clouds[i]):
                continue
            if fitted:
                best, j = _best_support(clouds[i], fits, fitted)
                if best >= support:
                    union(j, i)
    # Tracks that neither a fit nor a fitted footprint joined to one, each too sparse to
    # fit, are one container where they carry one firm identity: a door end far from the
    # lane whose tag three cameras read, a dozen points each.  (A track with a fit is
    # joined by geometry only: its points stand where its boxes took them in, a
    # neighbour's face included, which ``_absorb_supported`` keeps out of a refit.)
    with_fit = {sets.find(i) for i in fitted}
    by_identity: dict = {}
    for i, t in enumerate(tracks):
        if sets.find(i) not in with_fit:
            for kind, value in (("tag", t.firm_tag), ("code", t.strong_code)):
                if value is not None:
                    by_identity.setdefault((kind, str(value)), []).append(i)
    for _, idx in sorted(by_identity.items()):
        for j in idx[1:]:
            union(idx[0], j)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(sets.find(i), []).append(i)
    return list(groups.values())


def _drop_non_containers(fitted, tracks, ground_z, clouds=None):
    """Models that are no container, or add nothing: one whose points stay below
    ``MIN_HEIGHT_SHARE`` of its height (lower than any container), and one left unplaced
    (its cost flat over more than half a container's width) that may stand on a placed
    model (``_may_be_part_of``) and whose identity, if any, a placed model already
    carries: nothing fixes where it stands, and nothing new says which container it is.

    ``clouds``: each track's cleaned points (all its DBSCAN clusters).  A model's height is
    then that of its tracks' points on its footprint, not only of the clusters it was
    fitted to: a plain wall's featureless band splits one face into clusters, and the
    largest may be its lower half."""
    def top(g, fit, pts):
        if clouds is not None:  # the fitted points are the groups' largest clusters, among these
            near = np.concatenate([clouds[i] for i in g])
            pts = near[fit.contains_xy(near[:, :2], margin=SUPPORT_MARGIN_M)]
        return np.percentile(pts[:, 2] - ground_z, 98)
    fitted = [f for f in fitted if top(*f) >= MIN_HEIGHT_SHARE * f[1].size[2]]

    def identity(g):
        return {(k, v) for k, v in zip(("tag", "code"), _group_identity(tracks, g)) if v is not None}
    fitted = [_placed_class(f, tracks, ground_z) for f in fitted]
    placed = [fit.reported_uncertainty_m <= fit.size[1] / 2 for _, fit, _ in fitted]
    known = set().union(*(identity(g) for (g, _, _), p in zip(fitted, placed) if p))
    near = [not p and _may_be_part_of(fit, [f[1] for f, q in zip(fitted, placed) if q])
            for (_, fit, _), p in zip(fitted, placed)]
    return [f for f, p, n in zip(fitted, placed, near) if p or not n or identity(f[0]) - known]


def _may_be_part_of(fit: Cuboid, placed: list) -> bool:
    """Whether an unplaced fit, anywhere its uncertainty lets it stand (its box grown by
    that much all round), reaches a placed model: it may then show a part of that
    container, or clutter beside it.  One that reaches none is a container of its own
    whose position along its face nothing fixes (a long side seen from afar, its ends
    out of view)."""
    unc = fit.reported_uncertainty_m
    grown = footprint(fit.centre[:2], fit.size[0] + 2 * unc, fit.size[1] + 2 * unc, fit.yaw)
    return any(convex_overlap_area(grown, p.footprint()) > 0 for p in placed
               if np.linalg.norm(p.centre[:2] - fit.centre[:2]) < OVERLAP_REACH_M + 2 * unc)


def _placed_class(f, tracks, ground_z):
    """``f`` (group, fit, points), its fit replaced by another size class's where the fit
    is unplaced (its cost flat along more than half a container's width: one face of a
    longer box slides along it) and a class that explains the evidence as well (its cost
    within ``FLAT_SHARE`` of the best, see ``vat.model.size``) is placed: one face seen of
    a container whose length nothing decided fixes where the shorter box stands."""
    g, fit, pts = f
    if fit.reported_uncertainty_m <= fit.size[1] / 2:
        return f
    res = fit_cuboid(pts, [o for i in g for o in tracks[i].observations], ground_z, per_class=True,
                     size_class=_size_hint([tracks[i] for i in g]))
    if res is None or not res.alternatives:
        return f
    best = min(res.class_costs.values())
    placed = [(res.class_costs[k], a) for k, a in res.alternatives.items()
              if res.class_costs[k] <= best * (1 + FLAT_SHARE) + 1e-9 and a.reported_uncertainty_m <= a.size[1] / 2]
    return (g, min(placed, key=lambda t: t[0])[1], pts) if placed else f


def _size_hint(tracks) -> str | None:
    """The size class of the tracks' size-type codes: the class read in ``FIRM_READS``
    frames or more over all the tracks, and in more than half of the frames that read any
    (None otherwise).  A container's cameras read its code in frames of their own, so two
    cameras that read the same size type once each are two readings, as one camera's two
    are; one reading alone can come from a box that spans a neighbour, and one track whose
    boxes spanned a neighbour for a while must not unfix the class the others agree on."""
    from collections import Counter
    from ..codes import size_class_of  # lazily: vat.codes loads OpenCV
    votes = Counter()
    for t in tracks:
        for st, n in (t.size_type_votes or {}).items():
            cls = size_class_of(st)
            if cls is not None:
                votes[cls] += int(n)
    if not votes:
        return None
    cls, n = votes.most_common(1)[0]
    return cls if n >= FIRM_READS and 2 * n > sum(votes.values()) else None


def _group_identity(tracks, g) -> list:
    """[tag ID, firm ISO code] of a group of tracks (the first found of each, or None)."""
    tag = next((tracks[i].firm_tag for i in g if tracks[i].firm_tag is not None), None)
    code = next((tracks[i].strong_code for i in g if tracks[i].strong_code is not None), None)
    return [tag, code]


def _absorb_supported(fitted, tracks, fit_group, apart=frozenset(), margin=0.10, support=0.5, interpenetrate=0.3,
                      dropped=None):
    """A smaller model most of whose points lie on a bigger model (inside its footprint
    grown by ``margin``, less than a tight row's gap) is part of that container: a small
    track's partial view fitted on its own lands beside the container it shows.  Of its
    points, only those on the bigger container join it: the rest lie on a neighbour the
    small model's tracks saw too (a door end's enlarged track box takes in the next door
    end of a tight row, across the gap), and refitted with them a door end turned into a
    long side lying across both.  A smaller model whose footprint overlaps the bigger
    one's by more than ``interpenetrate`` of its own area is part of it too (two
    containers on the ground cannot stand in one place; tight rows do not overlap at all),
    with all its points.  ``fit_group(group, points=None)``: the group's fit and points
    (from ``points`` where given).  Not across different identities, nor between tracks
    ``seen_apart``.

    A smaller model most of whose points lie on a bigger one whose tracks it was seen apart
    from shows another container, but was fitted to that bigger one's points: its boxes
    took in the neighbour behind or beside the container they show (in a row side by side,
    a door end's box drifting over the next door end).  A point inside a container's
    footprint is no evidence of another container standing beside it, so the smaller
    model is refitted from its points off the bigger one, and where no fit is left (too few
    points, or no cuboid explains them) and it carries no identity of its own, it makes no
    model.  ``dropped`` (a list), where
    given, gets the groups dropped so."""
    changed = True
    while changed:
        changed = False
        fitted.sort(key=lambda f: f[1].n_points, reverse=True)
        for a in range(len(fitted) - 1, 0, -1):
            g_small, fit_small, pts = fitted[a]
            ident_small = _group_identity(tracks, g_small)
            for b in range(a):
                g_big, fit_big, pts_big = fitted[b]
                on_big = fit_big.contains_xy(pts[:, :2], margin)
                supported = on_big.mean() >= support
                if not supported and _footprint_iou(fit_big, fit_small, of_smaller=True) <= interpenetrate:
                    continue
                if _identity_conflict(ident_small, _group_identity(tracks, g_big)):
                    continue
                if _groups_apart(apart, g_small, g_big):
                    if not supported or any(v is not None for v in ident_small):
                        continue
                    fit, p = fit_group(g_small, points=pts[~on_big])
                    if fit is None:
                        if dropped is not None:
                            dropped.append(g_small)
                        del fitted[a]
                    else:
                        fitted[a] = (g_small, fit, p)
                    changed = True
                    break
                g = g_big + g_small
                fit, p = fit_group(g, points=np.concatenate([pts_big, pts[on_big]]) if supported else None)
                if fit is None:
                    continue
                fitted[b] = (g, fit, p)
                del fitted[a]
                changed = True
                break
            if changed:
                break
    return fitted


def _separate(fitted, fit_group):
    """Models left standing inside one another (their tracks may not be merged: different
    identities, or seen apart) are refitted with the others' footprints to avoid.  Each
    round refits every such model and moves the one whose fit cost rises least (among the
    refits that lower fit cost plus overlap penalty): of two overlapping models, the one
    whose evidence pins it less gives way.  This is what turns a door end fitted as a long
    side, lying across its neighbours in a tight row, back to stand between them.  A
    model's refit is kept from round to round unless a model moved within REFIT_REACH_M
    of it (cuboid.py says why that reach suffices)."""
    cache: dict[int, tuple | None] = {}  # model index -> (rise, refit) or None (no move)

    def candidate(k):
        g, fit, _ = fitted[k]
        others = [f[1].footprint() for m, f in enumerate(fitted) if m != k]
        now = interpenetration(fit.footprint(), others)
        if now <= 0:
            return None
        new, pts = fit_group(g, avoid=others)
        if new is None:
            return None
        after = interpenetration(new.footprint(), others)
        rise = new.cost - fit.cost
        if new.cost + AVOID_WEIGHT * after >= fit.cost + AVOID_WEIGHT * now - 1e-6 or rise > MAX_REFIT_RISE:
            return None
        return rise, (g, new, pts)

    for _ in range(2 * len(fitted)):
        for k in range(len(fitted)):
            if k not in cache:
                cache[k] = candidate(k)
        moves = [(c[0], k) for k, c in cache.items() if c is not None]
        if not moves:
            break
        _, k = min(moves)
        old = fitted[k][1].centre[:2]
        fitted[k] = cache[k][1]
        moved = (old, fitted[k][1].centre[:2])
        for m in list(cache):
            if m == k or min(np.linalg.norm(fitted[m][1].centre[:2] - c) for c in moved) < REFIT_REACH_M:
                del cache[m]
    return fitted
