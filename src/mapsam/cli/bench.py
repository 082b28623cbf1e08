"""``mapsam bench STAGE``: speed and memory figures of a stage, printed (``--json``) for notes.

Benchmarks live in :mod:`mapsam.bench`, one module per stage (named as the stage, ``-`` as
``_``) with ``add_arguments(parser)`` and ``run(args) -> dict``; this command only dispatches and
prints.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import importlib.util
from pathlib import Path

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


def register(sub: argparse._SubParsersAction, stage: str | None = "*") -> None:
    """Every bench listed; only ``stage`` (all with ``"*"``) imported and given its flags, so
    that one bench does not load what the others need (numba, ray, torch)."""
    p = sub.add_parser("bench", help=HELP)
    stages = p.add_subparsers(dest="stage", metavar="STAGE", required=True)
    for name, module in BENCHES.items():
        if stage not in (name, "*"):
            stages.add_parser(name, help=_first_line(module))
            continue
        bench = importlib.import_module(module)
        sp = stages.add_parser(name, help=_first_line(module))
        sp.add_argument("--json", action="store_true", help="print one JSON object")
        bench.add_arguments(sp)
        sp.set_defaults(run=lambda args, bench=bench: _run(bench, args))


def _first_line(module: str) -> str:
    """The first line of a module's docstring, read without importing it."""
    spec = importlib.util.find_spec(module)
    source = Path(spec.origin).read_text() if spec and spec.origin else ""
    doc = ast.get_docstring(ast.parse(source)) or ""
    return doc.strip().splitlines()[0] if doc.strip() else ""


def _run(bench, args: argparse.Namespace) -> int:
    result = bench.run(args)
    if args.json:
        print_json(result)
    else:
        for key, value in result.items():
            print(f"{key}: {value}")
    return 0
