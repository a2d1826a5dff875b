"""Randomised yards: ``vat simulate --random SEED WORKSPACE``.

:func:`random_scene` draws a whole scene (a mapping in the scene-file format of
:mod:`vat.simulate.scene`) from a seed, so that no single look is the only one vat sees:

* the lane: 18-32 m long, straight or with a turn at its end, in any compass direction
  (the whole yard is turned, so rows are not along the vision frame's x axis);
* on each side of the lane: a row of containers side by side (door or front ends towards
  the lane, 0.2-0.45 m apart), a row end to end (long sides towards the lane, 0.25-1.5 m
  apart), a few containers scattered at any yaw, or nothing; behind a row, often a second
  row (0.25-2 m behind: seen from the lane only at its ends and gaps);
* often one container turned 15-75 degrees to the rows; sometimes stacks (a container on
  another's roof, 20 ft on 40 ft too);
* sizes 20 ft, 40 ft, 40 ft high cube; colours named or any; corrugated or plain walls;
  dirt from clean to heavy; codes painted in other positions, fonts and letter heights, the
  size-type code (22G1, 42R1, 45G0, ...) present or absent, the door code and the owner
  mark present or absent; AprilTags on about half, on the face towards the lane;
* cars, pallets and crates between the lane and the rows;
* weather, ground, sun; ring cameras at 960x540, 1280x720 or 1920x1080 (``image_scale``)
  with intrinsics drawn around the Spot CAM+ calibration (focal lengths within 7 % of it,
  principal points within 40 px / 25 px of the image centre, distortion between and a
  little beyond the two published units');
* the capture: frame drops, walking speed.

The same seed gives the same scene (NumPy's ``default_rng(seed)``); the scene is written
to the workspace's ``truth/scene.yaml``, which ``vat simulate`` renders again.  Poses and
the rig calibration are exact (no ``noise``): the randomisation is in the yard's look.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from .. import iso6346
from ..geometry import FisheyeCamera
from ..survey import CAMERA_NAMES
from .route import _SPOT_C1, _SPOT_C2, _SPOT_INTRINSICS
from .scene import CODE_POSITIONS, COLORS, CONTAINER_SIZES, FONTS, _footprint, _rectangles_overlap, parse_scene

RESOLUTIONS = {0.5: (960, 540), 2 / 3: (1280, 720), 1.0: (1920, 1080)}  # image_scale -> size
_OWNERS = ("MSKU", "TCLU", "CMAU", "HLXU", "TGHU", "MAEU", "CSQU", "OOLU", "SEGU", "TRHU", "GESU", "BMOU",
           "CAIU", "FCIU", "TEMU", "DRYU", "BEAU", "ECMU", "YMLU", "EGHU")
_ALT_SIZE_CODES = {"20ft": ("22G0", "22R1", "22U1"), "40ft": ("42G0", "42R1", "42U1"), "40ft_hc": ("45G0", "45R1")}
_PALETTE = [c for c in COLORS if c not in ("gray", "silver")]
ROUTE_CLEARANCE = 1.0  # m between the robot's path and a container (the scene check needs 0.4)
GAP_MIN = 0.15  # m, least gap the draw leaves between two boxes on the ground


class _Box:
    """A footprint in the lane frame (x along the lane, y to its left)."""

    def __init__(self, center, yaw, length, width):
        self.center, self.yaw, self.size = (float(center[0]), float(center[1])), float(yaw), (length, width, 0.0)

    def footprint(self, grow=0.0):
        return _footprint(_Box(self.center, self.yaw, self.size[0] + 2 * grow, self.size[1] + 2 * grow))


class _Yard:
    def __init__(self, rng, route):
        self.rng, self.route = rng, route
        self.boxes: list[_Box] = []  # everything on the ground, containers and occluders

    def clear_of_route(self, box: _Box, clearance=ROUTE_CLEARANCE) -> bool:
        ca, sa = np.cos(box.yaw), np.sin(box.yaw)
        for a, b in zip(self.route[:-1], self.route[1:]):
            seg = a + (b - a) * np.linspace(0, 1, 400)[:, None]
            d = seg - box.center
            u, v = d @ np.array([ca, sa]), d @ np.array([-sa, ca])
            if np.any((np.abs(u) < box.size[0] / 2 + clearance) & (np.abs(v) < box.size[1] / 2 + clearance)):
                return False
        return True

    def fits(self, box: _Box) -> bool:
        if not self.clear_of_route(box):
            return False
        fp = box.footprint(GAP_MIN / 2)
        return not any(_rectangles_overlap(fp, b.footprint(GAP_MIN / 2)) for b in self.boxes)

    def add(self, box: _Box) -> bool:
        if self.fits(box):
            self.boxes.append(box)
            return True
        return False


def _size(rng) -> str:
    return str(rng.choice(list(CONTAINER_SIZES), p=[0.5, 0.3, 0.2]))


def _color(rng):
    if rng.random() < 0.6:
        return str(rng.choice(_PALETTE))
    import colorsys
    r, g, b = colorsys.hsv_to_rgb(rng.random(), rng.uniform(0.15, 0.85), rng.uniform(0.25, 0.9))
    return [int(round(255 * r)), int(round(255 * g)), int(round(255 * b))]


def _code(rng, used: set) -> str:
    while True:
        owner = str(rng.choice(_OWNERS)) if rng.random() < 0.7 else \
            "".join(chr(65 + int(k)) for k in rng.integers(0, 26, 3)) + "U"
        code = iso6346.complete(owner + f"{int(rng.integers(0, 1_000_000)):06d}")
        if code not in used:
            used.add(code)
            return code


def _markings(rng, size_class: str) -> dict:
    if rng.random() < 0.5:
        size_code = False
    else:
        size_code = True if rng.random() < 0.7 else str(rng.choice(_ALT_SIZE_CODES[size_class]))
    return {"size_code": size_code,
            "position": str(rng.choice(CODE_POSITIONS, p=[0.55, 0.15, 0.15, 0.15])),
            "font": str(rng.choice(FONTS)), "height": round(float(rng.uniform(0.16, 0.34)), 3),
            "door_code": bool(rng.random() < 0.8), "owner_mark": bool(rng.random() < 0.6)}


def _intrinsics(rng) -> dict:
    """Per ring camera (fx, fy, cx, cy, k1..k4) at 1920x1080, around the Spot CAM+ units."""
    unit = rng.uniform(0.93, 1.07)  # one lens type per rig, as a real payload has
    k_c1, k_c2 = np.array(_SPOT_C1[4:]), np.array(_SPOT_C2[4:])
    out = {}
    for name in CAMERA_NAMES:
        base = _SPOT_INTRINSICS[name]
        fx = base[0] * unit * (1 + rng.uniform(-0.005, 0.005))
        fy = fx * (1 + rng.uniform(-0.004, 0.004))
        cx, cy = 959.5 + rng.uniform(-40, 40), 539.5 + rng.uniform(-25, 25)
        for _ in range(100):
            a = rng.uniform(-0.5, 1.5)
            k = a * k_c1 + (1 - a) * k_c2 + rng.normal(0, [0.003, 0.002, 0.001, 0.0003])
            cam = FisheyeCamera(1920, 1080, fx, fy, cx, cy, *k)
            corners = np.array([[0, 0], [1919, 0], [0, 1079], [1919, 1079]], float)
            if np.isfinite(cam.unproject(corners)).all():  # the lens model stays invertible over the image
                break
        out[name] = [round(float(v), 4) for v in (fx, fy, cx, cy)] + [round(float(v), 7) for v in k]
    return out


def _row(yard: _Yard, rng, side: int, kind: str, near: float, x0: float, x1: float) -> list[dict]:
    """Containers of one row along the lane (lane frame); ``near``: distance of the row's
    lane-side edge from the lane; returns entries with '_lane' = (x, y, yaw)."""
    out = []
    x = x0
    while x < x1:
        size = _size(rng)
        L, W, _ = CONTAINER_SIZES[size]
        if kind == "side_by_side":
            # door ends towards the lane (a quarter turned round: front ends)
            yaw = side * np.pi / 2 + (np.pi if rng.random() < 0.25 else 0.0)
            cx, cy, step = x + W / 2, side * (near + L / 2), W
            gap = rng.uniform(0.2, 0.45) if rng.random() > 0.15 else rng.uniform(1.0, 3.0)
        else:
            yaw = 0.0 if rng.random() < 0.5 else np.pi
            cx, cy, step = x + L / 2, side * (near + W / 2), L
            gap = rng.uniform(0.25, 1.5) if rng.random() > 0.15 else rng.uniform(2.0, 4.0)
        if cx + step / 2 > x1 + 2:
            break
        if yard.add(_Box((cx, cy), yaw, L, W)):
            out.append({"size": size, "_lane": (cx, cy, yaw)})
        x += step + gap
    return out


def _scattered(yard: _Yard, rng, side: int, near: float, x0: float, x1: float, n: int, yaw_range) -> list[dict]:
    out = []
    for _ in range(n):
        for _try in range(40):
            size = _size(rng)
            L, W, _ = CONTAINER_SIZES[size]
            yaw = np.radians(rng.uniform(*yaw_range)) * (1 if rng.random() < 0.5 else -1)
            cx, cy = rng.uniform(x0, x1), side * (near + rng.uniform(1.0, 4.0))
            if yard.add(_Box((cx, cy), yaw, L, W)):
                out.append({"size": size, "_lane": (cx, cy, yaw)})
                break
    return out


def _lane_face(yaw: float, side: int) -> str:
    """The container face that looks most towards the lane (at y = 0 from side ``side``)."""
    to_lane = np.array([0.0, -float(side)])
    c, s = np.cos(yaw), np.sin(yaw)
    normals = {"front": (c, s), "door": (-c, -s), "left": (-s, c), "right": (s, -c)}
    return max(normals, key=lambda f: float(np.dot(normals[f], to_lane)))


def random_scene(seed: int, image_factor: float = 1.0, length: float | None = None, stacks: bool = True) -> dict:
    """A randomised yard drawn from ``seed``, as a scene mapping (see the module docstring).

    ``image_factor`` multiplies the drawn image size (0.5: half the resolution, for quick
    runs); ``length`` (m) replaces the drawn lane length (short routes for quick runs);
    ``stacks=False`` leaves the stacked containers out (everything else drawn the same)."""
    # Independent streams: the survey's conditions do not change with the layout (a
    # shorter ``length`` keeps the weather, the cameras and the lane's heading).
    rng_s, rng = np.random.default_rng([seed, 0]), np.random.default_rng([seed, 1])
    lane_len = float(rng_s.uniform(18.0, 32.0))
    turn = rng_s.random() < 0.3
    turn_side = 1 if rng_s.random() < 0.5 else -1
    turn_len = float(rng_s.uniform(4.0, 7.0))
    heading = float(rng_s.uniform(0.0, 360.0))
    weather = str(rng_s.choice(["sunny", "overcast", "rain"], p=[0.45, 0.4, 0.15]))
    scale = float(rng_s.choice(list(RESOLUTIONS))) * float(image_factor)
    doc = {
        "name": f"random_{seed}",
        "seed": int(seed),
        "weather": weather,
        "ground": str(rng_s.choice(["asphalt", "concrete"])),
        "sun": {"azimuth_deg": round(float(rng_s.uniform(0, 360)), 2),
                "elevation_deg": round(float(rng_s.uniform(15, 65)), 2)},
        "image_scale": scale,
        "cameras": _intrinsics(rng_s),
        "capture": {"fps": 1.7, "drop_prob": round(float(rng_s.uniform(0.0, 0.12)), 3)},
        "robot": {"speed": round(float(rng_s.uniform(0.6, 1.0)), 3), "yaw_rate_deg": 30},
    }
    if length is not None:
        lane_len = float(length)
        turn_len = min(turn_len, max(2.0, 0.4 * lane_len))
    route = [np.array([0.0, 0.0]), np.array([lane_len, 0.0])]
    if turn:
        route.append(np.array([lane_len, turn_side * turn_len]))
    yard = _Yard(rng, np.array(route))

    entries = []
    rows_of_side = {}
    layout = {}
    for side in (1, -1):
        kind = str(rng.choice(["side_by_side", "end_to_end", "scattered", "empty"], p=[0.35, 0.35, 0.18, 0.12]))
        layout["left" if side > 0 else "right"] = kind
        near = float(rng.uniform(3.2, 7.0))
        x0, x1 = float(rng.uniform(-3.0, 3.0)), lane_len + float(rng.uniform(-2.0, 3.0))
        if kind == "scattered":
            entries += _scattered(yard, rng, side, near, x0, x1, int(rng.integers(1, 4)), (0.0, 180.0))
        elif kind != "empty":
            row = _row(yard, rng, side, kind, near, x0, x1)
            rows_of_side[side] = row
            entries += row
            if row and rng.random() < 0.5:
                depth = max(CONTAINER_SIZES[e["size"]][0] for e in row) if kind == "side_by_side" else 2.438
                gap = rng.uniform(0.25, 0.4) if rng.random() < 0.5 else rng.uniform(0.4, 2.0)
                kind2 = str(rng.choice(["side_by_side", "end_to_end"]))
                layout[("left" if side > 0 else "right") + "_second_row"] = kind2
                entries += _row(yard, rng, side, kind2, near + depth + gap, x0 + float(rng.uniform(-2, 2)), x1)
    if rng.random() < 0.5:  # one container turned to the rows, wherever it fits
        side = 1 if rng.random() < 0.5 else -1
        turned = _scattered(yard, rng, side, float(rng.uniform(3.0, 6.0)), 0.0, lane_len, 1, (15.0, 75.0))
        entries += turned
        layout["turned"] = len(turned)
    if len(entries) < 2:  # a yard needs containers: an end-to-end row close to the lane
        entries += _row(yard, rng, 1, "end_to_end", 4.0, 0.0, lane_len)

    used_codes: set = set()
    tag_ids = [int(t) for t in rng.permutation(587)]
    containers = []
    for i, e in enumerate(entries):
        cx, cy, yaw = e["_lane"]
        side = 1 if cy > 0 else -1
        size = e["size"]
        L, W, H = CONTAINER_SIZES[size]
        c = {"id": f"C{i + 1:02d}", "size": size, "color": _color(rng), "_lane": (cx, cy, yaw),
             "code": _code(rng, used_codes)}
        if rng.random() < 0.45:
            face = _lane_face(yaw, side)
            span = L if face in ("left", "right") else W
            c["tag"] = {"id": tag_ids.pop(), "face": face, "height": round(float(rng.uniform(1.1, 1.7)), 3),
                        "offset": round(float(rng.uniform(-0.3, 0.3) * span), 3)}
        c["walls"] = "corrugated" if rng.random() < 0.7 else "plain"
        c["dirt"] = round(float(rng.uniform(0.0, 2.0)), 3)
        c["markings"] = _markings(rng, size)
        containers.append(c)

    # Stacks: on some containers of the rows, another (the same length, or a 20 ft one on
    # either half of a 40 ft one).
    stacked = []
    if rng.random() < 0.35:
        row_members = [c for c in containers if any(e["_lane"] == c["_lane"] for r in rows_of_side.values() for e in r)]
        for base in rng.permutation(len(row_members))[:int(rng.integers(1, 3))]:
            b = row_members[int(base)]
            top = {"id": f"{b['id']}S", "on": b["id"], "color": _color(rng), "code": _code(rng, used_codes),
                   "walls": "corrugated" if rng.random() < 0.7 else "plain", "dirt": round(float(rng.uniform(0, 2)), 3)}
            if b["size"] != "20ft" and rng.random() < 0.4:
                top["size"] = "20ft"
                top["_shift"] = (CONTAINER_SIZES[b["size"]][0] - CONTAINER_SIZES["20ft"][0]) / 2 * \
                    (1 if rng.random() < 0.5 else -1)
            else:
                top["size"] = b["size"] if rng.random() < 0.7 else ("40ft_hc" if b["size"] == "40ft" else b["size"])
            top["markings"] = _markings(rng, top["size"])
            stacked.append((b, top))

    occluders = []
    for _ in range(int(rng.integers(0, 4))):
        typ = str(rng.choice(["car", "pallet", "box"], p=[0.5, 0.3, 0.2]))
        for _try in range(30):
            side = 1 if rng.random() < 0.5 else -1
            size = {"car": (4.4, 1.8), "pallet": (1.2, 1.0)}.get(typ) or \
                (round(float(rng.uniform(1.0, 3.0)), 2), round(float(rng.uniform(0.8, 2.2)), 2))
            cx, cy = float(rng.uniform(0, lane_len)), side * float(rng.uniform(1.3 + size[1] / 2, 3.0 + size[1] / 2))
            yaw = np.radians(rng.uniform(-15, 15)) + (np.pi / 2 if typ != "car" and rng.random() < 0.3 else 0.0)
            box = _Box((cx, cy), yaw, *size)
            if yard.clear_of_route(box, 0.5) and yard.add(box):
                o = {"type": typ, "_lane": (cx, cy, yaw)}
                if typ == "box":
                    o["size"] = [size[0], size[1], round(float(rng.uniform(0.8, 2.4)), 2)]
                    o["color"] = _color(rng)
                elif typ == "car":
                    o["color"] = str(rng.choice(["silver", "black", "white", "darkblue", "red", "grey"]))
                occluders.append(o)
                break

    # The lane frame turned to the yard's heading.
    th = np.radians(heading)
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])

    def place(d):
        cx, cy, yaw = d.pop("_lane")
        p = R @ np.array([cx, cy])
        d["center"] = [round(float(p[0]), 3), round(float(p[1]), 3)]
        d["yaw_deg"] = round(float((np.degrees(yaw) + heading + 180.0) % 360.0 - 180.0), 3)
        return d

    doc["route"] = [[round(float(q[0]), 3), round(float(q[1]), 3)] for q in (R @ np.array(route).T).T]
    out = []
    for c in containers:
        out.append(_ordered(place(c)))
    if not stacks:
        stacked = []
    for b, top in stacked:
        shift = top.pop("_shift", None)
        if shift is not None:
            yaw = np.radians(b["yaw_deg"])
            top["center"] = [round(float(b["center"][0] + shift * np.cos(yaw)), 3),
                             round(float(b["center"][1] + shift * np.sin(yaw)), 3)]
        out.append(_ordered(top))
    doc["containers"] = out
    doc["occluders"] = [_ordered(place(o)) for o in occluders]
    layout["stacked"] = len(stacked)
    doc["_layout"] = layout  # what was drawn (rows per side of the lane); not a scene field
    parse_scene(doc, f"random:{seed}")  # the draw is a valid scene (no overlaps, the route clear)
    return doc


_KEY_ORDER = ("id", "type", "on", "size", "color", "center", "yaw_deg", "code", "tag", "walls", "dirt", "markings")


def _ordered(d: dict) -> dict:
    return {k: d[k] for k in sorted(d, key=lambda k: _KEY_ORDER.index(k) if k in _KEY_ORDER else len(_KEY_ORDER))}


def write_scene_yaml(path, doc: dict) -> None:
    """A scene mapping as a scene file (floats written exactly: it renders the same again)."""
    head = (f"# {doc.get('name', 'scene')}: drawn by `vat simulate --random` (vat.simulate.random_yard);\n"
            f"# `vat simulate THIS_FILE WORKSPACE` renders it again.\n")
    if doc.get("_layout"):
        head += "# layout: " + ", ".join(f"{k} {v}" for k, v in doc["_layout"].items()) + "\n"
    body = yaml.safe_dump({k: v for k, v in doc.items() if not k.startswith("_")}, sort_keys=False,
                          default_flow_style=None, width=120)
    Path(path).write_text(head + body)
