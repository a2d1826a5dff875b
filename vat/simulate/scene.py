"""The simulator's scene file (YAML): the yard, the weather, the robot's route.

::

    name: thesis_sunny
    seed: 7
    weather: sunny              # sunny | overcast | rain
    ground: asphalt             # asphalt | concrete
    sun: {azimuth_deg: 210, elevation_deg: 38}      # optional; vision frame, azimuth from +x
    image_scale: 1.0            # 1.0 = 1920x1080 (0.5 = 960x540, 0.6667 = 1280x720); tests use smaller
    cameras:                    # optional: other ring-camera intrinsics, per camera, at 1920x1080
      c0: [fx, fy, cx, cy, k1, k2, k3, k4]   # (scaled by image_scale); cameras left out keep
                                # the Spot CAM+ values (vat.simulate.route)
    capture: {fps: 1.7, drop_prob: 0.1, image_drop_prob: 0.0}
    robot: {speed: 0.8, yaw_rate_deg: 30}
    route: [[0, 0], [26, 0], [26, -8]]             # waypoints (m); turns in place at each
    vision_frame: {x: 0, y: 0, yaw_deg: 0}   # where the robot's vision frame starts, in the yard:
                                # another survey may start elsewhere (poses and truth are in it)
    noise:                      # errors the survey carries (truth/ keeps the exact values)
      position_sigma: 0.0       # m, white noise on T_vision_body
      drift_per_m: 0.0          # m of random-walk position drift per metre walked
      yaw_drift_deg_per_m: 0.0
      calib_focal_rel: 0.0      # relative error of fx, fy
      calib_rot_deg: 0.0        # error of each T_body_camera rotation
    containers:
      - id: B1
        size: 20ft              # 20ft | 40ft | 40ft_hc
        color: blue             # a name or [r, g, b] 0..255
        center: [7.0, 5.5]      # centre of the footprint (m)
        yaw_deg: 0              # direction of the long axis
        code: MSKU1234565       # ISO 6346, check digit required (or 10 characters, completed)
        tag: {id: 1, face: right, height: 1.4, offset: 0.0}   # face: left|right|door|front
        # The look (optional; the defaults are the bundled scenes' look):
        walls: corrugated       # corrugated | plain (flat panels, frame rails only)
        dirt: 1.0               # weathering: 0 clean .. 3 heavy (fading, streaks, rust, scratches)
        markings:
          size_code: true       # the size-type code under the owner code: true (22G1, 42G1,
                                # 45G1 by size), false (none painted) or a code ("22R1")
          position: door_top    # the side code: door_top | front_top | centre_top | door_middle
          font: duplex          # simplex | duplex | complex | triplex | italic (Hershey fonts)
          height: 0.28          # m, the side code's letter height (door code: 0.13/0.28 of it)
          door_code: true       # the code on the right door as well
          owner_mark: true      # the large "XXX LINES" mark mid-side
      - id: B1S
        on: B1                  # a stack: stands on B1's roof (centre and yaw default to B1's)
        size: 20ft
    occluders:
      - {type: car, center: [9, -3.8], yaw_deg: 0, color: silver}
      - {type: pallet, center: [...]}      # car | pallet | scaffolding | box
      - {type: box, center: [...], size: [l, w, h], color: ...}

A scene override (the same yard later: ``vat simulate week2.yaml WS``)::

    base: thesis_sunny.yaml     # relative to this file
    move: {B1: {center: [5.0, 8.8]}}
    remove: [G1]
    add: [{id: N1, size: 20ft, color: green, center: [14.0, -7.0], code: ...}]
    route: [...]                # any top-level field may be replaced

``vat simulate --random SEED WS`` draws a whole yard from a seed (:mod:`vat.simulate.random_yard`)
and writes it to ``WS/truth/scene.yaml`` in this format.

Container local frame: x along the length (``front`` end at +x, ``door`` end at -x),
y across (``left`` side at +y, ``right`` at -y), z up from the ground.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import iso6346
from ..errors import VatError
from ..io import read_yaml
from ..iso6346 import SIZE_CLASSES

# The sizes the simulator builds: ISO 668 external (length, width, height), metres, from
# vat.iso6346's table.
# (tools/train_detector.py draws from these three with fixed probabilities: keep them.)
CONTAINER_SIZES = {k: SIZE_CLASSES[k] for k in ("20ft", "40ft", "40ft_hc")}
# ISO 6346 size-type codes painted under the container code.
SIZE_TYPE_CODES = {"20ft": "22G1", "40ft": "42G1", "40ft_hc": "45G1"}
# The size code (length, height characters) a painted size-type code must start with.
SIZE_CODE_PREFIXES = {"20ft": ("20", "22"), "40ft": ("40", "42"), "40ft_hc": ("45",)}

COLORS = {
    "blue": (28, 70, 140), "red": (150, 35, 30), "grey": (120, 124, 126), "gray": (120, 124, 126),
    "yellow": (210, 165, 30), "green": (40, 105, 60), "orange": (200, 90, 25), "white": (215, 215, 210),
    "brown": (105, 60, 35), "maroon": (100, 25, 30), "teal": (25, 110, 115), "silver": (165, 168, 172),
    "black": (30, 30, 32), "darkblue": (20, 40, 90),
}
WEATHERS = ("sunny", "overcast", "rain")
GROUNDS = ("asphalt", "concrete")
FACES = ("left", "right", "door", "front")
OCCLUDER_TYPES = ("car", "pallet", "scaffolding", "box")
WALLS = ("corrugated", "plain")
CODE_POSITIONS = ("door_top", "front_top", "centre_top", "door_middle")
FONTS = ("simplex", "duplex", "complex", "triplex", "italic")
CODE_HEIGHT = 0.28  # m, the side code's letter height (the bundled scenes' look)
TAG_SIZE = 0.167  # m, the black square's edge (thesis)


@dataclass
class TagSpec:
    id: int
    face: str
    height: float
    offset: float = 0.0
    size: float = TAG_SIZE


@dataclass
class Markings:
    """How a container's code is painted; the defaults are the bundled scenes' look."""
    size_code: str | None = "default"  # "default": SIZE_TYPE_CODES of the size; None: not painted
    position: str = "door_top"
    font: str = "duplex"
    height: float = CODE_HEIGHT  # m
    door_code: bool = True
    owner_mark: bool = True


@dataclass
class ContainerSpec:
    id: str
    size_class: str
    color: tuple
    center: tuple
    yaw: float  # radians
    code: str | None = None
    tag: TagSpec | None = None
    z0: float = 0.0  # m, height of the container's floor (0 on the ground; a stack's upper boxes higher)
    walls: str = "corrugated"
    dirt: float = 1.0
    markings: Markings = field(default_factory=Markings)
    on: str | None = None  # the container this one stands on

    @property
    def size_type_code(self) -> str | None:
        """The size-type code painted on it (None: none painted)."""
        m = self.markings.size_code
        return SIZE_TYPE_CODES[self.size_class] if m == "default" else m

    @property
    def size(self):
        return CONTAINER_SIZES[self.size_class]


@dataclass
class OccluderSpec:
    type: str
    center: tuple
    yaw: float
    color: tuple
    size: tuple | None = None


@dataclass
class Scene:
    name: str
    seed: int
    weather: str
    ground: str
    sun_azimuth: float  # radians
    sun_elevation: float
    image_scale: float
    fps: float
    drop_prob: float
    image_drop_prob: float
    speed: float
    yaw_rate: float  # rad/s
    route: np.ndarray  # (K, 2)
    containers: list[ContainerSpec]
    occluders: list[OccluderSpec] = field(default_factory=list)
    noise: dict = field(default_factory=dict)
    source: str = ""
    vision_frame: tuple = (0.0, 0.0, 0.0)  # (x, y, yaw rad) of the survey's vision origin in the yard
    changes: list = field(default_factory=list)  # true changes from a base scene (overrides)
    intrinsics: dict = field(default_factory=dict)  # camera -> (fx, fy, cx, cy, k1..k4) at 1920x1080


NOISE_KEYS = {"position_sigma": 0.0, "drift_per_m": 0.0, "yaw_drift_deg_per_m": 0.0,
              "calib_focal_rel": 0.0, "calib_rot_deg": 0.0}


def _num(where, d, key, default=None, lo=None, hi=None):
    if key not in d:
        if default is None:
            raise VatError(where, f"field '{key}' is required")
        return default
    try:
        v = float(d[key])
    except (TypeError, ValueError):
        raise VatError(where, f"field '{key}' must be a number, got {d[key]!r}") from None
    if not np.isfinite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
        raise VatError(where, f"field '{key}' = {v} is out of range [{lo}, {hi}]")
    return v


def _xy(where, d, key):
    v = d.get(key)
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise VatError(where, f"field '{key}' must be [x, y] in metres, got {v!r}")
    try:
        out = (float(v[0]), float(v[1]))
    except (TypeError, ValueError):
        raise VatError(where, f"field '{key}' must be numbers, got {v!r}") from None
    if not all(np.isfinite(out)):
        raise VatError(where, f"field '{key}' is not finite")
    return out


def _color(where, v):
    if isinstance(v, str):
        if v.lower() not in COLORS:
            raise VatError(where, f"field 'color': unknown colour {v!r} (known: {', '.join(sorted(COLORS))})")
        return COLORS[v.lower()]
    if isinstance(v, (list, tuple)) and len(v) == 3 and all(isinstance(c, (int, float)) and 0 <= c <= 255 for c in v):
        return tuple(float(c) for c in v)
    raise VatError(where, f"field 'color' must be a name or [r, g, b] 0..255, got {v!r}")


def _footprint(c: ContainerSpec) -> np.ndarray:
    L, W, _ = c.size
    ca, sa = np.cos(c.yaw), np.sin(c.yaw)
    local = np.array([[-L / 2, -W / 2], [L / 2, -W / 2], [L / 2, W / 2], [-L / 2, W / 2]])
    return local @ np.array([[ca, sa], [-sa, ca]]) + c.center


def _rectangles_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex quadrilaterals."""
    for poly in (a, b):
        for k in range(4):
            e = poly[(k + 1) % 4] - poly[k]
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() <= pb.min() + 1e-9 or pb.max() <= pa.min() + 1e-9:
                return False
    return True


