"""MOTChallenge text files: detections, tracks and ground truth, one box per line.

A line is ``frame, id, x, y, w, h, conf, a, b, c`` (MOTChallenge 2D, see
motchallenge.net/instructions): ``frame`` counts from 1, ``id`` is the track (``-1`` in
detection files), ``x, y`` the box's top-left corner and ``w, h`` its size, in pixels.
``conf`` is the detector score in ``det.txt``, the tracker's confidence in results, and in
ground truth a flag: 0 means "ignore this box when scoring".  The last three columns are
world coordinates in MOT15 and ``class, visibility`` in MOT16+ ground truth; CVAT's
"MOT 1.1" export writes exactly that layout (``frame, id, x, y, w, h, not_ignored,
class_id, visibility``, class ids counting from 1 into ``labels.txt``).

In memory a file is a float64 array of shape (N, 10), columns in the order above; files
with 6 to 9 columns are padded with -1, the MOTChallenge "unused" value.
"""
from __future__ import annotations

import io
import math
import re
import zipfile
from pathlib import Path

import numpy as np

from .errors import VatError
from .io import atomic_path

MOT_COLUMNS = ("frame", "id", "x", "y", "w", "h", "conf", "a", "b", "c")
"""Column names of a MOT array; in ground truth ``a, b`` are ``class, visibility``."""
FRAME, ID, X, Y, W, H, CONF, CLASS, VISIBILITY = range(9)

# Commas with optional spaces, or runs of whitespace: what MOTChallenge files, CVAT and
# py-motmetrics' reader accept.  An empty field ("1,,2") stays an empty field and fails.
_SPLIT = re.compile(r"\s*,\s*|\s+")


