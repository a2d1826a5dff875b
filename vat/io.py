"""Writing artifacts safely: everything goes to a temporary name first, then is renamed,
so an interrupted stage never leaves a half-written file behind.  Also the point-cloud PLY
format that ``reconstruct`` writes and ``model`` and ``inventory`` read."""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .errors import VatError


def _read_umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()  # once, at import: os.umask can only be read by setting it


def _make_parent(path: Path) -> None:
    """The folder ``path`` goes in; a file standing where a folder must go is the user's:
    VatError naming it, nothing moved."""
    for p in [path.parent, *path.parent.parents]:
        if p.exists():
            if not p.is_dir():
                raise VatError(p, f"is a file where vat needs a folder (to write {path}): move it away")
            break
    path.parent.mkdir(parents=True, exist_ok=True)


@contextmanager
def atomic_path(path):
    """Yields a temporary path beside ``path``; renames it to ``path`` on success.  The file
    gets the usual mode (0666 less the umask), not the temporary file's 0600, so colleagues'
    tools can read a workspace."""
    path = Path(path)
    _make_parent(path)
    if path.is_dir():
        raise VatError(path, "is a folder where vat writes a file: move it away")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextmanager
def atomic_dir(path):
    """Yields a temporary folder beside ``path``; replaces ``path`` with it on success."""
    path = Path(path)
    _make_parent(path)
    if path.exists() and not path.is_dir():
        raise VatError(path, "is a file where vat writes a folder: move it away (vat leaves it as it is)")
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_UMASK)
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            if old.exists():
                shutil.rmtree(old)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def read_json(path, what: str):
    """Parse a JSON file; VatError naming the file when it is missing or malformed."""
    path = Path(path)
    if not path.is_file():
        raise VatError(path, f"{what} not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise VatError(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    except UnicodeDecodeError as e:
        raise VatError(path, f"not UTF-8 text (byte {e.start}): not a JSON file vat wrote") from None


def read_yaml(path, what: str):
    """Parse a YAML file; VatError naming the file when it is missing or malformed."""
    import yaml
    path = Path(path)
    if not path.is_file():
        raise VatError(path, f"{what} not found")
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8-sig"))
    except yaml.YAMLError as e:
        raise VatError(path, f"not valid YAML ({str(e).splitlines()[0]})") from None
    except UnicodeDecodeError as e:
        raise VatError(path, f"not UTF-8 text (byte {e.start}): save it as UTF-8") from None


def write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path, obj, indent=1) -> None:
    write_text(path, json.dumps(obj, indent=indent) + "\n")


# One vertex of a cloud PLY: position (m, the survey's vision frame), colour, the COLMAP
# point3D_id, its mean reprojection error (px) and how many tracks observed it.
_CLOUD_DTYPE = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("r", "u1"), ("g", "u1"), ("b", "u1"),
                         ("id", "<i4"), ("e", "<f4"), ("n", "<i4")])


def write_cloud_ply(path, xyz, rgb, ids, err, ntr) -> None:
    """Writes a binary little-endian PLY (x y z double, red green blue uchar, point3D_id
    int, error float, n_tracks int); ``xyz`` (N, 3), ``rgb`` (N, 3), the rest (N,)."""
    n = len(xyz)
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {n}\n"
              "property double x\nproperty double y\nproperty double z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\n"
              "property int point3D_id\nproperty float error\nproperty int n_tracks\nend_header\n")
    a = np.empty(n, _CLOUD_DTYPE)
    if n:
        a["x"], a["y"], a["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        a["r"], a["g"], a["b"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        a["id"], a["e"], a["n"] = ids, err, ntr
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(a.tobytes())


def read_cloud_ply(path) -> dict:
    """Reads a cloud written by reconstruct: {'xyz', 'rgb', 'point3D_id', 'error', 'n_tracks'}."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    n = int([l for l in data[:end].decode().splitlines() if l.startswith("element vertex")][0].split()[-1])
    a = np.frombuffer(data[end:end + n * _CLOUD_DTYPE.itemsize], _CLOUD_DTYPE)
    return {"xyz": np.stack([a["x"], a["y"], a["z"]], 1), "rgb": np.stack([a["r"], a["g"], a["b"]], 1),
            "point3D_id": a["id"].astype(int), "error": a["e"].astype(float), "n_tracks": a["n"].astype(int)}
