"""What the robot-data importers share: a TF buffer with interpolation, grouping the ring
cameras' images into capture frames, and writing a whole workspace atomically.

Capture frames: the images of all cameras, sorted by time stamp, are taken in order; an
image joins the current frame while it lies at most ``max_skew`` seconds (default
:data:`MAX_SKEW_S`, 0.05 s) after the frame's first image and its camera has no image in
the frame yet, else it starts a new frame.  A frame's time is the lower median of its
images' stamps (a real stamp, robust to one late or early camera); its body pose is the
pose at that time.
"""
from __future__ import annotations

import bisect
import os
import shutil
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import VatError
from ..geometry import T_from_quat_t, invert_T, make_T, quat_to_rotmat, rotmat_to_quat

MAX_SKEW_S = 0.05  # images this close in time (s) are one capture frame
TF_MAX_GAP_S = 1.0  # a dynamic TF edge is not interpolated across a gap longer than this (s)
# The Spot body cameras in vat's ring order c0..c4 (the Spot ROS 2 driver's camera names).
SPOT_BODY_CAMERAS = ("left", "frontleft", "frontright", "right", "back")


# ----------------------------------------------------------------------------- TF


def slerp(q0, q1, u: float) -> np.ndarray:
    """Spherical linear interpolation of unit quaternions (w, x, y, z), u in [0, 1]."""
    q0 = np.asarray(q0, float)
    q1 = np.asarray(q1, float)
    d = float(np.dot(q0, q1))
    if d < 0:  # the shorter way round
        q1, d = -q1, -d
    if d > 1 - 1e-12:
        q = q0 + u * (q1 - q0)
    else:
        th = np.arccos(min(d, 1.0))
        q = (np.sin((1 - u) * th) * q0 + np.sin(u * th) * q1) / np.sin(th)
    return q / np.linalg.norm(q)


@dataclass
class _Edge:
    parent: str
    child: str
    static: bool = False
    stamps: list = field(default_factory=list)  # ns, sorted
    quats: list = field(default_factory=list)  # (w, x, y, z)
    trans: list = field(default_factory=list)

    def add(self, stamp_ns: int, q, t) -> None:
        i = bisect.bisect_left(self.stamps, stamp_ns)
        if i < len(self.stamps) and self.stamps[i] == stamp_ns:
            self.quats[i], self.trans[i] = np.asarray(q, float), np.asarray(t, float)
            return
        self.stamps.insert(i, stamp_ns)
        self.quats.insert(i, np.asarray(q, float))
        self.trans.insert(i, np.asarray(t, float))

    def at(self, stamp_ns: int) -> np.ndarray | None:
        """T_parent_child at ``stamp_ns`` (SLERP / linear between the two samples around
        it), None outside the samples or across a gap longer than TF_MAX_GAP_S."""
        if self.static:
            return T_from_quat_t(self.quats[-1], self.trans[-1])
        s = self.stamps
        if not s or stamp_ns < s[0] or stamp_ns > s[-1]:
            return None
        i = bisect.bisect_left(s, stamp_ns)
        if s[i] == stamp_ns:
            return T_from_quat_t(self.quats[i], self.trans[i])
        a, b = i - 1, i
        if (s[b] - s[a]) > TF_MAX_GAP_S * 1e9:
            return None
        u = (stamp_ns - s[a]) / (s[b] - s[a])
        q = slerp(self.quats[a], self.quats[b], u)
        t = (1 - u) * self.trans[a] + u * self.trans[b]
        return T_from_quat_t(q, t)


