"""The ``mapsam`` command: one subcommand per stage, each in its own module of this package.

A command module defines ``register(subparsers)``, which adds its parser and sets ``run``
(a function of the parsed args returning an exit code). Modules import heavy libraries
(torch models, onnxruntime, pybullet) inside ``run`` so that ``mapsam --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from mapsam import __version__
from mapsam.errors import InputError

COMMANDS = (
    "mapsam.cli.info",
    "mapsam.cli.bench",
    "mapsam.cli.generate",
    "mapsam.cli.segment",
    "mapsam.cli.train_source",
    "mapsam.cli.evaluate",
    "mapsam.cli.map",
    "mapsam.cli.render",
    "mapsam.cli.refine",
    "mapsam.cli.import_bag",
    "mapsam.cli.run",
    "mapsam.cli.experiment",
    "mapsam.cli.report",
    "mapsam.cli.adapt",
    "mapsam.cli.adapt_report",
    "mapsam.cli.online",
)
"""Command modules, in the order ``mapsam --help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mapsam",
        description="Adapt an indoor segmentation network to a new place without human labels.",
    )
    parser.add_argument("--version", action="version", version=f"mapsam {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except InputError as e:
        print(f"mapsam {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"mapsam {args.command}: interrupted; finished outputs are kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
