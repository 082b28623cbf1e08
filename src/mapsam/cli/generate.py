"""``mapsam generate OUT_DIR``: synthetic RGB-D scenes with NYU40 GT in the ScanNet layout."""

from __future__ import annotations

import argparse

HELP = "generate synthetic indoor RGB-D scenes (source / target domains) with exact GT"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.config import add_arguments
    from mapsam.data.synthetic.settings import GenerateConfig

    p = sub.add_parser(
        "generate",
        help=HELP,
        description="Write synthetic rooms in the ScanNet layout: colour, depth (mm), poses, "
        "intrinsics, NYU40 labels and each scene's recipe.json.",
    )
    p.add_argument("out_dir", help="folder that receives one sub-folder per scene")
    add_arguments(p, GenerateConfig)
    p.add_argument(
        "--workers", type=int, default=1, help="processes rendering each scene (same bytes)"
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace scenes generated earlier in OUT_DIR whole (default: refuse a non-empty "
        "scene folder; a scene holding files the generator did not write is always refused)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from mapsam.config import from_args
    from mapsam.data.synthetic.generate import generate_scenes
    from mapsam.data.synthetic.settings import GenerateConfig

    cfg = from_args(GenerateConfig, args)
    paths = generate_scenes(cfg, args.out_dir, workers=args.workers, overwrite=args.overwrite)
    for p in paths:
        print(p)
    return 0
