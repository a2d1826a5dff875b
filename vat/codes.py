"""Reading ISO 6346 container codes (``CSQU 305438 3``) from images: the identification
stage's second, tag-free half.

OCR is RapidOCR (PP-OCRv6 detection and recognition as ONNX models, run by onnxruntime).
The models ship inside the ``rapidocr`` wheel; the engine here is pointed at those files
by path, so it never reaches for the network, and a missing file is an error rather than
a download.

OCR returns text boxes, not codes.  A code is painted as one line (``CSQU 305438 3``), two
lines (``CSQU`` over ``305438 3``) or a column of letters, usually with the check digit in
a box that OCR reads as its own word, or as ``⑧``, ``Ⅲ`` and the like.  So boxes that sit
next to each other in reading order (right of, or below) are joined, up to three at a
time, and every 11-character run of the joined text is tried as owner (3 letters), category
(U, J or Z), serial (6 digits) and check digit.  Characters of the wrong kind for their
position are corrected for the usual confusions (O/0, I/1, S/5, B/8) only, and a
candidate is accepted only when its check digit is right: one wrong character slips
through that test with a chance of about 1 in 10, so nothing else is guessed.  A
near-code (owner and serial read, check digit missed or wrong) gets a second look: its
line is cropped and read alone.
"""
from __future__ import annotations

import re
import threading
import unicodedata
from pathlib import Path

import cv2
import numpy as np

from .errors import VatError
from .io import write_json
from .iso6346 import CODE_RE, SIZE_TYPE_CLASSES, is_valid
from .tags import list_images, read_image

# Wrong-kind characters and what they stand for: the four usual OCR confusions, both ways.
_AS_LETTER = {"0": "O", "1": "I", "5": "S", "8": "B"}
_AS_DIGIT = {"O": "0", "I": "1", "S": "5", "B": "8"}
# Other renderings: a boxed "|1|" read as a Roman numeral; "!" and "|" for I or 1 (then
# corrected by position like I).
_BOXED = {"Ⅲ": "1", "Ⅱ": "1", "!": "I", "|": "I"}

_MAX_JOIN = 3
"""Boxes joined into one candidate: owner, serial, boxed check digit."""

_ENGINE = None
_ENGINE_LOCK = threading.Lock()


# ----------------------------------------------------------------------------- OCR engine


def _model_paths() -> dict[str, Path]:
    """The PP-OCR ONNX files inside the installed rapidocr wheel."""
    import rapidocr

    root = Path(rapidocr.__file__).resolve().parent / "models"
    return {
        "Det": root / "PP-OCRv6_det_small.onnx",
        "Cls": root / "ch_ppocr_mobile_v2.0_cls_mobile.onnx",
        "Rec": root / "PP-OCRv6_rec_small.onnx",
    }


def ocr_engine():
    """The process's one RapidOCR engine (loading its three models takes seconds).

    Built with explicit model paths from the wheel: rapidocr only downloads a model when
    no path is given, so this one cannot.  Raises VatError if the wheel lacks a model.
    """
    global _ENGINE
    with _ENGINE_LOCK:
        if _ENGINE is None:
            try:
                from rapidocr import RapidOCR
            except ImportError as e:
                raise VatError("rapidocr", f"the OCR package is not installed ({e}); pip install rapidocr") from None
            paths = _model_paths()
            for stage, path in paths.items():
                if not path.is_file():
                    raise VatError(path, f"rapidocr's {stage} model is missing from its wheel; reinstall rapidocr")
            params = {"Global.log_level": "error", "Det.limit_type": "max", "Det.limit_side_len": 1920}
            from .parallel import task_threads
            if task_threads():  # a Dask worker, one of one per core: one thread
                params.update({"EngineConfig.onnxruntime.intra_op_num_threads": task_threads(),
                               "EngineConfig.onnxruntime.inter_op_num_threads": 1})
            params.update({f"{stage}.model_path": str(path) for stage, path in paths.items()})
            _ENGINE = RapidOCR(params=params)
        return _ENGINE


def forget_engine() -> None:
    """Drop the process's OCR engine (a Dask worker does between stages)."""
    global _ENGINE
    with _ENGINE_LOCK:
        _ENGINE = None


