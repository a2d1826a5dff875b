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


def format_code(code: str) -> str:
    """``CSQU3054383`` -> ``CSQU 305438 3`` (the way it is painted)."""
    s = re.sub(r"\s+", "", code.upper())
    return f"{s[:4]} {s[4:10]} {s[10:]}"
