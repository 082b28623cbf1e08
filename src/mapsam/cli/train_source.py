"""``mapsam train-source SCENES... --out CKPT``: train the source DeepLabV3 on scenes with GT."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "train DeepLabV3 on scenes with GT (resumable; config and metrics beside CKPT)"


def register(sub: argparse._SubParsersAction) -> None:
    from mapsam.config import add_arguments
    from mapsam.segmentation.config import SourceConfig

    p = sub.add_parser(
        "train-source",
        help=HELP,
    )
    p.add_argument("scenes", nargs="+", help="training scene folders (ScanNet layout, with GT)")
    p.add_argument("--out", required=True, help="checkpoint to write (its record: CKPT.json)")
    p.add_argument(
        "--val",
        nargs="*",
        default=[],
        help="validation scene folders (default: the last 20%% of each training scene's frames)",
    )
    p.add_argument(
        "--label-map",
        default=None,
        help="ScanNet's scannetv2-labels.combined.tsv, for scenes whose GT holds raw ScanNet ids",
    )
    add_arguments(p, SourceConfig)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from mapsam.config import from_args
    from mapsam.io import read_json, write_bytes
    from mapsam.output_folder import claim_files, json_with
    from mapsam.report.training import training_curve
    from mapsam.segmentation.checkpoint import is_mapsam_checkpoint
    from mapsam.segmentation.config import SourceConfig
    from mapsam.segmentation.source_training import stage_path, train_source
    from mapsam.segmentation.train import summary_path

    cfg = from_args(SourceConfig, args)
    out = Path(args.out)
    record_of = json_with("checkpoint", "backbone", "config")
    head = stage_path(out, "head")
    # before the work: a user's file where training writes is never replaced
    targets = {
        out: is_mapsam_checkpoint,
        summary_path(out): record_of,
        out.with_suffix(".png"): lambda _: record_of(summary_path(out)),
        head: is_mapsam_checkpoint,
        summary_path(head): record_of,
    }
    claim_files(targets, "train-source")

    def report(entry: dict) -> None:
        head = entry.get("stage") == "head"
        epochs = cfg.head.head_epochs if head else cfg.train.epochs
        scores = "".join(
            f", {name} mIoU {entry[f'{name}_miou']:.1f}"
            for name in ("train", "val")
            if entry.get(f"{name}_miou") is not None
        )
        print(
            f"{'head ' if head else ''}epoch {entry['epoch']}/{epochs}: "
            f"loss {entry['loss']:.3f}{scores} ({entry['seconds']:.0f} s)",
            flush=True,
        )

    result = train_source(args.scenes, args.out, cfg, args.val, args.label_map, on_epoch=report)
    record = summary_path(Path(args.out))
    curve = Path(args.out).with_suffix(".png")
    write_bytes(curve, training_curve(read_json(record, "training record")))
    if result.resumed_from == cfg.train.epochs:
        print(f"{args.out}: already trained with this config (delete it to train again)")
    print(f"checkpoint {args.out}; config and metrics in {record}, curve {curve}")
    return 0
