"""Identification: which container each track shows, from the AprilTags and the ISO 6346
codes found inside its boxes.

in:  the survey and ``WORKSPACE/tracks/cN.txt``.
out: ``WORKSPACE/tags.json``: per track the tag ID by vote over its frames, and the tag's
     fused position in ``vision`` with its spread; every detection with its pose
     ``T_vision_tag = T_vision_body * T_body_camera * T_camera_tag`` (IPPE-square PnP on the
     fisheye corners, tag size from the config);
     ``WORKSPACE/codes.json``: per track the ISO 6346 code by vote over its best frames
     (only codes with a right check digit are ever read), and the size-type code painted
     under it (``22G1``, ``45G1``: the container's length and height) where one was read.

Only tags inside a track's (slightly enlarged) box count, as in the thesis.  Tags are
searched on the raw fisheye crop: corners and pose then use the exact lens model, and the
crop costs no undistortion.  A box so small that its tag would span under two pixels a cell
is searched at twice its size (``tag_search_scale``).
"""
from __future__ import annotations

import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from .config import IdentifyConfig
from .io import write_json
from .iso6346 import SIZE_CLASSES
from .mot import read_mot
from .parallel import Workers, chunks, task_survey
from .survey import load_survey, read_image
from .workspace import Workspace

OCR_FRAMES_PER_TRACK = 4
"""OCR reads a track's largest boxes only: the code is legible when the box is big, and
each OCR pass costs far more than a tag search."""


TAG_IMAGES_PER_TASK = 12
"""Images per tag-search task (about 35 ms an image: a task of a few hundred ms)."""
OCR_IMAGES_PER_TASK = 2
"""Images per OCR task (about half a second a box: small tasks share the round evenly)."""


MIN_TAG_PX_PER_CELL = 2.0
"""A box crop is searched at twice its size where the tag it may hold would span fewer
than this many pixels per cell: a binary pattern needs two samples a cell to be read
(Nyquist), and AprilTag's quad fit finds a tag's edges in the upsampled crop where it
misses them at one pixel a cell."""


def tag_search_scale(box, tag_size: float, family: str) -> int:
    """1 or 2: the scale a track box's crop is searched at.  The tag's expected size is the
    box height scaled by the tag over the tallest container (a high cube, 2.896 m: the box
    of a standard one makes the tag look smaller than it is, never larger), against the
    family's cells (``vat.tags.tag_cells``)."""
    from .tags import tag_cells
    px = (box[3] - box[1]) * tag_size / SIZE_CLASSES["20ft_hc"][2]
    return 2 if px < MIN_TAG_PX_PER_CELL * tag_cells(family) else 1


CODE_MARK_SHARE = 0.100 / SIZE_CLASSES["20ft"][2]
"""ISO 6346's smallest mark height (100 mm) over a container's height (2.591 m, the
standard box; a high cube's 2.896 m makes the share smaller, so the test stays safe)."""


def _crop_box(box, margin, w, h):
    x1, y1, x2, y2 = box
    mw, mh = (x2 - x1) * margin, (y2 - y1) * margin
    return (int(max(0, np.floor(x1 - mw))), int(max(0, np.floor(y1 - mh))),
            int(min(w, np.ceil(x2 + mw))), int(min(h, np.ceil(y2 + mh))))


def _centre_in_box(mark, box) -> bool:
    """Whether a mark (tag corners (4, 2), or a code's [x0, y0, x1, y1]) has its centre in
    the track box itself, not only in the margin it is searched with: the margin keeps a
    mark cut by the box edge whole, but a mark whose centre lies outside is painted on
    whatever stands next to the container (in a tight row, the neighbour's tag or code)."""
    m = np.asarray(mark, dtype=np.float64)
    cx, cy = m.reshape(-1, 2).mean(axis=0) if m.ndim == 2 else ((m[0] + m[2]) / 2, (m[1] + m[3]) / 2)
    return bool(box[0] <= cx <= box[2] and box[1] <= cy <= box[3])