def _check_layout(where, containers, route):
    """Containers may stand as close as real ones do, but not inside each other, and the
    robot's route must not walk through one."""
    fps = [_footprint(c) for c in containers]
    for i in range(len(fps)):
        for j in range(i + 1, len(fps)):
            a, b = containers[i], containers[j]
            apart_in_height = a.z0 >= b.z0 + b.size[2] - 1e-6 or b.z0 >= a.z0 + a.size[2] - 1e-6
            if not apart_in_height and _rectangles_overlap(fps[i], fps[j]):
                raise VatError(where, f"containers {containers[i].id} and {containers[j].id} overlap")
    for c, fp in zip(containers, fps):
        for k in range(len(route) - 1):
            seg = np.array([route[k] + (route[k + 1] - route[k]) * t for t in np.linspace(0, 1, 200)])
            ca, sa = np.cos(c.yaw), np.sin(c.yaw)
            d = seg - c.center
            u, v = d @ np.array([ca, sa]), d @ np.array([-sa, ca])
            if np.any((np.abs(u) < c.size[0] / 2 + 0.4) & (np.abs(v) < c.size[1] / 2 + 0.4)):
                raise VatError(where, f"the route's segment {k + 1} runs through container {c.id}")


def _vision_frame(where, v):
    if v is None:
        return (0.0, 0.0, 0.0)
    if not isinstance(v, dict):
        raise VatError(where, "field 'vision_frame' must be {x, y, yaw_deg}")
    return (_num(f"{where}: vision_frame", v, "x", 0.0), _num(f"{where}: vision_frame", v, "y", 0.0),
            np.radians(_num(f"{where}: vision_frame", v, "yaw_deg", 0.0)))


