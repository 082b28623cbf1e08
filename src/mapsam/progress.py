"""Progress for long work, one style everywhere, on stderr.

``MAPSAM_PROGRESS`` picks how: unset or ``1`` a live bar; ``0`` a plain line every
``MAPSAM_PROGRESS_SECONDS`` (10) seconds and one when a loop that printed any ends, for logs
and terminals without a bar (a long run is never silent); ``none`` nothing (Ray's workers,
whose driver shows the one bar).
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

from tqdm.auto import tqdm

T = TypeVar("T")

LINE_SECONDS = 10.0
"""Seconds between two plain progress lines (``MAPSAM_PROGRESS=0``) unless the environment's
``MAPSAM_PROGRESS_SECONDS`` says otherwise."""


def progress(
    items: Iterable[T],
    desc: str,
    total: int | None = None,
    unit: str = "frame",
    status: Callable[[], str] | None = None,
) -> Iterator[T]:
    """Wrap ``items`` in a progress bar (or plain lines, or nothing: see the module); ``status``
    gives a live text shown after the bar or line, refreshed after each item."""
    mode = os.environ.get("MAPSAM_PROGRESS", "1").strip().lower()
    if mode == "none":
        yield from items
        return
    if mode == "0":
        yield from plain_lines(items, desc, total, unit, status, line_seconds())
        return
    bar = tqdm(items, desc=desc, total=total, unit=unit, dynamic_ncols=True)
    for item in bar:
        yield item
        if status is not None:
            bar.set_postfix_str(status(), refresh=False)


def line_seconds() -> float:
    """``MAPSAM_PROGRESS_SECONDS`` when it is a number >= 0, else :data:`LINE_SECONDS`."""
    try:
        seconds = float(os.environ.get("MAPSAM_PROGRESS_SECONDS", LINE_SECONDS))
    except ValueError:
        return LINE_SECONDS
    return seconds if seconds >= 0 else LINE_SECONDS


def plural(unit: str) -> str:
    """English plural of a progress unit ("frame" -> "frames", "batch" -> "batches")."""
    return unit + ("es" if unit.endswith(("s", "sh", "ch", "x")) else "s")


def plain_lines(
    items: Iterable[T],
    desc: str,
    total: int | None,
    unit: str,
    status: Callable[[], str] | None,
    seconds: float,
) -> Iterator[T]:
    """``items``, printing ``desc: done/total units (share), elapsed, rate`` every ``seconds``,
    and at the end when a line was printed before it."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    start = last = time.monotonic()
    done, printed_at = 0, None

    units = plural(unit)

    def line() -> str:
        elapsed = time.monotonic() - start
        count = (
            f"{done}/{total} {units} ({100 * done / total:.0f}%)" if total else f"{done} {units}"
        )
        rate = f", {done / elapsed:.2f} {units}/s" if elapsed > 0 else ""
        extra = status() if status is not None else ""
        return f"{desc}: {count}, {elapsed:.0f} s{rate}" + (f", {extra}" if extra else "")

    for item in items:
        yield item
        done += 1
        if time.monotonic() - last >= seconds:
            print(line(), file=sys.stderr, flush=True)
            last, printed_at = time.monotonic(), done
    if printed_at is not None and printed_at != done:
        print(line(), file=sys.stderr, flush=True)
