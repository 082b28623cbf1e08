"""``mapsam experiment SCENES... --checkpoint CKPT --out RUN``: the thesis' matrix and ablations."""

from __future__ import annotations

import argparse

from mapsam.config import add_arguments

HELP = "voxel x SAM size x prompting matrix and ablations, then the report"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.pipeline.config import RunConfig
    from mapsam.pipeline.executor import ExecutorConfig
    from mapsam.pipeline.experiment import ExperimentConfig

    p = sub.add_parser(
        "experiment",
        help=HELP,
    )
    p.add_argument("scenes", nargs="+", help="scene folders (ScanNet layout)")
    p.add_argument("--out", required=True, help="run folder (shared with mapsam run; resumable)")
    add_arguments(p, ExperimentConfig)
    add_arguments(p, RunConfig, skip=("voxel_size", "strategy", "preset", "sam_size"))
    add_arguments(p, ExecutorConfig)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mapsam.config import from_args
    from mapsam.pipeline.config import RunConfig
    from mapsam.pipeline.executor import ExecutorConfig
    from mapsam.pipeline.experiment import ExperimentConfig, run_experiment
    from mapsam.report.build import write_report

    run_experiment(
        [Path(s) for s in args.scenes],
        Path(args.out),
        from_args(RunConfig, args),
        from_args(ExperimentConfig, args),
        from_args(ExecutorConfig, args),
        adopt=args.adopt,
    )
    html_path, md_path = write_report(args.out)
    print(f"report: {html_path} (and {md_path})")
    return 0