def ocr_lines(image_bgr: np.ndarray) -> list[dict]:
    """Raw OCR of an image: ``[{"text", "score" (0..1), "box" (4, 2) pixels}]``."""
    engine = ocr_engine()
    with _ENGINE_LOCK:  # onnxruntime sessions are shared; keep one call at a time
        result = engine(image_bgr)
    if result.txts is None or result.boxes is None:
        return []
    return [{"text": str(t), "score": float(s), "box": np.asarray(b, dtype=np.float64).reshape(4, 2)}
            for t, s, b in zip(result.txts, result.scores, result.boxes)]


# ----------------------------------------------------------------------------- parsing


def _normalize(text: str) -> str:
    """Upper-case letters and digits only; circled and other digit forms become digits."""
    out = []
    for ch in unicodedata.normalize("NFKC", text):
        if ch in _BOXED:
            out.append(_BOXED[ch])
            continue
        ch = ch.upper()
        if "A" <= ch <= "Z" or "0" <= ch <= "9":
            out.append(ch)
            continue
        d = unicodedata.digit(ch, None)  # ①, ⑧, fullwidth digits...
        if d is not None:
            out.append(str(d))
    return "".join(out)


def _as_code(window: str) -> str | None:
    """An 11-character window read as a code, wrong-kind characters corrected; None when
    it does not have the shape of one (the check digit is not tested here)."""
    if len(window) != 11:
        return None
    chars = []
    for i, ch in enumerate(window):
        if i < 4:
            ch = _AS_LETTER.get(ch, ch)
            if not ch.isalpha():
                return None
        else:
            ch = _AS_DIGIT.get(ch, ch)
            if not ch.isdigit():
                return None
        chars.append(ch)
    code = "".join(chars)
    return code if CODE_RE.match(code) else None


def codes_in_text(text: str) -> list[str]:
    """Every valid ISO 6346 code in one piece of text (spaces, punctuation and line breaks
    ignored; O/0, I/1, S/5, B/8 corrected by position), first occurrence first."""
    s = _normalize(text)
    found = []
    for i in range(len(s) - 10):
        code = _as_code(s[i:i + 11])
        if code and is_valid(code) and code not in found:
            found.append(code)
    return found


def _rect(box: np.ndarray) -> tuple[float, float, float, float]:
    b = np.asarray(box, dtype=np.float64).reshape(-1, 2)
    return float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 0].max()), float(b[:, 1].max())


def _follows(a, b) -> bool:
    """True when box ``b`` continues box ``a`` in reading order: on the same line to the
    right, or below and overlapping it sideways (a second line, or the next part of a
    vertical column).  Gaps are in units of the smaller character size; OCR's boxes are
    padded, so neighbours may overlap by up to one character."""
    ax0, ay0, ax1, ay1 = a
    bx0, by0, bx1, by1 = b
    s = max(1.0, min(min(ax1 - ax0, ay1 - ay0), min(bx1 - bx0, by1 - by0)))
    y_overlap = min(ay1, by1) - max(ay0, by0)
    x_overlap = min(ax1, bx1) - max(ax0, bx0)
    right = (bx0 + bx1 > ax0 + ax1 and -1.0 * s <= bx0 - ax1 <= 3.0 * s
             and y_overlap >= 0.5 * min(ay1 - ay0, by1 - by0))
    below = ((by0 + by1) - (ay0 + ay1) > min(ay1 - ay0, by1 - by0) and -1.0 * s <= by0 - ay1 <= 2.5 * s
             and x_overlap >= 0.3 * min(ax1 - ax0, bx1 - bx0))
    return right or below


def _has_partial(s: str) -> bool:
    """True when a run of ``s`` has the shape of owner, category and serial (10
    characters, corrections allowed): a code whose check digit was missed or misread."""
    for i in range(len(s) - 9):
        w = s[i:i + 10]
        if _as_code(w + "0") is not None:
            return True
    return False


