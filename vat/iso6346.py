"""ISO 6346 container codes: owner code (3 letters), category (U, J or Z), a 6-digit serial
and a check digit, e.g. ``CSQU3054383``."""
from __future__ import annotations

import re

# Letter values skip multiples of 11 (A=10, B=12, ..., K=21, L=23, ...), as the standard says.
_LETTER_VALUES = {}
_v = 10
for _c in "ABCDEFGHIJKLMNOPQRSTUVWXYZ":
    if _v % 11 == 0:
        _v += 1
    _LETTER_VALUES[_c] = _v
    _v += 1

CODE_RE = re.compile(r"^([A-Z]{3})([UJZ])(\d{6})(\d)$")

SIZE_CLASSES = {  # (length, width, height) m, ISO 668
    "20ft": (6.058, 2.438, 2.591),
    "40ft": (12.192, 2.438, 2.591),
    "20ft_hc": (6.058, 2.438, 2.896),
    "40ft_hc": (12.192, 2.438, 2.896),
}
"""vat's size classes and their outer dimensions (ISO 668): 20 and 40 ft, standard
(8 ft 6 in) or high cube (9 ft 6 in)."""

# The size-type code painted under the container code: length code (2 = 20 ft, 4 = 40 ft,
# L = 45 ft), height code (0 = 8 ft, 2 = 8 ft 6 in, 5 = 9 ft 6 in: high cube).
SIZE_TYPE_CLASSES = {("2", "0"): "20ft", ("2", "2"): "20ft", ("2", "5"): "20ft_hc",
                     ("4", "0"): "40ft", ("4", "2"): "40ft", ("4", "5"): "40ft_hc"}
"""(length code, height code) of a size-type code -> the size class it gives (45 ft has none)."""


def check_digit(first10: str) -> int:
    """The check digit of the first 10 characters (owner, category, serial)."""
    s = first10.upper()
    if not re.fullmatch(r"[A-Z]{3}[UJZ]\d{6}", s):
        raise ValueError(f"not an ISO 6346 owner+category+serial: {first10!r}")
    total = 0
    for i, ch in enumerate(s):
        val = _LETTER_VALUES[ch] if ch.isalpha() else int(ch)
        total += val * (2 ** i)
    return total % 11 % 10


def is_valid(code: str) -> bool:
    """True for an 11-character code whose check digit is right (spaces ignored)."""
    s = re.sub(r"\s+", "", code.upper())
    m = CODE_RE.match(s)
    return bool(m) and check_digit(s[:10]) == int(m.group(4))


def complete(first10: str) -> str:
    """Append the right check digit."""
    return first10.upper() + str(check_digit(first10))

