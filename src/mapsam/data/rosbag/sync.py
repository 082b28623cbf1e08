"""Nearest-stamp matching, the one synchronisation rule of the bag reader."""

from __future__ import annotations

import numpy as np

NS = 1_000_000_000


def nearest(stamps: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each query stamp (ns), the index into ``stamps`` (ns, any order) of the nearest one
    and the gap in seconds; gaps are inf when ``stamps`` is empty. Ties take the earlier stamp.
    """
    stamps, queries = np.asarray(stamps, dtype=np.int64), np.asarray(queries, dtype=np.int64)
    if stamps.size == 0:
        return np.zeros(len(queries), dtype=np.int64), np.full(len(queries), np.inf)
    order = np.argsort(stamps, kind="stable")
    sorted_stamps = stamps[order]
    after = np.searchsorted(sorted_stamps, queries)
    left = np.clip(after - 1, 0, len(stamps) - 1)
    right = np.clip(after, 0, len(stamps) - 1)
    gap_left = np.abs(queries - sorted_stamps[left])
    gap_right = np.abs(sorted_stamps[right] - queries)
    pick = np.where(gap_right < gap_left, right, left)
    return order[pick], np.minimum(gap_left, gap_right) / NS