def _parse(lines: list[dict]) -> tuple[list[dict], list[tuple[list[float], float]]]:
    """``parse_codes``, plus the boxes (and character sizes, pixels) of near-codes: runs
    shaped like owner + serial for which no valid code was found."""
    items = []
    for ln in lines:
        norm = _normalize(ln["text"])
        if norm:
            items.append((norm, float(ln["score"]), _rect(ln["box"]), ln["text"]))
    n = len(items)
    nxt = {i: [j for j in range(n) if j != i and _follows(items[i][2], items[j][2])] for i in range(n)}
    best: dict[str, dict] = {}
    partial: list[tuple[list[float], float]] = []

    def consider(chain):
        joined = "".join(items[k][0] for k in chain)
        if len(joined) < 10:
            return
        conf = min(items[k][1] for k in chain)
        rects = np.array([items[k][2] for k in chain])
        box = [float(rects[:, 0].min()), float(rects[:, 1].min()), float(rects[:, 2].max()), float(rects[:, 3].max())]
        text = " | ".join(items[k][3] for k in chain)
        found = codes_in_text(joined)
        for code in found:
            old = best.get(code)
            # Prefer the reading from fewer boxes, then the surer one.
            if old is None or (len(chain), -conf) < (old["_n"], -old["confidence"]):
                best[code] = {"code": code, "confidence": round(conf, 4), "box": [round(v, 1) for v in box],
                              "text": text, "_n": len(chain)}
        if not found and _has_partial(joined):
            char = float(min(min(r[2] - r[0], r[3] - r[1]) for r in rects))
            partial.append((box, char, len(chain)))

    def extend(chain):
        consider(chain)
        if len(chain) < _MAX_JOIN and sum(len(items[k][0]) for k in chain) < 11:
            for j in nxt[chain[-1]]:
                if j not in chain:
                    extend(chain + [j])

    for i in range(n):
        extend([i])
    out = sorted(best.values(), key=lambda r: (r["_n"], -r["confidence"], r["code"]))
    for r in out:
        del r["_n"]
    # Tightest near-codes first: fewest boxes, then smallest.
    partial.sort(key=lambda p: (p[2], (p[0][2] - p[0][0]) * (p[0][3] - p[0][1])))
    return out, [(b, c) for b, c, _ in partial]


def parse_codes(lines: list[dict]) -> list[dict]:
    """Codes in OCR output.

    ``lines``: ``[{"text", "score", "box"}]`` as ``ocr_lines`` returns (``box`` a (4, 2)
    quad or [x0, y0, x1, y1], pixels).  Returns ``[{"code", "confidence", "box", "text"}]``,
    one per distinct valid code, best first: ``confidence`` is the lowest OCR score among
    the boxes used, ``box`` their union [x0, y0, x1, y1] in pixels, ``text`` the OCR text
    they were read from.
    """
    return _parse(lines)[0]


def _overlaps(a, b) -> bool:
    ix = min(a[2], b[2]) - max(a[0], b[0])
    iy = min(a[3], b[3]) - max(a[1], b[1])
    if ix <= 0 or iy <= 0:
        return False
    smaller = min((a[2] - a[0]) * (a[3] - a[1]), (b[2] - b[0]) * (b[3] - b[1]))
    return ix * iy > 0.5 * smaller


# ----------------------------------------------------------------------------- API


# A piece of a code in one OCR line, wrong-kind characters allowed as ``_as_code`` corrects
# them: an owner prefix (three letters and the category U, J or Z) or four characters of the
# six-digit serial in a row.
_OWNER_PIECE = re.compile("[A-Z" + "".join(_AS_LETTER) + "]{3}[UJZ]")
_SERIAL_PIECE = re.compile("[0-9" + "".join(_AS_DIGIT) + "]{4}")


def code_piece_in(texts) -> bool:
    """Whether any of these OCR texts holds a piece of an ISO 6346 code
    (``_OWNER_PIECE``, ``_SERIAL_PIECE``): where the largest views show none, a smaller
    view of the same container will not show a whole code (identify reads no further)."""
    return any(_OWNER_PIECE.search(t) or _SERIAL_PIECE.search(t) for t in (_normalize(x) for x in texts))


