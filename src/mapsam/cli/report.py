"""``mapsam report RUN``: the HTML page and markdown summary of a run or an experiment."""

from __future__ import annotations

import argparse

HELP = "write RUN/report.html (self-contained) and RUN/report.md"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help=HELP)
    p.add_argument("run_dir", help="a folder written by mapsam run or mapsam experiment")
    p.add_argument(
        "--adapt",
        default=None,
        help="a `mapsam adapt` run on this run's labels: adds an adaptation section (per "
        "scene before / after, the labels trained on, validation frames side by side)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from mapsam.report.build import write_report

    html_path, md_path = write_report(args.run_dir, args.adapt)
    print(f"report: {html_path} (and {md_path})")
    return 0