def _may_hold_code(box, image_height: int, min_char_px: float) -> bool:
    """Whether a track box is tall enough for a legible ISO 6346 mark (at least
    ``CODE_MARK_SHARE`` of the container's height, at least ``min_char_px`` pixels), or is
    cut by the image's top or bottom edge (then its height says nothing)."""
    y1, y2 = box[1], box[3]
    return (min_char_px <= 0 or (y2 - y1) * CODE_MARK_SHARE >= min_char_px
            or y1 <= 1 or y2 >= image_height - 1)


def read_codes_chunk(workspace: str, images: list, margin: float) -> list:
    """One task: OCR of track boxes, image by image ``[(frame, camera, [(track, box)])]``;
    returns ``[(track, codes whose centre is in the box, whether the crop shows a piece of
    a code: vat.codes.code_piece_in)]`` in the same order."""
    from .codes import code_piece_in, read_codes
    survey = task_survey(workspace)
    frames = {f.index: f for f in survey.frames}
    out = []
    for fi, cam, boxes in images:
        img = read_image(survey, frames[fi], cam)
        h, w = img.shape[:2]
        for name, box in boxes:
            found, texts = read_codes(img, roi=_crop_box(box, margin, w, h), with_texts=True)
            out.append((name, [c for c in found if _centre_in_box(c["box"], box)], code_piece_in(texts)))
    return out


def tags_in_box(img: np.ndarray, box, cfg: IdentifyConfig) -> list | None:
    """The tags found in one track box's crop (enlarged by ``cfg.box_margin``, searched at
    ``tag_search_scale``) whose centre lies in the box itself: ``[(tag dict, corners (4, 2)
    in the image's pixels)]``, or None where the crop is too small to search."""
    import cv2

    from .tags import detect_tags
    h, w = img.shape[:2]
    x0, y0, x1, y1 = _crop_box(box, cfg.box_margin, w, h)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    crop = img[y0:y1, x0:x1]
    k = tag_search_scale(box, cfg.tag_size, cfg.family)
    if k > 1:  # pixel centres stay consistent: (j + 0.5) / k - 0.5
        crop = cv2.resize(crop, None, fx=k, fy=k, interpolation=cv2.INTER_CUBIC)
    out = []
    for t in detect_tags(crop, cfg.family):
        corners = (t["corners"] + 0.5) / k - 0.5 + [x0, y0]
        if _centre_in_box(corners, box):  # the margin is for a tag cut by the box edge, not a neighbour's
            out.append((t, corners))
    return out


def search_tags_chunk(workspace: str, images: list, cfg: IdentifyConfig) -> list:
    """One task: the AprilTag search in the track boxes of ``images``
    ``[(frame, camera, [(track, box)])]``; returns the tag detections (dicts as in
    ``tags.json``) in image then box order, and the number of boxes searched."""
    from .tags import tag_pose
    survey = task_survey(workspace)
    frames = {f.index: f for f in survey.frames}
    detections, n_crops = [], 0
    for fi, cam, boxes in images:
        f = frames[fi]
        rc = survey.cameras[cam]
        img = read_image(survey, f, cam)
        for name, box in boxes:
            found = tags_in_box(img, box, cfg)
            if found is None:
                continue
            n_crops += 1
            for t, corners in found:
                try:
                    T_camera_tag, err = tag_pose(corners, rc.camera.K, rc.camera.D, cfg.tag_size, fisheye=True)
                except ValueError:
                    continue
                T_vision_tag = f.T_vision_body @ rc.T_body_camera @ T_camera_tag
                detections.append({"track": name, "frame": fi, "camera": cam, "tag_id": t["id"],
                                   "corners": corners.round(3).tolist(), "decision_margin": round(t["decision_margin"], 2),
                                   "reprojection_error_px": round(err, 3),
                                   "distance_m": round(float(np.linalg.norm(T_camera_tag[:3, 3])), 3),
                                   "position": T_vision_tag[:3, 3].round(4).tolist()})
    return detections, n_crops