def _bool(where, d, key, default):
    v = d.get(key, default)
    if not isinstance(v, bool):
        raise VatError(where, f"field '{key}' must be true or false, got {v!r}")
    return v


def _choice(where, d, key, default, allowed):
    v = d.get(key, default)
    if v not in allowed:
        raise VatError(where, f"field '{key}': {v!r} is not one of {', '.join(allowed)}")
    return v


def _markings(where, m, size_class) -> Markings:
    if m is None:
        return Markings()
    if not isinstance(m, dict):
        raise VatError(where, "field 'markings' must be a mapping")
    known = {"size_code", "position", "font", "height", "door_code", "owner_mark"}
    for k in m:
        if k not in known:
            raise VatError(f"{where}: markings", f"unknown field '{k}' (known: {', '.join(sorted(known))})")
    w = f"{where}: markings"
    sc = m.get("size_code", True)
    if sc is True:
        sc = "default"
    elif sc is False or sc is None:
        sc = None
    else:
        sc = str(sc).upper()
        if not re.fullmatch(r"[24L][0245][A-Z][0-9]", sc) or sc[:2] not in SIZE_CODE_PREFIXES[size_class]:
            raise VatError(w, f"field 'size_code': {sc!r} is not an ISO 6346 size-type code of a {size_class} "
                              f"container (it starts {' or '.join(SIZE_CODE_PREFIXES[size_class])})")
    return Markings(sc, _choice(w, m, "position", "door_top", CODE_POSITIONS), _choice(w, m, "font", "duplex", FONTS),
                    _num(w, m, "height", CODE_HEIGHT, lo=0.08, hi=0.5), _bool(w, m, "door_code", True),
                    _bool(w, m, "owner_mark", True))


