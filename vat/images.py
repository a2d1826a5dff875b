"""Reading images: the one set of file suffixes vat treats as images, the one reader with
a clear error, and the one conversion to 8-bit BGR.  ``vat detect --images``, ``vat tags``
and ``vat read-codes`` see the same files in a folder."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import VatError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def list_images(images_dir) -> list[Path]:
    """The image files directly in a folder, sorted by name; VatError when the folder is
    missing or holds none."""
    d = Path(images_dir)
    if not d.is_dir():
        raise VatError(d, "image folder not found")
    files = sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise VatError(d, f"no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    return files


def read_image(path, flags=cv2.IMREAD_COLOR, where: str | None = None) -> np.ndarray:
    """cv2.imread with a VatError naming the file (and ``where``, e.g. frame and camera)
    when it cannot be decoded."""
    img = cv2.imread(str(path), flags)
    if img is None or img.size == 0:
        raise VatError(path, "cannot be read as an image (missing, truncated or not an image)"
                       + (f" ({where})" if where else ""))
    return img


def as_bgr(img, where="image") -> np.ndarray:
    """An image array as H x W x 3 uint8 BGR (grey, BGRA and 16-bit converted)."""
    if not isinstance(img, np.ndarray) or img.ndim not in (2, 3) or img.size == 0:
        raise VatError(where, "not an image (expected an H x W x 3 array)")
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img / 257).astype(np.uint8)
        else:
            raise VatError(where, f"image pixels are {img.dtype}, expected 8-bit")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.shape[2] == 1:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] != 3:
        raise VatError(where, f"image has {img.shape[2]} channels")
    return img
