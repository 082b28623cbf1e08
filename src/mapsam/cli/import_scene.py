"""``mapsam import FORMAT SRC --out SCENE``: a recording in another layout as a scene.

One importer per format (:mod:`mapsam.data.importers`), all writing through the scene writer;
the written scene's depth is checked like ``mapsam info`` does, so wrong units show at once.
"""

from __future__ import annotations

import argparse

HELP = "convert a recording (ScanNet .sens, 7-Scenes, TUM RGB-D, any frame folder) to a scene"


def register(sub: argparse._SubParsersAction) -> None:
    import importlib

    from mapsam.config import add_arguments
    from mapsam.data.importers import FORMATS, ImportOptions

    p = sub.add_parser("import", help=HELP, description=HELP)
    formats = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    for name, module_name in FORMATS.items():
        module = importlib.import_module(module_name)
        fp = formats.add_parser(
            name,
            help=module.HELP,
            description=module.__doc__,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        fp.add_argument("src", help="the recording (file or folder)")
        fp.add_argument("--out", required=True, help="scene folder to write (absent or empty)")
        fp.add_argument("--json", action="store_true", help="print the summary as JSON")
        add_arguments(fp, ImportOptions)
        add_arguments(fp, module.OPTIONS)
        fp.set_defaults(run=run, importer=module)


def measured_note(summary: dict) -> str:
    """', measured 10230' when --depth-scale auto measured the scale."""
    from mapsam.data.depth_check import format_scale

    measured = summary.get("depth_scale_measured")
    return f", measured {format_scale(measured['units_per_metre'])}" if measured else ""


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from mapsam.cli.common import print_json
    from mapsam.config import from_args
    from mapsam.data.depth_check import check_scene_depth
    from mapsam.data.importers import ImportOptions, write_scene
    from mapsam.data.scannet import Scene

    common = from_args(ImportOptions, args)
    options = from_args(args.importer.OPTIONS, args)
    source = args.importer.open_source(Path(args.src), options, common)
    summary = write_scene(source, args.out, common)
    warning = check_scene_depth(Scene(args.out, size=None), measure=True)
    summary["depth_warning"] = warning
    if args.json:
        print_json({k: v for k, v in summary.items() if k != "frame_stamps_s"})
    else:
        print(
            f"{args.out}: wrote {summary['frames_written']} of {summary['frames_in_source']} "
            f"frames from {summary['source']} ({summary['format']}, depth scale "
            f"{summary['depth_scale']:g} per metre{measured_note(summary)})"
        )
        skipped = {k: v for k, v in summary.items() if k.startswith("skipped_") and v}
        if skipped:
            print(
                "skipped: " + ", ".join(f"{v} {k[len('skipped_') :]}" for k, v in skipped.items())
            )
    if warning:
        print(f"warning: {warning}", file=sys.stderr)
    return 0
