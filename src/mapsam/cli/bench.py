"""``mapsam bench STAGE``: speed and memory figures of a stage, printed (``--json``) for notes.

Benchmarks live in :mod:`mapsam.bench`, one module per stage (named as the stage, ``-`` as
``_``) with ``add_arguments(parser)`` and ``run(args) -> dict``; this command only dispatches and
prints.
"""

from __future__ import annotations

import argparse
import importlib

from mapsam.cli.common import print_json

BENCHES: dict[str, str] = {
    "generate": "mapsam.bench.generate",
    "segment": "mapsam.bench.segment",
    "refine": "mapsam.bench.refine",
    "refine-guard": "mapsam.bench.refine_guard",
    "mapping": "mapsam.bench.mapping",
    "cluster": "mapsam.bench.cluster",
    "online": "mapsam.bench.online",
    "loop": "mapsam.bench.loop",
}
"""Stage name -> module holding its benchmark."""


HELP = "benchmark a stage (speed, memory) and print the figures"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help=HELP)
    stages = p.add_subparsers(dest="stage", metavar="STAGE", required=True)
    for name, module in BENCHES.items():
        bench = importlib.import_module(module)
        sp = stages.add_parser(name, help=(bench.__doc__ or "").strip().splitlines()[0])
        sp.add_argument("--json", action="store_true", help="print one JSON object")
        bench.add_arguments(sp)
        sp.set_defaults(run=lambda args, bench=bench: _run(bench, args))


def _run(bench, args: argparse.Namespace) -> int:
    result = bench.run(args)
    if args.json:
        print_json(result)
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0
