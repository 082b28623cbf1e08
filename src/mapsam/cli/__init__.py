"""The ``mapsam`` command: one subcommand per stage, each in its own module of this package.

A command module defines ``HELP`` (its one-line summary) and ``register(subparsers)``, which
adds its parser and sets ``run`` (a function of the parsed args returning an exit code). Only the
command being run is registered; the others are listed by name and ``HELP``, so that
``mapsam --help`` and ``--version`` import no torch. Modules keep heavy imports (torch models,
onnxruntime, pybullet) inside ``register`` and ``run``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from mapsam import __version__
from mapsam.errors import InputError, ScenesFailed
from mapsam.io import WRITE_ERRNOS, not_written

COMMANDS = {
    "info": "mapsam.cli.info",
    "bench": "mapsam.cli.bench",
    "generate": "mapsam.cli.generate",
    "segment": "mapsam.cli.segment",
    "train-source": "mapsam.cli.train_source",
    "evaluate": "mapsam.cli.evaluate",
    "map": "mapsam.cli.map",
    "render": "mapsam.cli.render",
    "refine": "mapsam.cli.refine",
    "import": "mapsam.cli.import_scene",
    "import-bag": "mapsam.cli.import_bag",
    "import-labels": "mapsam.cli.import_labels",
    "run": "mapsam.cli.run",
    "experiment": "mapsam.cli.experiment",
    "report": "mapsam.cli.report",
    "view": "mapsam.cli.view",
    "adapt": "mapsam.cli.adapt",
    "adapt-report": "mapsam.cli.adapt_report",
    "online": "mapsam.cli.online",
}
"""Command name -> module, in the order ``mapsam --help`` lists them."""

ADOPTING = ("run", "experiment", "adapt")
"""Commands whose output folder an older mapsam may have made without a marker: they take
``--adopt`` (see :func:`mapsam.output_folder.claim`)."""


def command_of(argv: list[str]) -> str | None:
    """The subcommand named on the command line (the top level takes no option values)."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(command: str | None = None, stage: str | None = "*") -> argparse.ArgumentParser:
    """The parser with ``command`` registered in full (every command when it is ``"*"``);
    ``bench`` registers only the bench ``stage`` in full (all with ``"*"``)."""
    parser = argparse.ArgumentParser(
        prog="mapsam",
        description="Adapt an indoor segmentation network to a new place without human labels.",
    )
    parser.add_argument("--version", action="version", version=f"mapsam {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        if command in (name, "*"):
            if name == "bench":  # only the bench named is loaded
                module.register(sub, stage)
            else:
                module.register(sub)
            if name in ADOPTING:
                sub.choices[name].add_argument(
                    "--adopt",
                    action="store_true",
                    help="take over an --out folder an older mapsam made (no .mapsam.json yet); "
                    "without it, a non-empty folder without the marker is refused",
                )
        else:
            sub.add_parser(name, help=module.HELP)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = command_of(argv)
    stage = command_of(argv[argv.index(command) + 1 :]) if command == "bench" else None
    args = build_parser(command, stage).parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except InputError as e:
        print(f"mapsam {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        if e.errno not in WRITE_ERRNOS:
            raise
        error = not_written(e.filename, e.strerror or str(e), e.errno)
        print(f"mapsam {args.command}: error: {error}", file=sys.stderr)
        return 2
    except ScenesFailed as e:
        print(f"mapsam {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"mapsam {args.command}: interrupted; finished outputs are kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
