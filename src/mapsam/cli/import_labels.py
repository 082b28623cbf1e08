"""``mapsam import-labels SCENE SRC --classes MAP --out DIR``: any network's saved predictions
as the label folder ``mapsam run --labels-from DIR`` takes.

Per-class probability images or arrays, or label images, below SRC are mapped to NYU40 through
the class map (:mod:`mapsam.data.label_import`); DIR gets labels, confidence and
``segment.json`` (with the mIoU against GT where the scene has it), like ``mapsam segment``.
"""

from __future__ import annotations

import argparse

from mapsam.cli.common import add_scene_arguments

HELP = "another network's probabilities or label images as a label folder (labels + confidence)"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.config import add_arguments
    from mapsam.data.label_import import LabelImportConfig

    p = sub.add_parser("import-labels", help=HELP, description=__doc__)
    p.add_argument("scene", help="scene folder the predictions are of (ScanNet layout)")
    p.add_argument("src", help="folder the --probabilities / --labels patterns are below")
    p.add_argument("--out", required=True, help="label folder to write")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    add_scene_arguments(p)
    add_arguments(p, LabelImportConfig)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mapsam.cli.common import open_scene
    from mapsam.cli.segment import print_record, score
    from mapsam.config import from_args
    from mapsam.data.fingerprint import scene_id
    from mapsam.data.label_import import LabelImportConfig, NetworkFiles, import_labels
    from mapsam.data.selection import require_frames, select_frames
    from mapsam.io import write_json
    from mapsam.output_folder import owned_folder
    from mapsam.pipeline.layout import SEGMENT_RECORD

    scene = open_scene(args.scene, args)
    files = NetworkFiles(Path(args.src), from_args(LabelImportConfig, args))
    frames = require_frames(scene, select_frames(scene, read_gt=False)).frames
    out = Path(args.out)
    with owned_folder(out, "labels"):
        summary = import_labels(scene, frames, files, out)
        summary.update(score(scene, frames, out), scene=str(scene.root), scene_id=scene_id(scene))
        write_json(out / SEGMENT_RECORD, summary)
    print_record(
        summary,
        args.json,
        f"{summary['frames']} frames ({summary['kind']}, {summary['frames_in_source']} in "
        f"{files.root}) -> {out}",
    )
    return 0