def _read_track_codes(survey, workspace, areas, cfg, workers, log) -> dict[str, list]:
    """OCR of each track's largest boxes (at most ``OCR_FRAMES_PER_TRACK``), biggest first.
    A track stops after two boxes when they agree on a code (firm: a code read in two
    frames), or when neither shows a piece of one (``vat.codes.code_piece_in``: no owner
    prefix, no four serial digits; a smaller view will not show more).  Otherwise it goes
    on to its third and fourth box (a code is often legible only in some views: on the
    thesis survey B2's code was read in its third and fourth boxes only).  So the boxes are
    read in two passes, each one map over the workers: every track's first and second
    boxes, then the third and fourth of the tracks not firm.  In a pass an image is decoded
    once for all the boxes it holds, and the images go out biggest boxes first, so the pass
    does not end waiting for one large crop."""
    todo = {name: [(fi, cam, box) for _, fi, cam, box in sorted(lst, key=lambda a: -a[0])[:OCR_FRAMES_PER_TRACK]
                   if _may_hold_code(box, survey.cameras[cam].camera.height, cfg.min_code_char_px)]
            for name, lst in areas.items()}
    todo = {name: boxes for name, boxes in todo.items() if boxes}
    readings: dict[str, list] = defaultdict(list)
    pieces: set[str] = set()  # tracks whose boxes read so far show a piece of a code
    t0, n_read = time.time(), 0
    for first in range(0, OCR_FRAMES_PER_TRACK, 2):
        rounds = range(first, min(first + 2, OCR_FRAMES_PER_TRACK))
        firm = set() if first < 2 else {  # tracks whose first two boxes agree on a code, or show none of one
            name for name, rs in readings.items()
            if name not in pieces or (len(rs) == 2 and {r["code"] for r in rs[0]} & {r["code"] for r in rs[1]})}
        jobs = {rnd: sorted(((boxes[rnd][0], boxes[rnd][1], name, boxes[rnd][2])
                             for name, boxes in todo.items() if rnd < len(boxes) and name not in firm),
                            key=lambda j: (j[0], j[1]))
                for rnd in rounds}
        per_image = defaultdict(list)  # one task per image: the image is decoded once for its boxes
        for rnd in rounds:
            for fi, cam, name, box in jobs[rnd]:
                per_image[(fi, cam)].append((name, box))
        cost = {k: sum((b[2] - b[0]) * (b[3] - b[1]) for _, b in v) for k, v in per_image.items()}
        keys = sorted(per_image, key=lambda k: (-cost[k], k))
        tasks = [(workspace, [(fi, cam, per_image[(fi, cam)]) for fi, cam in part], cfg.box_margin)
                 for part in chunks(keys, max(1, -(-len(keys) // OCR_IMAGES_PER_TASK)))]
        got = {}
        for t, part in zip(tasks, workers.map(read_codes_chunk, tasks, f"identify: OCR of boxes {first + 1} and "
                                              f"{first + 2} of each track", sizes=[sum(len(b) for _, _, b in t[1])
                                                                                   for t in tasks], unit="boxes")):
            for (fi, cam, name), (_, found, piece) in zip(((fi, cam, name) for fi, cam, bs in t[1] for name, _ in bs),
                                                          part):
                got[(name, fi, cam)] = found
                if piece:
                    pieces.add(name)
        for rnd in rounds:  # each track's readings biggest box first, as the rounds read them
            for fi, cam, name, _ in jobs[rnd]:
                readings[name].append(got[(name, fi, cam)])
                n_read += 1
    log(f"identify: OCR read {n_read} track boxes of {len(todo)} tracks in {time.time() - t0:.0f} s "
        f"({len(set(todo) - pieces)} tracks showed no piece of a code in their largest boxes)")
    return readings


def identify_workspace(workspace, cfg: IdentifyConfig | None = None, log=print, tracks_dir=None,
                       read_codes_too: bool | None = None, workers: Workers | None = None) -> dict:
    """The stage (see the module's docstring).  ``workers``: where the image chunks of the
    tag search and the OCR rounds run (:mod:`vat.parallel`; default here, in order)."""
    cfg = cfg or IdentifyConfig()
    if read_codes_too is None:
        read_codes_too = cfg.read_codes
    ws = Path(workspace)
    survey = load_survey(ws, check_images=False)
    tdir = Path(tracks_dir) if tracks_dir else Workspace(ws).tracks
    frames = {f.index: f for f in survey.frames}
    # Per image, the track boxes in it.
    by_image = defaultdict(list)
    areas = defaultdict(list)
    for cam in survey.cameras:
        p = tdir / f"{cam}.txt"
        if not p.is_file():
            continue
        for row in read_mot(p):
            fi, tid = int(row[0]) - 1, int(row[1])
            if fi in frames and cam in frames[fi].images:
                box = (row[2], row[3], row[2] + row[4], row[3] + row[5])
                by_image[(fi, cam)].append((f"{cam}:{tid}", box))
                areas[f"{cam}:{tid}"].append((row[4] * row[5], fi, cam, box))
    t0 = time.time()
    keys = sorted(by_image)
    workers = workers or Workers.here(log)
    tasks = [(str(ws), [(fi, cam, by_image[(fi, cam)]) for fi, cam in part], cfg)
             for part in chunks(keys, max(1, -(-len(keys) // TAG_IMAGES_PER_TASK)))]
    detections, n_crops = [], 0
    for dets, n in workers.map(search_tags_chunk, tasks, "identify: tag search", sizes=[len(t[1]) for t in tasks], unit="images"):
        detections += dets
        n_crops += n
    log(f"identify: {len(keys)} images, {n_crops} track boxes searched, {len(detections)} tag "
        f"detections, {time.time() - t0:.0f} s")
    readings = _read_track_codes(survey, str(ws), areas, cfg, workers, log) if read_codes_too else {}
    tracks = []
    by_track = defaultdict(list)
    for d in detections:
        by_track[d["track"]].append(d)
    for name in sorted(set(areas)):
        ds = by_track.get(name, [])
        row = {"track": name, "tag_id": None, "votes": {}, "n_detections": len(ds), "position": None, "spread_m": None}
        if ds:
            votes = Counter(d["tag_id"] for d in ds)
            tag_id, _ = votes.most_common(1)[0]
            P = np.array([d["position"] for d in ds if d["tag_id"] == tag_id])
            med = np.median(P, axis=0)
            row.update(tag_id=int(tag_id), votes={str(k): v for k, v in votes.items()}, position=med.round(4).tolist(),
                       spread_m=round(float(np.median(np.linalg.norm(P - med, axis=1))), 4))
        tracks.append(row)
    write_json(Workspace(ws).tags, {"family": cfg.family, "tag_size": cfg.tag_size, "tracks": tracks,
                                  "detections": detections})
    out = {"tags": tracks}
    if read_codes_too:
        from .codes import vote_codes
        code_rows = []
        for name in sorted(set(areas)):
            flat = [r["code"] for rs in readings.get(name, []) for r in rs]
            code = vote_codes(readings.get(name, []))
            # the size-type code painted under the winning code (ISO 6346: 22G1, 45G1, ...)
            st = Counter(r["size_type"] for rs in readings.get(name, []) for r in rs
                         if r["code"] == code and r.get("size_type"))
            code_rows.append({"track": name, "code": code, "votes": dict(Counter(flat)), "readings": len(flat),
                              "size_type": st.most_common(1)[0][0] if st else None,
                              "size_type_votes": dict(st)})
        write_json(Workspace(ws).codes, {"tracks": code_rows})
        out["codes"] = code_rows
    ided = sum(1 for t in tracks if t["tag_id"] is not None)
    coded = sum(1 for c in out.get("codes", []) if c["code"])
    log(f"identify: {ided} of {len(tracks)} tracks carry a tag, {coded} a readable ISO 6346 code "
        f"({time.time() - t0:.1f} s)")
    return out
