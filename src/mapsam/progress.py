"""Progress bars for long work, one style everywhere; MAPSAM_PROGRESS=0 turns them off."""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")


def progress(
    items: Iterable[T], desc: str, total: int | None = None, unit: str = "frame"
) -> Iterator[T]:
    """Wrap ``items`` in a progress bar on stderr (hidden when MAPSAM_PROGRESS=0)."""
    disable = os.environ.get("MAPSAM_PROGRESS", "1") == "0"
    yield from tqdm(items, desc=desc, total=total, unit=unit, disable=disable, dynamic_ncols=True)
