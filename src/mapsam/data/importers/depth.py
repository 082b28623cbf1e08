"""Raw 16-bit depth as recordings store it -> float32 metres: the one place that decodes it.

Depth cameras' dumps are not always plain units: some pack flags into the low bits (a right
shift undoes it), some store the value bit-rotated (a right rotation undoes it), and most mark
"no measurement" with a value of their own (7-Scenes: 65535) besides 0. Decoding therefore runs
in this order: pixels equal to the invalid value (as stored) or 0 become no depth, the rest are
decoded (``shift:N`` or ``rotate:N``, right by N bits) and divided by the scale (raw units per
metre). A decoded 0 is no depth too.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from mapsam.errors import InputError
from mapsam.io import read_single_channel

DECODINGS = ("none", "shift", "rotate")
BITS = 16


def parse_decoding(text: str) -> tuple[str, int]:
    """``none``, ``shift:N`` or ``rotate:N`` (1 <= N <= 15) -> (kind, N)."""
    m = re.fullmatch(r"\s*(none|shift|rotate)\s*(?::\s*(\d+))?\s*", text)
    if not m or (m.group(1) == "none") != (m.group(2) is None):
        raise InputError(f"--depth-decode {text!r}: expected none, shift:N or rotate:N")
    kind, bits = m.group(1), int(m.group(2) or 0)
    if kind != "none" and not 1 <= bits < BITS:
        raise InputError(f"--depth-decode {text!r}: N must lie in 1..{BITS - 1}")
    return kind, bits


def decode_raw(raw: np.ndarray, decoding: str = "none", invalid: int = 0) -> np.ndarray:
    """Stored uint16 values -> decoded uint16 units, 0 where the stored value is 0 or
    ``invalid`` (0: only 0 is invalid)."""
    kind, n = parse_decoding(decoding)
    raw = np.asarray(raw, dtype=np.uint16)
    if kind == "shift":
        out = raw >> np.uint16(n)
    elif kind == "rotate":
        out = (raw >> np.uint16(n)) | (raw << np.uint16(BITS - n))
    else:
        out = raw.copy()
    out[(raw == 0) | (raw == invalid)] = 0
    return out


def raw_to_metres(
    raw: np.ndarray, scale: float, decoding: str = "none", invalid: int = 0
) -> np.ndarray:
    """Stored uint16 depth -> float32 metres (0 = no measurement); ``scale``: units per metre."""
    return decode_raw(raw, decoding, invalid).astype(np.float32) / np.float32(scale)


def read_raw_depth(path: str | Path) -> np.ndarray:
    """A depth image's stored uint16 values (to decode with :func:`raw_to_metres`)."""
    return read_single_channel(path, (np.uint16,), "depth (uint16)")