def _intrinsics(where, doc) -> dict:
    """``cameras: {c0: [fx, fy, cx, cy, k1, k2, k3, k4], ...}`` at 1920x1080."""
    from ..survey import CAMERA_NAMES
    v = doc.get("cameras")
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise VatError(where, "field 'cameras' must map camera names (c0..c4) to [fx, fy, cx, cy, k1, k2, k3, k4]")
    out = {}
    for name, p in v.items():
        w = f"{where}: cameras.{name}"
        if name not in CAMERA_NAMES:
            raise VatError(w, f"unknown camera (the ring has {', '.join(CAMERA_NAMES)})")
        try:
            vals = tuple(float(x) for x in p)
        except (TypeError, ValueError):
            vals = ()
        if len(vals) != 8 or not all(np.isfinite(vals)):
            raise VatError(w, f"must be [fx, fy, cx, cy, k1, k2, k3, k4] (numbers, 1920x1080), got {p!r}")
        if not (200 <= vals[0] <= 2000 and 200 <= vals[1] <= 2000 and 0 < vals[2] < 1920 and 0 < vals[3] < 1080):
            raise VatError(w, "fx, fy must lie in 200..2000 px and cx, cy inside the 1920x1080 image")
        out[name] = vals
    return out


def load_scene(path) -> Scene:
    return parse_scene(load_scene_doc(path), str(path))


def load_scene_doc(path) -> dict:
    path = Path(path)
    doc = read_yaml(path, "scene file")
    if not isinstance(doc, dict):
        raise VatError(path, "a scene must be a YAML mapping")
    if "base" in doc:
        doc = apply_changes(load_scene_doc(path.parent / doc["base"]), doc, str(path))
    return doc


