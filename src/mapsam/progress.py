"""Progress bars for long work, one style everywhere; MAPSAM_PROGRESS=0 turns them off."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")


def progress(
    items: Iterable[T],
    desc: str,
    total: int | None = None,
    unit: str = "frame",
    status: Callable[[], str] | None = None,
) -> Iterator[T]:
    """Wrap ``items`` in a progress bar on stderr (hidden when MAPSAM_PROGRESS=0); ``status``
    gives a live text shown after the bar, refreshed after each item."""
    disable = os.environ.get("MAPSAM_PROGRESS", "1") == "0"
    bar = tqdm(items, desc=desc, total=total, unit=unit, disable=disable, dynamic_ncols=True)
    for item in bar:
        yield item
        if status is not None:
            bar.set_postfix_str(status(), refresh=False)