class TFBuffer:
    """The TF tree of a recording: static and time-stamped edges parent -> child
    (``T_parent_child``), looked up between any two connected frames at any time inside
    the data.  Frame names are kept without a leading '/'; a name asked for without a
    namespace (``body``) also finds a namespaced one (``Spot/body``) when that is the only
    one."""

    def __init__(self):
        self.edges: dict[tuple[str, str], _Edge] = {}
        self._adj: dict[str, set[str]] = {}

    @staticmethod
    def _clean(name: str) -> str:
        return str(name).strip().lstrip("/")

    def add(self, parent: str, child: str, stamp_ns: int, q_wxyz, t, static: bool = False) -> None:
        parent, child = self._clean(parent), self._clean(child)
        if not parent or not child or parent == child:
            return
        e = self.edges.get((parent, child))
        if e is None:
            e = self.edges[(parent, child)] = _Edge(parent, child, static=static)
            self._adj.setdefault(parent, set()).add(child)
            self._adj.setdefault(child, set()).add(parent)
        if static:
            e.static = True
        e.add(int(stamp_ns), q_wxyz, t)

    @property
    def frames(self) -> list[str]:
        return sorted(self._adj)

    def time_range(self) -> tuple[int, int] | None:
        """(first, last) stamp (ns) of the time-stamped edges, None when all are static."""
        st = [s for e in self.edges.values() if not e.static for s in (e.stamps[0], e.stamps[-1])]
        return (min(st), max(st)) if st else None

    def resolve(self, name: str) -> str | None:
        """The frame called ``name`` (exact, else the one frame namespaced ``.../name``);
        None when there is none, or several and none exact (the caller names the problem)."""
        name = self._clean(name)
        if name in self._adj:
            return name
        hits = [f for f in self._adj if f.endswith("/" + name)]
        return hits[0] if len(hits) == 1 else None

    def path(self, a: str, b: str) -> list[str] | None:
        """Frames from a to b through the tree (breadth first), None when not connected."""
        prev = {a: None}
        todo = [a]
        while todo:
            nxt = []
            for f in todo:
                if f == b:
                    out = [b]
                    while prev[out[-1]] is not None:
                        out.append(prev[out[-1]])
                    return out[::-1]
                for g in sorted(self._adj.get(f, ())):
                    if g not in prev:
                        prev[g] = f
                        nxt.append(g)
            todo = nxt
        return None

    def lookup(self, a: str, b: str, stamp_ns: int) -> np.ndarray | None:
        """``T_a_b`` (maps points from frame b into frame a) at ``stamp_ns``; None when an
        edge of the chain has no data at that time or the frames are not connected."""
        chain = self.path(a, b)
        if chain is None:
            return None
        T = np.eye(4)
        for f, g in zip(chain[:-1], chain[1:]):
            if (f, g) in self.edges:
                E = self.edges[(f, g)].at(stamp_ns)
            else:
                E = self.edges[(g, f)].at(stamp_ns)
                E = None if E is None else invert_T(E)
            if E is None:
                return None
            T = T @ E
        return T


def clean_rotation(T) -> np.ndarray:
    """The transform with its rotation re-orthonormalised (quaternion round trip)."""
    return make_T(quat_to_rotmat(rotmat_to_quat(T[:3, :3])), T[:3, 3])


# ---------------------------------------------------------------------- frames


@dataclass
class Shot:
    """One camera image as read from a recording."""
    cam: str  # c0..c4
    stamp_ns: int
    rel: str  # path relative to survey/
    extra: dict = field(default_factory=dict)


def group_shots(shots: list[Shot], max_skew_s: float = MAX_SKEW_S) -> list[tuple[int, dict[str, Shot]]]:
    """Capture frames [(frame stamp ns, {cam: Shot})] in time order (module docstring)."""
    if not max_skew_s >= 0:
        raise VatError("--max-skew", f"must be a number of seconds >= 0, got {max_skew_s}")
    tol = int(round(max_skew_s * 1e9))
    groups: list[dict[str, Shot]] = []
    start = None
    for s in sorted(shots, key=lambda s: (s.stamp_ns, s.cam)):
        if groups and s.stamp_ns - start <= tol and s.cam not in groups[-1]:
            groups[-1][s.cam] = s
        else:
            groups.append({s.cam: s})
            start = s.stamp_ns
    out = []
    for g in groups:
        st = sorted(x.stamp_ns for x in g.values())
        out.append((st[(len(st) - 1) // 2], g))
    return out


# -------------------------------------------------------------------- writing


@contextmanager
def new_workspace(workspace):
    """Yields a temporary folder beside ``workspace``; on success it becomes the
    workspace (one rename), on any error it is removed and nothing is left: not the
    workspace, not a parent folder this made.  A workspace that exists must be empty."""
    ws = Path(workspace)
    if ws.exists() and (not ws.is_dir() or any(ws.iterdir())):
        raise VatError(ws, "already exists and is not empty: an import writes a new workspace")
    made = []
    p = ws.parent
    while not p.exists():
        made.append(p)
        p = p.parent
    ws.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{ws.name}.", suffix=".import.tmp", dir=ws.parent))
    ok = False
    try:
        yield tmp
        if ws.exists():
            ws.rmdir()  # empty, checked above
        os.replace(tmp, ws)
        ok = True
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        if not ok:
            for d in made:  # innermost first
                try:
                    d.rmdir()
                except OSError:
                    break


def write_survey(root: Path, rig: dict, frames: list, meta: dict) -> None:
    """``root/survey``'s rig.yaml, frames.csv and import.json (the source and its time
    stamps), then the survey is loaded back with every check ``vat check`` makes."""
    from ..io import write_json
    from ..survey import CAMERA_NAMES, load_survey, write_frames, write_rig
    survey = root / "survey"
    names = [c for c in CAMERA_NAMES if c in rig]
    write_rig(survey / "rig.yaml", {c: rig[c] for c in names})
    write_frames(survey / "frames.csv", frames, camera_names=names)
    write_json(survey / "import.json", meta)
    load_survey(root)


def remove_unused_images(survey_dir: Path, used: set[str]) -> int:
    """Deletes image files under ``survey_dir/images`` that no frame names; their count."""
    n = 0
    for p in sorted((survey_dir / "images").rglob("*")):
        if p.is_file() and p.relative_to(survey_dir).as_posix() not in used:
            p.unlink()
            n += 1
    return n