def apply_changes(base: dict, override: dict, where: str) -> dict:
    """A scene override: the same yard a week later.  ``base`` (a scene file, relative to
    the override) with containers ``move``d (id -> new centre/yaw), ``remove``d (ids) and
    ``add``ed (container entries), and any top-level field replaced (route, weather, seed,
    vision_frame, ...).  The true changes are written to ``truth/changes.json``."""
    import copy
    doc = copy.deepcopy(base)
    by_id = {str(c.get("id")): c for c in doc.get("containers") or []}
    changes = []
    for cid in override.get("remove") or []:
        if str(cid) not in by_id:
            raise VatError(f"{where}: remove", f"no container {cid} in the base scene")
        doc["containers"].remove(by_id.pop(str(cid)))
        changes.append({"change": "missing", "id": str(cid)})
    for cid, mv in (override.get("move") or {}).items():
        if str(cid) not in by_id:
            raise VatError(f"{where}: move", f"no container {cid} in the base scene")
        if not isinstance(mv, dict) or not ({"center", "yaw_deg"} & set(mv)):
            raise VatError(f"{where}: move.{cid}", "give a new 'center' and/or 'yaw_deg'")
        c = by_id[str(cid)]
        old = (list(c["center"]), float(c.get("yaw_deg", 0.0)))
        c.update({k: mv[k] for k in ("center", "yaw_deg") if k in mv})
        changes.append({"change": "moved", "id": str(cid), "from": old[0], "to": list(c["center"]),
                        "yaw_from_deg": old[1], "yaw_to_deg": float(c.get("yaw_deg", 0.0))})
    for c in override.get("add") or []:
        doc.setdefault("containers", []).append(c)
        changes.append({"change": "new", "id": str(c.get("id"))})
    for k, v in override.items():
        if k not in ("base", "move", "remove", "add"):
            doc[k] = v
    doc["_changes"] = changes
    return doc


