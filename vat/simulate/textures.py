"""Procedural textures with real image structure: corrugated, weathered container walls
with their painted codes, asphalt, distant buildings, sky.

A texture is an image (BGRA uint8) with a mip pyramid.  Its alpha channel carries the
surface slope across the corrugation (128 = flat), which the renderer turns into shading
that changes with the sun, as real corrugated steel does.  Texture pixel (col, row) maps
to face coordinates (u, v) in metres: col = u * ppm, row = v * ppm, v running downwards.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .scene import CODE_HEIGHT, ContainerSpec


@dataclass
class Texture:
    levels: list  # mip pyramid, BGRA uint8, level 0 full resolution
    ppm: float  # texels per metre at level 0
    wrap: bool = False

    @classmethod
    def from_image(cls, img: np.ndarray, ppm: float, wrap: bool = False) -> "Texture":
        levels = [np.ascontiguousarray(img)]
        while min(levels[-1].shape[:2]) > 8 and len(levels) < 10:
            levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_WRAP if wrap else cv2.BORDER_REFLECT))
        return cls(levels, ppm, wrap)


def fractal_noise(h: int, w: int, rng: np.random.Generator, base_cells: float = 4, octaves: int = 5,
                  persistence: float = 0.55) -> np.ndarray:
    """Zero-mean noise in about [-1, 1], by summing upsampled random grids."""
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    cells = base_cells
    for _ in range(octaves):
        gh, gw = max(2, int(round(h / max(h, w) * cells)) + 1), max(2, int(round(w / max(h, w) * cells)) + 1)
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        out += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= persistence
        cells *= 2
    return out / total


def _srgb(color_rgb):
    r, g, b = color_rgb
    return np.array([b, g, r], np.float32)  # BGR


def _corrugation(n: int, ppm: float, pitch: float) -> np.ndarray:
    """Slope (-1..1) of a trapezoidal corrugation profile along n texels."""
    u = (np.arange(n) / ppm) % pitch / pitch
    slope = np.zeros(n, np.float32)
    slope[(u >= 0.0) & (u < 0.18)] = 1.0
    slope[(u >= 0.5) & (u < 0.68)] = -1.0
    return cv2.GaussianBlur(slope.reshape(1, -1), (0, 0), 0.6).ravel()


_MARKINGS = None  # while a face is painted: where its code markings are (rust spares them)


def _text(img, text, org, height_px, color, thickness=None, font=cv2.FONT_HERSHEY_DUPLEX):
    scale = height_px / 22.0
    th = thickness or max(1, int(round(height_px / 9)))
    # putText draws on 8-bit images only: draw a coverage mask, then blend the paint in.
    mask = np.zeros(img.shape[:2], np.uint8)
    cv2.putText(mask, text, (int(org[0]), int(org[1])), font, scale, 255, th, cv2.LINE_AA)
    if _MARKINGS is not None and _MARKINGS.shape == mask.shape:
        (tw, tht), _ = cv2.getTextSize(text, font, scale, th)
        pad = int(0.3 * tht)
        cv2.rectangle(_MARKINGS, (int(org[0]) - pad, int(org[1]) - tht - pad), (int(org[0]) + tw + pad, int(org[1]) + pad),
                      1.0, -1)
    a = (mask.astype(np.float32) / 255.0)[..., None]
    img *= 1 - a
    img += a * np.array(color, np.float32)
    (w, _), _ = cv2.getTextSize(text, font, scale, th)
    return w


def _weather(img: np.ndarray, rng: np.random.Generator, ppm: float, amount: float = 1.0, keep=None) -> np.ndarray:
    """Fading, dirt streaks, rust patches and scratches on a painted wall (float32 BGR 0..255)."""
    h, w = img.shape[:2]
    fade = fractal_noise(h, w, rng, base_cells=3, octaves=4)
    img *= (1.0 + 0.10 * amount * fade)[..., None]
    grain = fractal_noise(h, w, rng, base_cells=max(w, h) / ppm * 12, octaves=3)
    img *= (1.0 + 0.07 * grain)[..., None]
    # Vertical dirt streaks: noise stretched along v.
    streak = cv2.resize(rng.standard_normal((max(2, h // 40), max(2, int(w / ppm * 6)))).astype(np.float32), (w, h),
                        interpolation=cv2.INTER_CUBIC)
    streak = np.clip(streak, 0, None) * np.linspace(0.4, 1.0, h, dtype=np.float32)[:, None]
    img *= (1.0 - 0.14 * amount * streak)[..., None]
    rust_n = fractal_noise(h, w, rng, base_cells=max(w, h) / ppm * 1.5, octaves=5)
    rust = np.clip((rust_n - 0.45) * 6.0, 0, 1) * amount
    if amount > 1.5:
        # Heavier than the default roof (1.5, which keeps its look): rust covers the paint, no more.
        rust = np.minimum(rust, 1.0)
    if keep is not None:
        # Markings are kept legible (ISO 6346 requires it): rust spares them mostly.
        rust *= 1.0 - 0.85 * keep
    rust_col = np.array([28, 55, 105], np.float32) * (0.8 + 0.4 * rng.random())
    img = img * (1 - rust[..., None]) + rust_col * rust[..., None]
    for _ in range(int(amount * w * h / ppm ** 2 * 1.5)):
        x0, y0 = rng.uniform(0, w), rng.uniform(0, h)
        ang, ln = rng.uniform(0, np.pi), rng.uniform(0.03, 0.25) * ppm
        x1, y1 = x0 + ln * np.cos(ang), y0 + ln * np.sin(ang)
        c = float(rng.choice([35.0, 200.0]))
        cv2.line(img, (int(x0), int(y0)), (int(x1), int(y1)), (c, c, c), 1, cv2.LINE_AA)
    return img


FONTS = {"simplex": cv2.FONT_HERSHEY_SIMPLEX, "duplex": cv2.FONT_HERSHEY_DUPLEX,
         "complex": cv2.FONT_HERSHEY_COMPLEX, "triplex": cv2.FONT_HERSHEY_TRIPLEX,
         "italic": cv2.FONT_HERSHEY_COMPLEX | cv2.FONT_ITALIC}


def _ink(base_bgr):
    lum = 0.114 * base_bgr[0] + 0.587 * base_bgr[1] + 0.299 * base_bgr[2]
    return (25, 25, 25) if lum > 140 else (235, 235, 235)


def container_textures(spec: ContainerSpec, rng: np.random.Generator, ppm: float = 128.0) -> dict:
    """Textures for the faces of one container: '+y' (left side), '-y' (right side),
    '+x' (front end), '-x' (door end), '+z' (roof).  ``spec.walls``, ``spec.dirt`` and
    ``spec.markings`` choose the look (their defaults draw the bundled scenes' look)."""
    L, W, H = spec.size
    base = _srgb(spec.color) * (0.92 + 0.16 * rng.random())
    ink = _ink(base)
    code = spec.code
    mk = spec.markings
    font = FONTS[mk.font]
    r = mk.height / CODE_HEIGHT  # 1.0 for the default look: every size below is unchanged
    size_code = spec.size_type_code
    dirt = spec.dirt
    out = {}

    def wall(length_m, pitch, frame_rails=True):
        w, h = int(round(length_m * ppm)), int(round(H * ppm))
        img = np.empty((h, w, 3), np.float32)
        img[:] = base
        if spec.walls == "plain":
            slope = np.zeros((h, w), np.float32)
        else:
            slope = np.tile(_corrugation(w, ppm, pitch), (h, 1))
        if frame_rails:
            rail = int(0.16 * ppm)
            post = int(0.12 * ppm)
            for sl in (np.s_[:rail, :], np.s_[h - rail:, :], np.s_[:, :post], np.s_[:, w - post:]):
                img[sl] *= 0.82
                slope[sl] = 0.0
            slope[rail - 2:rail, :] = 0.8
            slope[h - rail:h - rail + 2, :] = -0.8
        return img, slope

    global _MARKINGS
    # Sides: corrugation pitch 0.278 m (a common side-panel pitch).
    for face in ("+y", "-y"):
        img, slope = wall(L, 0.278)
        w, h = img.shape[1], img.shape[0]
        _MARKINGS = np.zeros((h, w), np.float32)
        if code:
            # ISO 6346 marking near the top corner at the door end, as painted on real boxes
            # (or where ``markings.position`` puts it).
            door_at_right = face == "+y"  # +y side seen from outside: the door end (-x) is on the right
            th = int(0.28 * r * ppm)
            txt1 = f"{code[:4]} {code[4:10]}"
            tw = cv2.getTextSize(txt1, font, th / 22.0, max(1, th // 9))[0][0]
            at_right = {"door_top": door_at_right, "door_middle": door_at_right, "front_top": not door_at_right,
                        "centre_top": None}[mk.position]
            if at_right is None:
                x0 = (w - tw) // 2 - int(0.2 * r * ppm)
            else:
                x0 = w - tw - int(0.9 * r * ppm) if at_right else int(0.5 * r * ppm)
            y0 = int(0.62 * r * ppm) if mk.position != "door_middle" else int(0.45 * h)
            x1 = x0 + _text(img, txt1, (x0, y0), th, ink, font=font) + int(0.12 * r * ppm)
            _text(img, code[10], (x1, y0), th, ink, font=font)
            cv2.rectangle(img, (x1 - int(0.05 * r * ppm), y0 - th - int(0.05 * r * ppm)),
                          (x1 + int(0.25 * r * ppm), y0 + int(0.07 * r * ppm)), ink, max(1, th // 10))
            if size_code:
                _text(img, size_code, (x0, y0 + int(0.42 * r * ppm)), int(0.2 * r * ppm), ink, font=font)
            if mk.owner_mark:
                # A large owner mark mid-side: a feature-rich region for matching.
                _text(img, code[:3] + " LINES", (int(w * 0.3), int(h * 0.6)), int(0.55 * ppm), ink,
                      font=cv2.FONT_HERSHEY_TRIPLEX)
        # CSC plate and small notices.
        px, py = int(rng.uniform(0.15, 0.3) * w), int(h - 0.6 * ppm)
        cv2.rectangle(img, (px, py), (px + int(0.25 * ppm), py + int(0.16 * ppm)), (190, 190, 185), -1)
        _clear_tag_patch(img, spec, face, L, H, base, ppm)
        img = _weather(img, rng, ppm, amount=dirt, keep=cv2.GaussianBlur(_MARKINGS, (0, 0), 3))
        _MARKINGS = None
        out[face] = _pack(img, slope)

    # Door end: two doors, four locking bars, hinges, the code on the right door.
    img, slope = wall(W, 0.10)
    h, w = img.shape[:2]
    _MARKINGS = np.zeros((h, w), np.float32)
    mid = w // 2
    cv2.line(img, (mid, 0), (mid, h), tuple(float(c) * 0.5 for c in base), max(1, int(0.015 * ppm)))
    slope[:, mid - 2:mid + 2] = 0
    for xb in (0.18, 0.37, 0.63, 0.82):
        x = int(xb * w)
        bw = max(2, int(0.035 * ppm))
        img[:, x - bw:x + bw] = img[:, x - bw:x + bw] * 0.55 + 60
        slope[:, x - bw:x] = 1.0
        slope[:, x:x + bw] = -1.0
        for yh in (0.45, 0.6):
            y = int(yh * h)
            cv2.rectangle(img, (x - 3 * bw, y - bw), (x + 3 * bw, y + bw), (40, 40, 40), -1)
    for yh in (0.12, 0.37, 0.63, 0.88):
        for x in (int(0.05 * w), int(0.95 * w)):
            cv2.rectangle(img, (x - int(0.04 * ppm), int(yh * h) - int(0.05 * ppm)),
                          (x + int(0.04 * ppm), int(yh * h) + int(0.05 * ppm)), (50, 50, 50), -1)
    if code:
        # The door's letters are smaller (0.13 m at the default look); at most what fits the door.
        rd = min(r, 1.3)
        th = int(0.13 * rd * ppm)
        x0, y0 = int(mid + 0.08 * ppm), int(0.45 * ppm)
        if mk.door_code:
            _text(img, code[:4], (x0, y0), th, ink, font=font)
            xs = x0 + _text(img, code[4:10], (x0, y0 + int(0.2 * rd * ppm)), th, ink, font=font) + int(0.06 * rd * ppm)
            _text(img, code[10], (xs, y0 + int(0.2 * rd * ppm)), th, ink, font=font)
            cv2.rectangle(img, (xs - int(0.03 * rd * ppm), y0 + int(0.2 * rd * ppm) - th - int(0.03 * rd * ppm)),
                          (xs + int(0.13 * rd * ppm), y0 + int(0.24 * rd * ppm)), ink, max(1, th // 10))
            if size_code:
                _text(img, size_code, (x0, y0 + int(0.42 * rd * ppm)), th, ink, font=font)
        # Data panel on the left door (tare, max gross): rows of small text.
        for i, line in enumerate(("MAX GROSS 30480 KG", "TARE 2200 KG", "NET 28280 KG")):
            _text(img, line, (int(0.08 * ppm), int(0.5 * ppm) + i * int(0.08 * ppm)), int(0.05 * ppm), ink, 1)
    _clear_tag_patch(img, spec, "-x", W, H, base, ppm)
    img = _weather(img, rng, ppm, amount=dirt, keep=cv2.GaussianBlur(_MARKINGS, (0, 0), 3))
    _MARKINGS = None
    out["-x"] = _pack(img, slope)

    img, slope = wall(W, 0.23)
    out["+x"] = _pack(_weather(img, rng, ppm, amount=dirt), slope)

    w, h = int(round(L * ppm / 2)), int(round(W * ppm / 2))
    roof = np.empty((h, w, 3), np.float32)
    roof[:] = base * 0.9
    roof = _weather(roof, rng, ppm / 2, amount=1.5 * dirt)
    out["+z"] = _pack(roof, np.zeros((h, w), np.float32), ppm / 2)
    return out


_TAG_FACES = {"left": "+y", "right": "-y", "door": "-x", "front": "+x"}


def _clear_tag_patch(img, spec: ContainerSpec, face: str, face_width: float, H: float, base, ppm: float):
    """Paint over markings where the tag is stuck on, as one would pick a clean spot."""
    if not spec.tag or _TAG_FACES[spec.tag.face] != face:
        return
    u, v = face_width / 2 + spec.tag.offset, H - spec.tag.height
    r = spec.tag.size * 1.1
    x0, x1 = int((u - r) * ppm), int((u + r) * ppm)
    y0, y1 = int((v - r) * ppm), int((v + r) * ppm)
    img[max(y0, 0):y1, max(x0, 0):x1] = base


def _pack(img_bgr: np.ndarray, slope: np.ndarray, ppm: float = 128.0, wrap: bool = False) -> Texture:
    a = np.clip(128 + 127 * slope, 0, 255)
    rgba = np.dstack([np.clip(img_bgr, 0, 255), a]).astype(np.uint8)
    return Texture.from_image(rgba, ppm, wrap)


def periodic_noise(n: int, rng: np.random.Generator, beta: float = 2.0, cutoff: float = 2.0) -> np.ndarray:
    """Tileable noise (n, n) with a 1/f^beta power spectrum, normalised to unit std; the
    FFT makes it seamless across the tile's edges."""
    white = rng.standard_normal((n, n)).astype(np.float32)
    F = np.fft.rfft2(white)
    fy = np.fft.fftfreq(n)[:, None] * n
    fx = np.fft.rfftfreq(n)[None, :] * n
    f = np.hypot(fx, fy)
    F *= np.where(f >= cutoff, 1.0 / np.maximum(f, 1e-6) ** (beta / 2), 0.0)
    out = np.fft.irfft2(F, s=(n, n)).astype(np.float32)
    return out / (out.std() + 1e-9)


def _wrapped(draw, n):
    """Draw a shape on a tile at the 9 wrap offsets, so it continues across the edges."""
    for dx in (-n, 0, n):
        for dy in (-n, 0, n):
            draw(dx, dy)


def ground_textures(rng: np.random.Generator, kind: str = "asphalt") -> tuple[Texture, Texture]:
    """Asphalt or concrete: a fine 16 m tile (aggregate, cracks, stains; concrete also has
    slab joints every 4 m) and a coarse 128 m tile of large-scale variation that breaks the
    fine tile's repetition.  Both tile seamlessly."""
    n, ppm = 2048, 128.0
    base = 92 if kind == "asphalt" else 150
    g = base + 9 * periodic_noise(n, rng, beta=2.2) + 7 * periodic_noise(n, rng, beta=0.6, cutoff=200)
    img = np.dstack([g * 0.98, g, g * 1.01]).astype(np.float32)
    if kind == "concrete":
        img *= np.array([0.97, 1.0, 1.03], np.float32)  # slightly warm
        for k in range(0, n, int(4 * ppm)):
            img[:, k:k + 2] *= 0.6
            img[k:k + 2, :] *= 0.6
    for _ in range(40):  # cracks
        pts = [rng.uniform(0, n, 2)]
        for _ in range(int(rng.integers(4, 14))):
            pts.append(pts[-1] + rng.normal(0, 25, 2))
        pts = np.array(pts)
        width = int(rng.integers(1, 3))
        _wrapped(lambda dx, dy: cv2.polylines(img, [(pts + (dx, dy)).astype(np.int32)], False, (45, 45, 45), width,
                                              cv2.LINE_AA), n)
    mask = np.zeros((n, n), np.float32)
    for _ in range(25):  # stains
        c = rng.uniform(0, n, 2)
        ax = rng.uniform(15, 90, 2).astype(int)
        ang = float(rng.uniform(0, 180))
        _wrapped(lambda dx, dy: cv2.ellipse(mask, (int(c[0] + dx), int(c[1] + dy)), (int(ax[0]), int(ax[1])), ang, 0,
                                            360, 1.0, -1), n)
    mask = cv2.GaussianBlur(np.tile(mask, (3, 3)), (0, 0), 12)[n:2 * n, n:2 * n]
    img *= (1 - 0.3 * np.clip(mask, 0, 1))[..., None]
    fine = _pack(img, np.zeros((n, n), np.float32), ppm, wrap=True)
    m = 512
    coarse = 1.0 + 0.12 * periodic_noise(m, rng, beta=2.5)
    cimg = np.dstack([coarse * 128] * 3)
    coarse_t = _pack(cimg, np.zeros((m, m), np.float32), m / 128.0, wrap=True)
    return fine, coarse_t


def generic_texture(color_rgb, rng: np.random.Generator, kind: str = "paint") -> Texture:
    """A tiling 2 m texture for occluders (car paint, wood, steel, cardboard)."""
    n, ppm = 256, 128.0
    base = _srgb(color_rgb)
    v = np.clip(periodic_noise(n, rng, beta=2.0) / 3.0, -1, 1)
    amp = {"paint": 0.05, "wood": 0.25, "steel": 0.12, "cardboard": 0.15, "glass": 0.3, "rubber": 0.1}.get(kind, 0.1)
    img = base * (1 + amp * v)[..., None]
    if kind == "wood":
        rows = np.sin(np.arange(n) / n * 2 * np.pi * 24)[:, None]
        img *= (1 + 0.12 * rows)[..., None]
    return _pack(img, np.zeros((n, n), np.float32), ppm, wrap=True)


@dataclass
class Backdrop:
    """Distant buildings on a cylinder around the yard, and the sky."""
    radius: float
    center: np.ndarray
    facade: Texture  # u = arc length (m), v = metres below the top of the texture
    height_m: float  # texture height in metres (v spans 0..height_m, top at z = height_m)
    skyline: np.ndarray  # building height (m) per texel column of level 0
    clouds: np.ndarray  # float32 (Ne, Na) cloud density over elevation x azimuth


def backdrop(rng: np.random.Generator, center, radius: float = 110.0) -> Backdrop:
    ppm = 6.0
    height_m = 40.0
    w, h = int(2 * np.pi * radius * ppm), int(height_m * ppm)
    img = np.empty((h, w, 3), np.float32)
    img[:] = (150, 160, 165)
    skyline = np.zeros(w, np.float32)
    x = 0
    while x < w:
        bw = int(rng.uniform(12, 60) * ppm)
        bh = rng.uniform(5, 24)
        col = np.array([rng.uniform(80, 200)] * 3, np.float32) * np.array([1.0, rng.uniform(0.9, 1.05), rng.uniform(0.9, 1.1)])
        top = int((height_m - bh) * ppm)
        x1 = min(w, x + bw)
        img[top:, x:x1] = col
        skyline[x:x1] = bh
        # Window rows or shed cladding.
        if rng.random() < 0.6:
            for wy in range(top + 6, h - 6, 18):
                for wx in range(x + 4, x1 - 4, 14):
                    img[wy:wy + 8, wx:wx + 8] = col * 0.45
        else:
            for wx in range(x, x1, 3):
                img[top:, wx] *= 0.85
        x = x1 + int(rng.uniform(0, 25) * ppm) if rng.random() < 0.4 else x1
    img *= (1 + 0.08 * fractal_noise(h, w, rng, base_cells=200, octaves=4))[..., None]
    clouds = np.clip(fractal_noise(256, 1024, rng, base_cells=16, octaves=6) * 1.6 + 0.1, 0, 1)
    return Backdrop(radius, np.asarray(center, float), _pack(img, np.zeros((h, w), np.float32), ppm, wrap=True),
                    height_m, skyline, clouds)


def tag_bitmap(tag_id: int) -> np.ndarray:
    """tag36h11 marker as an (8, 8) array of 0 (black) / 1 (white) cells, border included,
    upright as the AprilTag project prints it (row 0 at the top)."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    img = cv2.aruco.generateImageMarker(d, int(tag_id), 8, borderBits=1)
    # OpenCV draws AprilTag markers turned by 180 degrees from the official images.
    return np.rot90(img > 127, 2).astype(np.float32)