def _parse_lines(lines, where: str) -> np.ndarray:
    rows = []
    for lineno, line in enumerate(lines, start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        fields = _SPLIT.split(text)
        if not 6 <= len(fields) <= 10:
            raise VatError(f"{where}:{lineno}", f"expected 6 to 10 fields "
                           f"(frame,id,x,y,w,h[,conf,a,b,c]), got {len(fields)}: {text[:80]!r}")
        try:
            values = [float(f) for f in fields]
        except ValueError:
            raise VatError(f"{where}:{lineno}", f"not a number in {text[:80]!r}") from None
        if not all(math.isfinite(v) for v in values[:6]):
            raise VatError(f"{where}:{lineno}", f"frame, id and box must be finite: {text[:80]!r}")
        frame, track_id, _, _, w, h = values[:6]
        if frame != int(frame) or frame < 1:
            raise VatError(f"{where}:{lineno}", f"frame must be an integer >= 1 "
                           f"(MOTChallenge counts frames from 1), got {fields[0]!r}")
        if track_id != int(track_id):
            raise VatError(f"{where}:{lineno}", f"id must be an integer, got {fields[1]!r}")
        if w < 0 or h < 0:
            raise VatError(f"{where}:{lineno}", f"box width and height must be >= 0, got w={w:g}, h={h:g}")
        rows.append(values + [-1.0] * (10 - len(values)))
    if not rows:
        return np.empty((0, 10))
    return np.asarray(rows, dtype=np.float64)


def read_mot(path) -> np.ndarray:
    """Reads a MOTChallenge text file (``det.txt``, ``gt.txt`` or tracker results).

    in:  path to a text file, 6 to 10 comma- (or whitespace-) separated fields per line;
         blank lines and lines starting with ``#`` are skipped.
    out: float64 array (N, 10) ``frame, id, x, y, w, h, conf, a, b, c`` in file order,
         frames from 1, boxes in pixels; missing trailing columns are -1.
    Raises VatError naming the file and line for a malformed line.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise VatError(path, "MOT file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise VatError(path, f"cannot read MOT file ({e})") from None
    return _parse_lines(text.splitlines(), str(path))


def _fmt(v: float) -> str:
    # -1 and flags stay short; scores and visibilities keep six digits.
    return str(int(v)) if v == int(v) else f"{v:.6g}"


def write_mot(path, rows) -> None:
    """Writes boxes as a MOTChallenge text file, atomically (temp file, then rename).

    in:  path; rows array-like (N, 6..10) ``frame, id, x, y, w, h[, conf, a, b, c]``
         (frames from 1, pixels); missing columns are written as -1.
    out: the file, one line per row in the given order, 10 comma-separated fields.
    """
    rows = np.asarray(rows, dtype=np.float64)
    if rows.size == 0:
        rows = rows.reshape(0, 10)
    if rows.ndim != 2 or not 6 <= rows.shape[1] <= 10:
        raise ValueError(f"write_mot: rows must have shape (N, 6..10), got {rows.shape}")
    if rows.shape[1] < 10:
        rows = np.hstack([rows, -np.ones((len(rows), 10 - rows.shape[1]))])
    if np.any(rows[:, :2] != np.round(rows[:, :2])):
        raise ValueError("write_mot: frame and id columns must hold integers")
    lines = []
    for r in rows:
        lines.append(f"{int(r[0])},{int(r[1])},"
                     + ",".join(f"{v:.3f}" for v in r[2:6]) + ","
                     + ",".join(_fmt(v) for v in r[6:]))
    with atomic_path(path) as tmp:
        tmp.write_text("".join(line + "\n" for line in lines))


def read_cvat_mot(path, label: str | None = None) -> tuple[np.ndarray, list[str]]:
    """Reads ground-truth tracks exported from CVAT as "MOT 1.1".

    in:  path to the export: the ``.zip`` CVAT downloads (``gt/gt.txt`` and
         ``gt/labels.txt`` inside), a folder holding ``gt/gt.txt`` or ``gt.txt``, or the
         ``gt.txt`` file itself; ``labels.txt`` beside ``gt.txt`` is optional.
         label: keep only boxes of this label name (needs ``labels.txt``); None keeps all.
    out: (rows, labels): rows as ``read_mot`` gives them (``conf`` is CVAT's "not ignored"
         flag, ``a`` the class id counting from 1 into labels, ``b`` the visibility), and
         the label names in ``labels.txt`` order (empty when there is none).
    """
    path = Path(path)
    if path.suffix.lower() == ".zip" and path.is_file():
        try:
            with zipfile.ZipFile(path) as zf:
                names = [n for n in zf.namelist() if n.rsplit("/", 1)[-1] == "gt.txt"]
                if len(names) != 1:
                    raise VatError(path, f"expected one gt.txt in the CVAT MOT export, found {len(names)}")
                gt_name = names[0]
                where = f"{path}!{gt_name}"
                text = zf.read(gt_name).decode("utf-8")
                labels_name = gt_name[: -len("gt.txt")] + "labels.txt"
                labels_text = (zf.read(labels_name).decode("utf-8")
                               if labels_name in zf.namelist() else None)
        except zipfile.BadZipFile:
            raise VatError(path, "not a valid zip file") from None
        except UnicodeDecodeError:
            raise VatError(path, "gt.txt or labels.txt is not UTF-8 text") from None
        rows = _parse_lines(io.StringIO(text), where)
    else:
        gt = path
        if path.is_dir():
            gt = next((p for p in (path / "gt" / "gt.txt", path / "gt.txt") if p.is_file()), None)
            if gt is None:
                raise VatError(path, "no gt/gt.txt or gt.txt in this folder (CVAT MOT 1.1 export)")
        rows = read_mot(gt)
        labels_path = gt.parent / "labels.txt"
        labels_text = labels_path.read_text() if labels_path.is_file() else None
        where = str(gt)
    labels = [s.strip() for s in labels_text.splitlines() if s.strip()] if labels_text else []

    classes = rows[:, CLASS]
    if labels:
        bad = (classes != -1) & ((classes < 1) | (classes > len(labels)))
        if bad.any():
            raise VatError(where, f"class id {classes[bad][0]:g} is outside labels.txt "
                           f"(1..{len(labels)})")
    if label is not None:
        if label not in labels:
            raise VatError(where, f"label {label!r} not in labels.txt ({', '.join(labels) or 'none'})")
        rows = rows[classes == labels.index(label) + 1]
    return rows, labels
