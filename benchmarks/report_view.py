"""The report's 3D view: page size and the time headless Chromium takes to load and draw it.

A synthetic 100k-vertex mesh (a wavy 317 x 317 grid, random classes in patches) always, and
the report of each run folder given (``mapsam report RUN`` first):

    .venv/bin/python benchmarks/report_view.py [RUN ...] [--repeat 3]

Prints, per page, its size in MB and the median / max seconds from starting Chromium to its
screenshot (scripts run under a 5 s virtual-time budget, so a page whose scripts need longer
shows it in the wall time). Run it alone on the machine.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from mapsam.report import browser, map_view
from mapsam.report.build import write_report


def synthetic_page(folder: Path, side: int = 317) -> Path:
    """A page holding only the viewer with one ``side`` x ``side`` vertex mesh."""
    rng = np.random.default_rng(0)
    x, y = np.meshgrid(np.linspace(0, 6, side), np.linspace(0, 6, side))
    z = 0.2 * np.sin(3 * x) * np.cos(2 * y)
    verts = np.stack([x.ravel(), y.ravel(), z.ravel()], 1).astype(np.float32)
    i = np.arange(side * side).reshape(side, side)[:-1, :-1].ravel()
    faces = np.concatenate([np.stack([i, i + 1, i + side], 1),
                            np.stack([i + 1, i + side + 1, i + side], 1)])  # fmt: skip
    patch = rng.integers(1, 41, (8, 8))[
        (y.ravel() / 0.76).astype(int), (x.ravel() / 0.76).astype(int)
    ]
    colours = {"class": map_view.nyu40.PALETTE[patch]}
    path = np.stack([np.linspace(1, 5, 300), np.full(300, 3.0), np.full(300, 1.5)], 1)
    view = map_view.MapView("synthetic", verts, faces.astype(np.uint32), colours, path,
                            np.array([0.0, 0.0, 1.0]), sorted(set(patch.tolist())),
                            [f"{len(verts):,} vertices"])  # fmt: skip
    page = folder / "synthetic.html"
    page.write_text(
        "<!doctype html><html><head><meta charset='utf-8'></head><body>"
        f"{map_view.view_html([view])}</body></html>"
    )
    return page


def load_seconds(page: Path, repeat: int, folder: Path) -> list[float]:
    times = []
    for k in range(repeat):
        start = time.perf_counter()
        browser.screenshot(page, folder / f"shot{k}.png", (1300, 1000))
        times.append(time.perf_counter() - start)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="*", type=Path, help="run folders to report and load")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        pages = [("synthetic 100k-vertex mesh", synthetic_page(Path(tmp)))]
        for run in args.runs:
            start = time.perf_counter()
            html_path, _ = write_report(run)
            print(f"{run}: report written in {time.perf_counter() - start:.1f} s")
            pages.append((str(run), html_path))
        print("| page | MB | load + draw s (median) | max |\n| --- | --- | --- | --- |")
        for name, page in pages:
            t = load_seconds(page, args.repeat, Path(tmp))
            mb = page.stat().st_size / 1e6
            print(f"| {name} | {mb:.2f} | {statistics.median(t):.2f} | {max(t):.2f} |")


if __name__ == "__main__":
    main()
