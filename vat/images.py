"""Reading images: the one set of file suffixes vat treats as images, the one reader with
a clear error, and the one conversion to 8-bit BGR.  ``vat detect --images``, ``vat tags``
and ``vat read-codes`` see the same files in a folder."""
from __future__ import annotations

import io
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


MAX_PIXELS = 2 ** 27
"""Largest image vat decodes (134 Mpx, 400 MB as BGR): ten times a 1920x1080 ring camera's
frame beyond the largest camera sold today; a header claiming more is a decompression bomb.
Survey images must also match the rig's size (``vat check``)."""
JPEG_SUFFIXES = (".jpg", ".jpeg")


def header_size(path) -> tuple[int, int] | None:
    """(width, height) from an image file's header (nothing decoded), None when it is not an
    image PIL knows; ``path`` may also be an open binary file (the bytes already read)."""
    import warnings

    from PIL import Image, UnidentifiedImageError
    limit = Image.MAX_IMAGE_PIXELS
    try:
        Image.MAX_IMAGE_PIXELS = None  # only the header is read: a bomb's claimed size is just a number here
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            with Image.open(path) as im:
                return im.size
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError):
        return None
    finally:
        Image.MAX_IMAGE_PIXELS = limit
JPEG_TAIL = 64 * 1024  # where a whole JPEG's end-of-image marker must lie (some cameras append a little data)


def read_image(path, flags=cv2.IMREAD_COLOR, where: str | None = None) -> np.ndarray:
    """Decode an image file, with a VatError naming the file (and ``where``, e.g. frame and
    camera) when it is missing, a folder, not an image, or truncated.  OpenCV decodes a
    JPEG cut short without complaint (grey below the cut), so a JPEG must hold its
    end-of-image marker (FF D9) near its end."""
    path = Path(path)
    at = f" ({where})" if where else ""
    if path.is_dir():
        raise VatError(path, f"is a folder, not an image{at}")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise VatError(path, f"image not found{at}") from None
    except OSError as e:
        raise VatError(path, f"cannot be read ({e.strerror or e}){at}") from None
    if path.suffix.lower() in JPEG_SUFFIXES and data[:2] == b"\xff\xd8" and b"\xff\xd9" not in data[-JPEG_TAIL:]:
        raise VatError(path, f"truncated JPEG (no end-of-image marker): the file was cut short{at}")
    size = header_size(io.BytesIO(data))
    if size and size[0] * size[1] > MAX_PIXELS:
        raise VatError(path, f"claims {size[0]}x{size[1]} pixels, more than vat decodes ({MAX_PIXELS / 1e6:.0f} Mpx): "
                             f"a corrupt or hostile file{at}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if img is None or img.size == 0:
        raise VatError(path, f"cannot be read as an image (truncated or not an image){at}")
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
