"""``mapsam run SCENES... --checkpoint CKPT --out RUN``: the whole pipeline, cached per stage."""

from __future__ import annotations

import argparse

from mapsam.config import add_arguments

HELP = "segment -> integrate -> render -> refine -> evaluate, for each scene"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.pipeline.config import RunConfig
    from mapsam.pipeline.executor import ExecutorConfig

    p = sub.add_parser("run", help=HELP)
    p.add_argument("scenes", nargs="+", help="scene folders (ScanNet layout)")
    p.add_argument("--out", required=True, help="run folder (re-runs reuse and resume it)")
    add_arguments(p, RunConfig)
    add_arguments(p, ExecutorConfig)
    p.set_defaults(run=run)


def print_summary(result: dict) -> None:
    s = result["summary"]
    rule = s.get("unknown", "miss")
    print(f"mIoU with unknown predictions counted as: {rule}")
    print(f"{'scene':<24} {'DeepLab':>8} {'pseudo':>8} {'refined':>8} {'delta':>7}")
    for name, m in result["scenes"].items():
        ev = m["evaluation"]
        if ev is None:
            print(f"{name:<24} {'(no GT)':>8}")
            continue
        d, p, r = (ev[k]["miou"] for k in ("deeplab", "pseudo", "refined"))
        print(f"{name:<24} {d:8.2f} {p:8.2f} {r:8.2f} {r - p:+7.2f}")
    if s.get("evaluated_scenes"):
        for name, row in s["protocols"].items():
            delta = row["refined_minus_pseudo"]
            print(
                f"{'mean, ' + name:<24} {row['deeplab_miou']:8.2f} {row['pseudo_miou']:8.2f} "
                f"{row['refined_miou']:8.2f} {delta['mean']:+7.2f} (std {delta['std']:.2f})"
            )
        cov = s["coverage"]
        print(
            f"{'coverage %':<24} {cov['deeplab']:8.1f} {cov['pseudo']:8.1f} {cov['refined']:8.1f}"
        )


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from mapsam.config import from_args
    from mapsam.data.depth_check import check_scene_depth
    from mapsam.pipeline.config import RunConfig
    from mapsam.pipeline.executor import ExecutorConfig
    from mapsam.pipeline.run import run_pipeline

    cfg = from_args(RunConfig, args)
    for scene_dir in args.scenes:
        scene = cfg.frames.open(scene_dir)
        warning = check_scene_depth(scene)
        if warning:
            print(f"warning: {scene.root}: {warning}", file=sys.stderr)
    executor = from_args(ExecutorConfig, args)
    result = run_pipeline(
        [Path(s) for s in args.scenes], Path(args.out), cfg, executor, adopt=args.adopt
    )
    print_summary(result)
    print(f"run folder: {args.out} (metrics.json, config.json)")
    return 0
