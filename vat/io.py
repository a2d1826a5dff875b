"""Writing artifacts safely: everything goes to a temporary name first, then is renamed,
so an interrupted stage never leaves a half-written file behind."""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path

from .errors import VatError


@contextmanager
def atomic_path(path):
    """Yields a temporary path beside ``path``; renames it to ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextmanager
def atomic_dir(path):
    """Yields a temporary folder beside ``path``; replaces ``path`` with it on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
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
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise VatError(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None


def read_yaml(path, what: str):
    """Parse a YAML file; VatError naming the file when it is missing or malformed."""
    import yaml
    path = Path(path)
    if not path.is_file():
        raise VatError(path, f"{what} not found")
    try:
        return yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise VatError(path, f"not valid YAML ({str(e).splitlines()[0]})") from None


def write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path, obj, indent=1) -> None:
    write_text(path, json.dumps(obj, indent=indent) + "\n")
