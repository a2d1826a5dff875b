"""Strong photometric augmentation: the looks a real Spot CAM+ frame can have that the
renderer's do not (exposure, white balance, contrast, colour, blur, JPEG, sensor noise,
haze, rain).  Geometry is untouched, so boxes stay as they are.  Everything is drawn from
the ``rng`` passed in (numpy Generator): seeded and reproducible."""
from __future__ import annotations

import cv2
import numpy as np


def _haze(img, rng):
    """Blend towards a light grey-blue airlight, more towards the top (far away)."""
    h = img.shape[0]
    air = np.array([rng.uniform(170, 235)] * 3, np.float32) + rng.uniform(-12, 12, 3).astype(np.float32)
    t = rng.uniform(0.1, 0.5)
    ramp = np.linspace(1.0, rng.uniform(0.2, 1.0), h, dtype=np.float32)[:, None, None]
    a = t * ramp
    return img * (1 - a) + air * a


def _rain(img, rng):
    """Semi-transparent slanted streaks plus a slight blur and darkening."""
    h, w = img.shape[:2]
    layer = np.zeros((h, w), np.float32)
    n = int(rng.integers(80, 400) * h * w / (320 * 320))
    length = max(3, int(rng.uniform(0.02, 0.06) * h))
    angle = rng.uniform(-0.4, 0.4)
    xs, ys = rng.uniform(0, w, n), rng.uniform(0, h, n)
    dx, dy = np.sin(angle) * length, np.cos(angle) * length
    for x, y in zip(xs, ys):
        cv2.line(layer, (int(x), int(y)), (int(x + dx), int(y + dy)), float(rng.uniform(0.3, 1.0)), 1)
    layer = cv2.GaussianBlur(layer, (0, 0), 0.7)[..., None]
    img = img * rng.uniform(0.75, 0.95)
    return img * (1 - 0.5 * layer) + 220.0 * 0.5 * layer


def _motion_blur(img, rng):
    k = int(rng.integers(3, 8))
    kern = np.zeros((k, k), np.float32)
    kern[k // 2, :] = 1.0 / k
    M = cv2.getRotationMatrix2D(((k - 1) / 2, (k - 1) / 2), float(rng.uniform(0, 180)), 1.0)
    kern = cv2.warpAffine(kern, M, (k, k))
    return cv2.filter2D(img, -1, kern / max(kern.sum(), 1e-6))


def photometric(img: np.ndarray, rng, strength: float = 1.0) -> np.ndarray:
    """A BGR uint8 image with random photometric changes (``strength`` 0..1 scales how often)."""
    p = lambda q: rng.random() < q * strength  # noqa: E731
    f = img.astype(np.float32)
    if p(0.8):  # white balance: per-channel gains
        f *= np.exp(rng.normal(0, 0.12, 3)).astype(np.float32)
    if p(0.8):  # exposure and contrast
        mean = f.mean()
        f = (f - mean) * np.exp(rng.normal(0, 0.25)) + mean * np.exp(rng.normal(0, 0.35))
    if p(0.4):  # gamma
        f = 255.0 * (np.clip(f, 0, 255) / 255.0) ** np.exp(rng.normal(0, 0.3))
    if p(0.25):
        f = _haze(f, rng)
    if p(0.1):
        f = _rain(f, rng)
    img = np.clip(f, 0, 255).astype(np.uint8)
    if p(0.7):  # colour: hue rotation (containers come in any colour) and saturation
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV).astype(np.int16)
        if rng.random() < 0.6:
            hsv[..., 0] = (hsv[..., 0] + int(rng.integers(0, 180))) % 180
        hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(0.4, 1.5), 0, 255)
        img = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2BGR)
    if p(0.08):
        img = cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)
    if p(0.3):
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.4, 1.5))
    elif p(0.1):
        img = _motion_blur(img, rng)
    if p(0.4):  # sensor noise, brighter in the dark (shot-like) or flat
        sigma = rng.uniform(2, 10)
        img = np.clip(img + rng.normal(0, sigma, img.shape), 0, 255).astype(np.uint8)
    if p(0.5):  # JPEG recompression
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(25, 90))])
        if ok:
            img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return img