def read_codes(image_bgr: np.ndarray, roi=None, with_texts: bool = False):
    """ISO 6346 codes painted in an image.

    ``image_bgr``: (H, W, 3) uint8 BGR (a grey (H, W) image is accepted too); ``roi``:
    optional [x0, y0, x1, y1] pixel rectangle to read (a track's box), clipped to the
    image.  Returns ``[{"code", "confidence", "box", "text"}]`` (see ``parse_codes``), boxes in
    the full image's pixels; only codes whose check digit is right.  ``with_texts``: returns
    ``(codes, texts)``, ``texts`` every line OCR read in the image or roi.
    """
    img = np.asarray(image_bgr)
    if img.dtype != np.uint8 or img.ndim not in (2, 3):
        raise ValueError(f"read_codes needs an 8-bit BGR or grey image, got {img.dtype} {img.shape}")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    x0 = y0 = 0
    if roi is not None:
        h, w = img.shape[:2]
        rx0, ry0, rx1, ry1 = (float(v) for v in roi)
        x0, y0 = int(max(0, np.floor(rx0))), int(max(0, np.floor(ry0)))
        x1, y1 = int(min(w, np.ceil(rx1))), int(min(h, np.ceil(ry1)))
        if x1 - x0 < 2 or y1 - y0 < 2:
            return ([], []) if with_texts else []
        img = img[y0:y1, x0:x1]
    lines = ocr_lines(np.ascontiguousarray(img))
    codes, partial = _parse(lines)
    codes += _second_look(img, codes, partial)
    _attach_size_types(codes, lines)
    for c in codes:
        c["box"] = [c["box"][0] + x0, c["box"][1] + y0, c["box"][2] + x0, c["box"][3] + y0]
    return (codes, [ln["text"] for ln in lines]) if with_texts else codes


# ISO 6346 size and type: length code (2 = 20 ft, 4 = 40 ft, L = 45 ft), height code
# (0 = 8 ft, 2 = 8 ft 6 in, 5 = 9 ft 6 in: high cube), type group letter, type digit.
_SIZE_TYPE_RE = re.compile(r"^([24L])([0245])([A-Z0-9])([0-9])$")


def size_type_of(text: str) -> str | None:
    """A whole OCR line read as an ISO 6346 size-type code (``"42G1"``; OCR's ``0``/``6``
    for the group letter ``G`` are read as ``G``), or None.  Only a line that is nothing
    else counts: "TARE 2200 KG" holds a 4-digit number but is no size-type code."""
    t = _normalize(text)
    m = _SIZE_TYPE_RE.match(t)
    if not m:
        return None
    length, height, group, digit = m.groups()
    if group in "06":
        group = "G"
    if not group.isalpha():
        return None
    return length + height + group + digit


def size_class_of(size_type: str | None) -> str | None:
    """The ISO 668 size class (vat's names: 20ft, 40ft, 20ft_hc, 40ft_hc) a size-type code
    gives, None for others (45 ft) or None."""
    if not size_type:
        return None
    return SIZE_TYPE_CLASSES.get((size_type[0], size_type[1]))


def _attach_size_types(codes: list[dict], lines: list[dict]) -> None:
    """Give each code the size-type line painted under it: below the code's top, overlapping
    it sideways, within 2.5 code heights of its bottom; the nearest wins."""
    cands = []
    for ln in lines:
        st = size_type_of(ln["text"])
        if st:
            cands.append((st, _rect(ln["box"])))
    for c in codes:
        x0, y0, x1, y1 = c["box"]
        h = max(y1 - y0, 1.0)
        best = None
        for st, (a0, b0, a1, b1) in cands:
            if b0 < y0 or min(x1, a1) - max(x0, a0) <= 0:
                continue
            gap = max(0.0, b0 - y1)
            if gap <= 2.5 * h and (best is None or gap < best[0]):
                best = (gap, st)
        c["size_type"] = best[1] if best else None


_SECOND_LOOKS = 4
"""At most this many near-codes of one image are read again."""


# Crops for a second look, in character sizes: (past the end along the line, across it).
# OCR's detector is sensitive to the crop, so a tight and a loose one are tried.
_SECOND_CROPS = ((1.5, 0.3), (2.5, 0.5))


