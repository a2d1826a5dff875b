"""Which ISO 668 size class a container is: from the geometry, with the painted size-type
code as evidence.

The geometry says how well each class explains what was seen (``fit_cuboid(per_class=True)``:
each class's best fit cost, points and track boxes, with the other containers as occluders).
A class is two things, decided apart: the length (20 ft, 6.06 m, or 40 ft, 12.19 m) and the
height (standard, 2.59 m, or high cube, 2.90 m).  The geometry decides one of them when the
best class of the other value costs more than ``FLAT_SHARE`` (5 %) above the best (and, for
the height, the points' top agrees: ``decide_size``): within that share, fits explain the evidence as well as each other (the same share
makes a fit's position uncertainty, ``Cuboid.uncertainty_m``).  Where the fit leaves the
height open, the roof edge that the track boxes' tops show decides it (``roof_height``).  A
door end seen head-on between neighbours shows nothing of the length; a face whose top edge
was never seen nothing of the height.

The code (``22G1``: 20 ft standard, ``45G1``: 40 ft high cube, ...) then overrules the
geometry on what the geometry left undecided, and confirms what it decided where it
agrees; where it disagrees with a decided geometry the geometry stands (a code read from a
box that spans a neighbour, a misread) and the decision says so.  Where neither decides the
length, it is unknown: the container is placed by the end face that was seen.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import box_corners, heading_error_deg
from ..iso6346 import SIZE_CLASSES
from .cuboid import AVOID_REACH_M, FLAT_SHARE, Cuboid, Occluder, _fine_weights, axes_across, fit_cuboid, hidden_by, hides_any


def length_of(size_class: str) -> str:
    return "40ft" if size_class.startswith("40") else "20ft"


def is_high_cube(size_class: str) -> bool:
    return size_class.endswith("_hc")


def class_of(length: str, high_cube: bool) -> str:
    return length + ("_hc" if high_cube else "")


@dataclass
class SizeDecision:
    size_class: str  # the class of the box drawn (the best one where something is undecided)
    source: str  # "code", "geometry" or "both"
    length_known: bool
    height_known: bool
    margin: float | None  # the next class's cost above the best, as a share of the best
    length_margin: float | None  # the same for the best class of the other length
    height_margin: float | None  # and of the other height
    code_class: str | None = None  # the class the size-type code gives, if read
    code_conflict: bool = False  # the code disagreed with what the geometry decided
    roof: tuple | None = None  # (height m, standard error m, views) from the track boxes' tops: roof_height


def _margin(costs: dict, best: str, others) -> float | None:
    rest = [costs[k] for k in others if k in costs]
    if not rest:
        return None
    return (min(rest) - costs[best]) / max(costs[best], 1e-9)


def _axis_margins(costs: dict) -> tuple[str, float | None, float | None]:
    """(the best class, the best class of the other length's cost above it, and of the
    other height's, each as a share of the best: ``_margin``) of class costs."""
    best = min(costs, key=costs.get)
    return (best, _margin(costs, best, [k for k in costs if length_of(k) != length_of(best)]),
            _margin(costs, best, [k for k in costs if is_high_cube(k) != is_high_cube(best)]))


# The roof of a standard container is 2.591 m high, a high cube's 2.896 m (ISO 668); the
# height halfway between tells which one the points' top is nearer.
STANDARD_HEIGHT = SIZE_CLASSES["20ft"][2]
HIGH_CUBE_HEIGHT = SIZE_CLASSES["20ft_hc"][2]
ROOF_MIDWAY = (STANDARD_HEIGHT + HIGH_CUBE_HEIGHT) / 2

# The roof's height from the track boxes' top edges (``roof_height``).
ROOF_HEIGHTS = np.arange(2.0, 3.6 + 1e-9, 0.05)  # m above the ground: the heights projected, interpolated between
ROOF_EDGE_STEP_M = 0.25  # samples along the footprint's edges, lifted to each of those heights
ROOF_MIN_VIEWS = 10  # views a median and its standard error are taken over
ROOF_SIGNIFICANCE = 2.0  # standard errors between that median and ROOF_MIDWAY for it to decide the height
IMAGE_EDGE_PX = 2  # a track box this near the image's top or sides may be cut there


def roof_height(fit: Cuboid, observations: list, occluders: list | None = None) -> tuple | None:
    """The height of the roof that the track boxes' top edges show, given the fit's
    footprint: ``(median, its standard error, views)`` in metres above the ground, or None
    from fewer than ``ROOF_MIN_VIEWS`` views.

    The cameras ride below any roof, so the top of a container's image is its nearest roof
    edge, and a track box's top row says how high that edge stands once the footprint is
    known (the points fix it).  Per view: the footprint's edges, lifted to each of
    ``ROOF_HEIGHTS``, are projected; the highest image point among those inside the track
    box's width and hidden by no ``occluders`` (the other models) is where a roof of that
    height would end the box, and the height at which it meets the box's top is the view's
    reading.  A box that touches the image's top or sides (``IMAGE_EDGE_PX``) is skipped: it
    may be cut there.  The median over the views, and its standard error from their
    interquartile range (1.2533 sigma / sqrt(n), sigma = IQR / 1.349 for normal noise),
    since a few views of a box drawn round a neighbour or cut by a car read far off.

    This is the height evidence that a face seen head-on still gives (its top edge is in
    every view), where the fit's cost cannot tell the heights apart: the point term costs
    only points above the roof, and the 2D term averages 1 - IoU, in which the roof's
    0.31 m is a small share beside the boxes' sideways jitter."""
    ring = []
    fp = fit.footprint()
    for i in range(4):
        a, b = fp[i], fp[(i + 1) % 4]
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / ROOF_EDGE_STEP_M)) + 1)
        ring.append(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    ring = np.concatenate(ring)
    G, n = len(ROOF_HEIGHTS), len(ring)
    pts = np.concatenate([np.broadcast_to(ring, (G, n, 2)),
                          np.broadcast_to((fit.ground_z + ROOF_HEIGHTS)[:, None, None], (G, n, 1))], axis=2).reshape(-1, 3)
    readings = []
    for ob in observations:
        x1, y1, x2, _ = ob.box
        cam = ob.camera
        if y1 <= IMAGE_EDGE_PX or x1 <= IMAGE_EDGE_PX or x2 >= cam.width - 1 - IMAGE_EDGE_PX:
            continue
        P = pts @ ob.cam_from_world[:3, :3].T + ob.cam_from_world[:3, 3]
        uv, ok = cam.project(P)
        ok &= (P[:, 2] > 0) & (uv[:, 0] >= x1) & (uv[:, 0] <= x2)
        if occluders and ok.any():
            ok &= ~hidden_by(ob.centre[None], pts, occluders)[0]
        top = np.where(ok, uv[:, 1], np.inf).reshape(G, n).min(axis=1)  # (G,) falls as the roof rises
        seen = np.isfinite(top)
        if seen.sum() < 2 or not top[seen].min() <= y1 <= top[seen].max():
            continue
        order = np.argsort(top[seen], kind="stable")
        readings.append(float(np.interp(y1, top[seen][order], ROOF_HEIGHTS[seen][order])))
    if len(readings) < ROOF_MIN_VIEWS:
        return None
    q1, med, q3 = np.percentile(readings, [25, 50, 75])
    return float(med), float(1.2533 * (q3 - q1) / 1.349 / np.sqrt(len(readings))), len(readings)


def decide_size(class_costs: dict, code_class: str | None = None, flat: float = FLAT_SHARE,
                top: float | None = None, also: tuple = (), roof: tuple | None = None) -> SizeDecision:
    """The size class from each class's fit cost (``class_costs``, lower is better) and the
    class of the size-type code read on the container (``code_class``, or None).

    ``top``: the height of the points' top above the ground (their 98th percentile, as for
    ``MIN_HEIGHT_SHARE``).  The fit's cost can only say little against a taller box: a point
    on a wall lies on it whatever the box's height, and only points above the roof cost, so
    points' noise at the roof edge favours the taller box, and a track box drawn a little
    high as well.  The points' top is evidence the fit lacks, but only one way: points
    above ``ROOF_MIDWAY`` stand where no standard roof reaches, so they leave a fit for
    standard undecided; points ending lower say little, since a wall's top rail is often
    not reconstructed (on the ten randomised yards of ``tools/bench_generalise.py`` the fit
    decided high cube for 9 containers, all of them high cubes, 5 with their points ending
    below ``ROOF_MIDWAY``; docs/modelling.md).  A fit for
    high cube that the points do not bear out (their top below ``ROOF_MIDWAY``) therefore
    stands where no size-type code was read, and gives way to a code that says standard
    (``yard_rows``' A02, a 40 ft standard door end whose fit says high cube by 7 %).

    ``also``: the class costs of the same evidence fitted at other headings the container
    may have (``decide_one``); the geometry decides the length (height) only where it
    decides the same at every one of them, with the smallest of their margins.

    ``roof``: ``roof_height``'s (median, standard error, views).  Where the fit leaves the
    height undecided, the roof edge decides it when its median stands at least
    ``ROOF_SIGNIFICANCE`` standard errors from ``ROOF_MIDWAY`` (high cube above, standard
    below)."""
    costs = {k: float(v) for k, v in class_costs.items() if k in SIZE_CLASSES}
    if not costs:
        raise ValueError("no size class was fitted")
    best, m_len, m_hgt = _axis_margins(costs)
    geo_len, geo_hc = length_of(best), is_high_cube(best)
    m_all = _margin(costs, best, [k for k in costs if k != best])
    len_decided = m_len is not None and m_len > flat
    hgt_decided = m_hgt is not None and m_hgt > flat
    for other in also:
        oc = {k: float(v) for k, v in other.items() if k in SIZE_CLASSES}
        if not oc:
            continue
        ob, ml, mh = _axis_margins(oc)
        len_decided = len_decided and ml is not None and ml > flat and length_of(ob) == geo_len
        hgt_decided = hgt_decided and mh is not None and mh > flat and is_high_cube(ob) == geo_hc
        m_len = None if m_len is None or ml is None else min(m_len, ml)
        m_hgt = None if m_hgt is None or mh is None else min(m_hgt, mh)
    hgt_weak = False  # decided by the fit alone, the points not bearing it out
    if hgt_decided and top is not None:
        if not geo_hc and top >= ROOF_MIDWAY:
            hgt_decided = False  # points above any standard roof
        elif geo_hc and top < ROOF_MIDWAY:
            hgt_weak = True
    if not hgt_decided and roof is not None:
        z = (roof[0] - ROOF_MIDWAY) / max(roof[1], 1e-6)
        if abs(z) >= ROOF_SIGNIFICANCE:
            hgt_decided, geo_hc, hgt_weak = True, z > 0, False
    if code_class not in SIZE_CLASSES:
        # a length left unknown is drawn as the shortest box of the height: every
        # container is at least that long behind the end face that was seen
        cls = class_of(geo_len if len_decided else "20ft", geo_hc)
        return SizeDecision(cls if cls in costs else best, "geometry", len_decided, hgt_decided, m_all, m_len, m_hgt,
                            roof=roof)
    code_len, code_hc = length_of(code_class), is_high_cube(code_class)
    if hgt_weak and not code_hc:
        hgt_decided = False  # the code's standard against the fit's unsupported high cube
    conflict = (len_decided and code_len != geo_len) or (hgt_decided and code_hc != geo_hc)
    length = geo_len if len_decided else code_len
    high_cube = geo_hc if hgt_decided else code_hc
    cls = class_of(length, high_cube)
    if cls not in costs:  # the class the code gives was not fitted: keep the geometry's
        cls = best
    # where the code alone fixed something the geometry left open, the code is the source;
    # where the geometry decided both and the code agrees, both are
    if conflict:
        source = "geometry" if len_decided and hgt_decided else "both"
    elif len_decided and hgt_decided:
        source = "both"
    else:
        source = "code"
    return SizeDecision(cls, source, True, True, m_all, m_len, m_hgt, code_class, conflict, roof)


def seen_end(fit: Cuboid, observations: list) -> np.ndarray:
    """Centre (x, y, z) of the box's end face that looks towards the cameras that saw it."""
    axis = np.array([np.cos(fit.yaw), np.sin(fit.yaw)])
    eyes = np.array([o.centre[:2] for o in observations]) if observations else fit.centre[None, :2] + axis
    sign = 1.0 if float(np.mean((eyes - fit.centre[:2]) @ axis)) >= 0 else -1.0
    xy = fit.centre[:2] + sign * axis * fit.size[0] / 2
    return np.array([xy[0], xy[1], fit.centre[2]])


def _could_fill(fit: Cuboid, dec: SizeDecision, observations: list) -> Occluder:
    """The space a model may fill as an occluder of others: its box, and where its length
    (height) is unknown, the longest (highest) box behind the end face that was seen, since
    what stands there may be it."""
    L, W, H = fit.size
    if dec.length_known and dec.height_known:
        return Occluder.of(fit)
    L2 = L if dec.length_known else max(v[0] for v in SIZE_CLASSES.values())
    H2 = H if dec.height_known else max(v[2] for v in SIZE_CLASSES.values())
    end = seen_end(fit, observations)[:2]
    axis = np.array([np.cos(fit.yaw), np.sin(fit.yaw)])
    sign = 1.0 if float((end - fit.centre[:2]) @ axis) >= 0 else -1.0
    c = end - sign * axis * L2 / 2
    return Occluder((float(c[0]), float(c[1])), float(fit.yaw), (L2, W, H2), float(fit.ground_z))


def _may_hide(o: Occluder, fit: Cuboid, observations: list) -> bool:
    """Whether box ``o`` hides any part of the biggest box behind ``fit``'s seen end face
    from the cameras that saw it (then a change of ``o`` may change ``fit``'s decision)."""
    if not observations:
        return False
    big = _could_fill(fit, SizeDecision(fit.size_class, "geometry", False, False, None, None, None), observations)
    corners = box_corners([big.centre_xy[0], big.centre_xy[1], big.ground_z], big.size, big.yaw)
    eyes = np.array([ob.centre for ob in observations[:: max(1, len(observations) // 24)]])
    return hides_any(eyes, _fine_weights(corners) @ corners, [o])


def decide_one(pts: np.ndarray, observations: list, code_class: str | None, fit: Cuboid, ground_z: float,
               avoid: list, occluders: list, yaws: tuple = ()) -> tuple[Cuboid, SizeDecision, bool]:
    """One model's size decision among the others (a task of ``settle_sizes``): every
    class's fit with ``occluders`` (the other models' boxes as they may stand) and ``avoid``
    (their footprints), decided by ``decide_size``; returns the model's fit (replaced by the
    decided class's where that differs), the decision, and whether any class could be fitted
    (if not, the model stays as it was and its code, if any, says the class).

    ``yaws``: other headings the container may have (its nearest neighbour's), at which
    every class is fitted too; where the best of them explains the evidence as well as the
    best at the model's own heading (within ``FLAT_SHARE``), the geometry decides only what
    it decides alike at both (``decide_size(also=...)``).  A 40 ft box between neighbours
    0.26 m away reaches 6 m past a 20 ft one: turned a degree from them (a door end's
    points rarely fix its heading closer) it stands in their footprints and loses to the
    20 ft box by that alone, though parallel to them it explains the evidence as well."""
    res = fit_cuboid(pts, observations, ground_z, avoid=avoid, occluders=occluders, per_class=True,
                     seeds=[(fit.centre[:2], fit.yaw, fit.size_class)])
    if res is None or not res.class_costs:
        known = code_class == fit.size_class
        return fit, SizeDecision(fit.size_class, "code" if known else "geometry", known, known, None, None, None,
                                 code_class), False
    top = float(np.percentile(pts[:, 2] - ground_z, 98)) if len(pts) else None
    # the other headings can only take back what the geometry decided at this one
    alone = decide_size(res.class_costs, None, top=top)
    more = [fit_cuboid(pts, observations, ground_z, avoid=avoid, occluders=occluders, per_class=True, yaw=y)
            for y in (yaws if alone.length_known or alone.height_known else ())]
    # a heading the container may have: one at which some class explains the evidence as
    # well as the best class does at its own (within FLAT_SHARE)
    best = min(res.class_costs.values())
    also = tuple(m.class_costs for m in more if m is not None and m.class_costs
                 and min(m.class_costs.values()) <= best * (1 + FLAT_SHARE) + 1e-9)
    dec = decide_size(res.class_costs, code_class, top=top, also=also)
    if not decide_size(res.class_costs, None, top=top, also=also).height_known:
        # the fit leaves the height open: the roof edge the track boxes show, over the
        # footprint of the box this decision would keep
        box = res.alternatives[dec.size_class]
        roof = roof_height(box if (dec.size_class != fit.size_class or axes_across(box.yaw, fit.yaw)) else fit,
                           observations, occluders)
        if roof is not None:
            dec = decide_size(res.class_costs, code_class, top=top, also=also, roof=roof)
    # The decided class's fit among the others (the earlier fit was a candidate) where
    # it turns the box: a face that the fit without occluders took for a long side,
    # since the track boxes did not show the rest hidden behind a neighbour, turns to
    # an end here.  Of the same class and axes, the earlier fit stays: the occluded
    # image is cut between edge samples 0.5 m apart, and on the thesis surveys it
    # moved R1 (behind the car) from 0.02 m to 0.16 m off.
    alt = res.alternatives[dec.size_class]
    return (alt if (dec.size_class != fit.size_class or axes_across(alt.yaw, fit.yaw)) else fit), dec, True


def _neighbour_yaw(fit: Cuboid, others: list) -> tuple:
    """The heading of the nearest of the fits ``others`` to ``fit`` (within
    ``AVOID_REACH_M``), as a one-element tuple, where it differs from ``fit``'s by half a
    degree or more modulo 90 degrees (``estimate_yaw``'s grid); else ()."""
    if not others:
        return ()
    near = min(others, key=lambda f: float(np.linalg.norm(f.centre[:2] - fit.centre[:2])))
    if (heading_error_deg(near.yaw, fit.yaw, symmetry_deg=90.0) < 0.5
            or np.linalg.norm(near.centre[:2] - fit.centre[:2]) > AVOID_REACH_M):
        return ()
    return (float(near.yaw),)


def settle_sizes(fitted: list, observations_of, code_class_of, ground_z: float, rounds: int = 3,
                 workers=None) -> list:
    """The size class of every model ``(group, fit, points)`` in ``fitted``, decided from
    every class's fit with the other models as occluders (``decide_one``); returns
    ``(group, fit, points, SizeDecision)``, the fit replaced by the decided class's where
    that differs.  ``observations_of(group)``: the group's track boxes;
    ``code_class_of(group)``: the class its size-type codes give (or None).

    What a model hides depends on its own size: a door end between neighbours whose
    lengths are unknown may be hidden behind them as far as a 40 ft box reaches.  So the
    decisions are repeated (up to ``rounds`` times) with the models left undecided as the
    biggest box they may be (``_could_fill``), for the models near one that changed.  In
    each round every model is decided among the others as the round found them, so no
    model's decision depends on the order of the models, and the decisions of a round
    are tasks on ``workers`` (:mod:`vat.parallel`; default here, in order)."""
    from ..parallel import Workers
    workers = workers or Workers.here()
    obs = [observations_of(g) for g, _, _ in fitted]
    codes = [code_class_of(g) for g, _, _ in fitted]
    occ = [Occluder.of(f) for _, f, _ in fitted]
    footprints = [f.footprint() for _, f, _ in fitted]
    neighbour_yaws = [_neighbour_yaw(f, [o for m, (_, o, _) in enumerate(fitted) if m != k])
                      for k, (_, f, _) in enumerate(fitted)]
    out: list = [None] * len(fitted)
    todo = set(range(len(fitted)))
    for _ in range(rounds):
        ks = sorted(todo)
        tasks = [(fitted[k][2], obs[k], codes[k], fitted[k][1], ground_z,
                  [footprints[m] for m in range(len(fitted)) if m != k],
                  [occ[m] for m in range(len(fitted)) if m != k], neighbour_yaws[k]) for k in ks]
        results = workers.map(decide_one, tasks, "model: size classes", unit="models", final=False)
        changed = []
        for k, (new, dec, refitted) in zip(ks, results):
            g, _, pts = fitted[k]
            out[k] = (g, new, pts, dec)
            if not refitted:
                continue
            could = _could_fill(new, dec, obs[k])
            if could != occ[k]:
                occ[k] = could
                changed.append(k)
        if not changed:
            break
        # only where a changed box may hide part of a model's biggest box from its cameras
        todo = {m for m in range(len(fitted)) for k in changed if m != k
                and np.linalg.norm(fitted[m][1].centre[:2] - np.asarray(occ[k].centre_xy)) < AVOID_REACH_M
                and _may_hide(occ[k], out[m][1], obs[m])}
        if not todo:
            break
    return out


def align_headings(decided: list, observations_of, ground_z: float) -> list:
    """Each model ``(group, fit, points, SizeDecision)`` of ``settle_sizes``, fitted in
    its decided class at its own heading and at its nearest neighbour's (the nearest model
    with more points; ``_neighbour_yaw``), alike: where the fit at the neighbour's heading
    explains the evidence better, the model takes it (containers in a row stand
    parallel).  A few points on a patch of a face (a door end whose only texture is its
    tag) line up along any heading; a face whose points span it fixes its own.  The size
    decision stands; the box is turned by the few degrees its points leave open, never
    across."""
    out = list(decided)
    order = sorted(range(len(out)), key=lambda k: out[k][1].n_points)
    for k in order:
        g, fit, pts, dec = out[k]
        yaw = _neighbour_yaw(fit, [f for m, (_, f, _, _) in enumerate(out) if m != k and f.n_points > fit.n_points])
        if not yaw:
            continue
        obs = observations_of(g)
        mine = fit_cuboid(pts, obs, ground_z, size_class=fit.size_class, yaw=fit.yaw)
        new = fit_cuboid(pts, obs, ground_z, size_class=fit.size_class, yaw=yaw[0])
        if mine is not None and new is not None and new.cost < mine.cost and not axes_across(new.yaw, fit.yaw):
            out[k] = (g, new, pts, dec)
    return out


def size_fields(dec: SizeDecision, end) -> dict:
    """What a model (``models.json``) says of its size: where the class came from (``size_source``: code,
    geometry or both), how sure (``size_margin``: the next class's fit cost above the best,
    as a share of it), and the length and height, "unknown" where neither the geometry nor
    a code decided them; a model of unknown length is placed by the end face that was seen
    (``end_face``)."""
    def r(v):
        return None if v is None else round(float(v), 3)
    return {"size_source": dec.source, "size_margin": r(dec.margin), "length_margin": r(dec.length_margin),
            "height_margin": r(dec.height_margin), "size_code_class": dec.code_class,
            "size_code_conflict": bool(dec.code_conflict),
            "length": length_of(dec.size_class) if dec.length_known else "unknown",
            "height": ("high_cube" if is_high_cube(dec.size_class) else "standard") if dec.height_known else "unknown",
            "end_face": None if dec.length_known else [round(float(v), 4) for v in end],
            "roof_height_m": r(dec.roof[0]) if dec.roof else None,
            "roof_height_se_m": None if not dec.roof else round(float(dec.roof[1]), 4),
            "roof_views": dec.roof[2] if dec.roof else None}