def parse_scene(doc: dict, where: str = "scene") -> Scene:
    weather = doc.get("weather", "sunny")
    if weather not in WEATHERS:
        raise VatError(where, f"field 'weather': {weather!r} is not one of {', '.join(WEATHERS)}")
    ground = doc.get("ground", "asphalt")
    if ground not in GROUNDS:
        raise VatError(where, f"field 'ground': {ground!r} is not one of {', '.join(GROUNDS)}")
    sun = doc.get("sun") or {}
    cap = doc.get("capture") or {}
    robot = doc.get("robot") or {}
    route = doc.get("route")
    if not isinstance(route, list) or len(route) < 2:
        raise VatError(where, "field 'route' must list at least two [x, y] waypoints")
    pts = []
    for i, p in enumerate(route):
        pts.append(_xy(f"{where}: route[{i}]", {"p": p}, "p"))
    pts = np.array(pts)
    if np.any(np.linalg.norm(np.diff(pts, axis=0), axis=1) < 1e-6):
        raise VatError(f"{where}: route", "two consecutive waypoints are the same")
    noise_doc = doc.get("noise") or {}
    for k in noise_doc:
        if k not in NOISE_KEYS:
            raise VatError(f"{where}: noise", f"unknown field '{k}' (known: {', '.join(NOISE_KEYS)})")
    noise = {k: _num(f"{where}: noise", noise_doc, k, v, lo=0.0) for k, v in NOISE_KEYS.items()}

    containers = []
    seen = set()
    for i, c in enumerate(doc.get("containers") or []):
        w = f"{where}: containers[{i}]"
        if not isinstance(c, dict):
            raise VatError(w, "must be a mapping")
        cid = str(c.get("id", f"C{i + 1}"))
        if cid in seen:
            raise VatError(w, f"field 'id': {cid} is used twice")
        seen.add(cid)
        w = f"{where}: container {cid}"
        size = c.get("size", "20ft")
        if size not in CONTAINER_SIZES:
            raise VatError(w, f"field 'size': {size!r} is not one of {', '.join(CONTAINER_SIZES)}")
        code = c.get("code")
        if code is not None:
            code = str(code).replace(" ", "").upper()
            if len(code) == 10:
                try:
                    code = iso6346.complete(code)
                except ValueError:
                    raise VatError(w, f"field 'code': {code!r} is not an ISO 6346 code") from None
            if not iso6346.is_valid(code):
                raise VatError(w, f"field 'code': {code!r} is not a valid ISO 6346 code (check digit)")
        tag = None
        if c.get("tag") is not None:
            t = c["tag"]
            if not isinstance(t, dict) or "id" not in t:
                raise VatError(w, "field 'tag' must be a mapping with at least 'id'")
            face = t.get("face", "right")
            if face not in FACES:
                raise VatError(w, f"field 'tag.face': {face!r} is not one of {', '.join(FACES)}")
            tid = int(t["id"])
            if not 0 <= tid < 587:
                raise VatError(w, f"field 'tag.id': {tid} is outside tag36h11's 0..586")
            H = CONTAINER_SIZES[size][2]
            tag = TagSpec(tid, face, _num(w, t, "height", 1.4, lo=0.15, hi=H - 0.15), _num(w, t, "offset", 0.0),
                          _num(w, t, "size", TAG_SIZE, lo=0.02, hi=1.0))
        z0, below = 0.0, None
        if c.get("on") is not None:
            below = next((b for b in containers if b.id == str(c["on"])), None)
            if below is None:
                raise VatError(w, f"field 'on': no container {c['on']} listed before this one")
            z0 = below.z0 + below.size[2]
        center = _xy(w, c, "center") if below is None or "center" in c else below.center
        yaw = np.radians(_num(w, c, "yaw_deg", 0.0)) if below is None or "yaw_deg" in c else below.yaw
        containers.append(ContainerSpec(cid, size, _color(w, c.get("color", "blue")), center, yaw, code, tag, z0,
                                        _choice(w, c, "walls", "corrugated", WALLS),
                                        _num(w, c, "dirt", 1.0, lo=0.0, hi=3.0),
                                        _markings(w, c.get("markings"), size), below.id if below else None))
    if not containers:
        raise VatError(where, "field 'containers' must list at least one container")
    _check_layout(where, containers, pts)
    tag_ids = [c.tag.id for c in containers if c.tag]
    if len(tag_ids) != len(set(tag_ids)):
        raise VatError(where, "two containers carry the same tag ID")

    occluders = []
    for i, o in enumerate(doc.get("occluders") or []):
        w = f"{where}: occluders[{i}]"
        typ = o.get("type") if isinstance(o, dict) else None
        if typ not in OCCLUDER_TYPES:
            raise VatError(w, f"field 'type': {typ!r} is not one of {', '.join(OCCLUDER_TYPES)}")
        size = None
        if typ == "box":
            s = o.get("size")
            if not isinstance(s, (list, tuple)) or len(s) != 3 or not all(float(v) > 0 for v in s):
                raise VatError(w, "field 'size' must be [length, width, height] > 0 for a box")
            size = tuple(float(v) for v in s)
        default_color = {"car": "silver", "pallet": "brown", "scaffolding": "silver", "box": "grey"}[typ]
        occluders.append(OccluderSpec(typ, _xy(w, o, "center"), np.radians(_num(w, o, "yaw_deg", 0.0)),
                                      _color(w, o.get("color", default_color)), size))

    return Scene(
        name=str(doc.get("name", Path(where).stem)),
        seed=int(doc.get("seed", 0)),
        weather=weather,
        ground=ground,
        sun_azimuth=np.radians(_num(f"{where}: sun", sun, "azimuth_deg", 210.0)),
        sun_elevation=np.radians(_num(f"{where}: sun", sun, "elevation_deg", 38.0, lo=1.0, hi=90.0)),
        image_scale=_num(where, doc, "image_scale", 1.0, lo=0.05, hi=2.0),
        fps=_num(f"{where}: capture", cap, "fps", 1.7, lo=0.01, hi=30.0),
        drop_prob=_num(f"{where}: capture", cap, "drop_prob", 0.1, lo=0.0, hi=0.9),
        image_drop_prob=_num(f"{where}: capture", cap, "image_drop_prob", 0.0, lo=0.0, hi=0.9),
        speed=_num(f"{where}: robot", robot, "speed", 0.8, lo=0.05, hi=3.0),
        yaw_rate=np.radians(_num(f"{where}: robot", robot, "yaw_rate_deg", 30.0, lo=1.0, hi=180.0)),
        route=pts,
        containers=containers,
        occluders=occluders,
        noise=noise,
        source=where,
        vision_frame=_vision_frame(where, doc.get("vision_frame")),
        changes=list(doc.get("_changes") or []),
        intrinsics=_intrinsics(where, doc),
    )