def _second_look(img, codes, partial) -> list[dict]:
    """Read again, alone, the neighbourhood of each near-code that no accepted code
    covers: owner and serial read but the (boxed) check digit missed, or one character
    misread.  OCR's detector, seeing the whole frame, often skips a boxed digit that it
    finds in a crop of the code's line.  Each crop reaches past the near-code along its
    line (right of a row, below a column), where the check digit is painted."""
    h, w = img.shape[:2]
    extra: list[dict] = []
    looked: list[list[float]] = []
    for box, char in partial:
        if len(looked) >= _SECOND_LOOKS:
            break
        if any(_overlaps(box, c["box"]) for c in codes + extra) or any(_overlaps(box, b) for b in looked):
            continue
        looked.append(box)
        row = box[2] - box[0] >= box[3] - box[1]
        for along, across in _SECOND_CROPS:
            x0 = int(max(0, box[0] - across * char))
            y0 = int(max(0, box[1] - across * char))
            x1 = int(min(w, box[2] + (along if row else across) * char))
            y1 = int(min(h, box[3] + (across if row else along) * char))
            if x1 - x0 < 8 or y1 - y0 < 8:
                continue
            new = [c for c in parse_codes(ocr_lines(np.ascontiguousarray(img[y0:y1, x0:x1])))
                   if c["code"] not in {k["code"] for k in codes + extra}]
            for c in new:
                c["box"] = [c["box"][0] + x0, c["box"][1] + y0, c["box"][2] + x0, c["box"][3] + y0]
            extra += new
            if new:
                break
    return extra


def vote_codes(readings, min_votes: int = 1) -> str | None:
    """The code a container carries, from its readings over several frames or crops.

    ``readings``: code strings, reading dicts (``{"code", "confidence"}``) or lists of them
    (one list per frame, as ``read_codes`` returns).  Invalid codes are ignored.  The
    winner has the largest summed confidence (a string counts 1), then the most votes;
    None when nothing valid was read or the winner has fewer than ``min_votes`` votes.
    """
    score: dict[str, float] = {}
    votes: dict[str, int] = {}

    def add(r):
        if isinstance(r, str):
            code, conf = re.sub(r"\s+", "", r.upper()), 1.0
        elif isinstance(r, dict):
            code, conf = re.sub(r"\s+", "", str(r.get("code", "")).upper()), float(r.get("confidence", 1.0))
        else:
            for x in r:
                add(x)
            return
        if is_valid(code):
            score[code] = score.get(code, 0.0) + conf
            votes[code] = votes.get(code, 0) + 1

    add(readings)
    if not score:
        return None
    code = max(score, key=lambda c: (score[c], votes[c], c))
    return code if votes[code] >= min_votes else None


def codes_on_images(images_dir, out_path) -> dict:
    """Read codes in every jpg/png of a folder; writes ``out_path`` (JSON, atomically) and
    returns it: ``{"ocr", "images": [{"file_name", "width", "height", "codes": [{"code",
    "confidence", "box", "text"}]}]}``.  An unreadable image or an empty folder raises
    VatError."""
    import rapidocr

    images = []
    for path in list_images(images_dir):
        img = read_image(path)
        images.append({"file_name": path.name, "width": int(img.shape[1]), "height": int(img.shape[0]),
                       "codes": read_codes(img)})
    doc = {"ocr": f"rapidocr {getattr(rapidocr, '__version__', '?')}, "
                  + ", ".join(p.name for p in _model_paths().values()),
           "images": images}
    write_json(out_path, doc)
    return doc


def erase_overlay(image_bgr: np.ndarray) -> np.ndarray:
    """The image with saturated cyan drawings (hue 80..100 of 180, saturation > 120,
    value > 150) painted over from their surroundings.

    For the gate-photos benchmark: its photos carry another OCR system's cyan boxes and
    small cyan labels spelling the codes, which must not be what is read.  Container paint
    is not that colour.  Not used by ``read_codes``.
    """
    hsv = cv2.cvtColor(image_bgr, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, (80, 120, 150), (100, 255, 255))
    mask = cv2.dilate(mask, np.ones((3, 3), np.uint8), iterations=2)  # and the JPEG fringe
    return cv2.inpaint(image_bgr, mask, 3, cv2.INPAINT_TELEA)
