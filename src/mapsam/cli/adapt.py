"""``mapsam adapt SCENES... --checkpoint CKPT [--recipe NAME] --out RUN``.

Adapts the network to each scene by the recipe (default ``bn-domain``: each scene from the source
model, only batch norm trained and kept per domain; see mapsam.adaptation.config.RECIPES and
mapsam.adaptation.sequence); writes RUN/adapt.json (before/after per scene and round,
forgetting), RUN/adapt.png and RUN/adapt.md, and a checkpoint per scene under RUN/checkpoints/.
Re-running the same command resumes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = (
    "adapt DeepLabV3 to each scene on its own refined/pseudo labels (recipe bn-domain by default)"
)


def register(sub: argparse._SubParsersAction) -> None:
    import dataclasses

    from mapsam.adaptation.config import DEFAULT_RECIPE, RECIPES, AdaptConfig
    from mapsam.config import add_arguments
    from mapsam.pipeline.executor import ExecutorConfig

    p = sub.add_parser(
        "adapt",
        help=HELP,
    )
    p.add_argument("scenes", nargs="+", help="scene folders, in the order they are visited")
    p.add_argument("--checkpoint", required=True, help="the source model to start from")
    p.add_argument("--out", required=True, help="adaptation run folder (re-runs resume it)")
    p.add_argument(
        "--source-scenes",
        nargs="*",
        default=None,
        help="source training scenes for replay (default: those the checkpoint's record names, "
        "when they exist here)",
    )
    p.add_argument(
        "--source-val",
        nargs="*",
        default=None,
        help="source validation scenes, scored for forgetting (default: from the record)",
    )
    # the recipe itself is no override: its flag is the field's, with a plain default
    recipe_field = next(f for f in dataclasses.fields(AdaptConfig) if f.name == "recipe")
    p.add_argument(
        "--recipe", default=DEFAULT_RECIPE, choices=tuple(RECIPES),
        help=f"{recipe_field.metadata['help']} (default: %(default)s)",
    )  # fmt: skip
    # a flag not given keeps the --recipe's value; the help shows the default recipe's
    unset = "unless --recipe sets another"
    add_arguments(p, AdaptConfig, skip=("freeze_bn", "recipe"), unset=unset)  # --bn frozen
    add_arguments(p, ExecutorConfig)  # labels the scenes of --mode independent in parallel
    p.set_defaults(run=run)


def kept_line(r: dict) -> str:
    """What the GT-free choice kept for a round, and why, as the console says it."""
    start, scores = r["held_out_agreement_start"], r["held_out_agreement"]
    best = max(scores)
    agreed = (f"agreement with the {r['held_out_frames']} held-out frames' labels beyond chance: "
              f"{start:.1f} at the start, best {best:.1f}")  # fmt: skip
    if r["kept"] == "start":
        return f"kept the network it started from ({agreed}; no epoch better by the margin)"
    return f"kept epoch {r['selected_epoch']} of {len(scores)} ({agreed})"


def run(args: argparse.Namespace) -> int:
    from mapsam.adaptation.config import AdaptConfig, recipe
    from mapsam.adaptation.layout import ADAPT_KIND, FIGURE_FILE, RECORD, RECORD_FILE, TABLE_FILE
    from mapsam.adaptation.sequence import adapt_sequence
    from mapsam.config import from_args
    from mapsam.io import write_bytes, write_text
    from mapsam.output_folder import owned_folder
    from mapsam.pipeline.executor import ExecutorConfig
    from mapsam.report.adaptation import adaptation_figure, adaptation_table

    cfg = from_args(AdaptConfig, args, base=recipe(args.recipe)).validate()  # before the folder
    executor = from_args(ExecutorConfig, args).validate()
    share = f" --stats-share {cfg.stats_share:g}" if cfg.bn == "blend" else ""
    print(f"recipe {cfg.recipe}: --mode {cfg.mode} --bn {cfg.bn}{share} --train-params "
          f"{cfg.train_params} --merge {cfg.merge:g} --mix {cfg.replay.mix:g} --crop "
          f"{cfg.augment.crop:g} --loss {cfg.train.loss} --pixel-weight {cfg.pixel_weight} "
          f"--classmix {cfg.augment.classmix:g} --holdout {cfg.holdout:g} --l2sp {cfg.l2sp:g} "
          f"--rounds {cfg.rounds}", flush=True)  # fmt: skip

    def report(step: dict) -> None:
        before = step["before"]
        for r in step["rounds"]:
            after, teacher = r["after"], r["label_miou"]
            scores = f"val mIoU {before:.1f} -> {after:.1f}" if after is not None else "no GT"
            if teacher is not None:
                scores += f" (labels {teacher:.1f}"
                if r.get("teacher_margin_covered") is not None:
                    scores += (f"; on the {r['label_coverage']:.0f}% they cover "
                               f"{r['label_miou_covered']:.1f} against the network's "
                               f"{r['network_miou_covered']:.1f}")  # fmt: skip
                scores += ")"
            named = f" round {r['round']}" if len(step["rounds"]) > 1 else ""
            print(
                f"{step['scene']}{named}: {r['train_frames']} frames + {step['replay_frames']} "
                f"replay, {scores}",
                flush=True,
            )
            if r["held_out_frames"]:
                print(f"{step['scene']}{named}: {kept_line(r)}", flush=True)
        print(f"{step['scene']}: trained {step['train_seconds']:.0f} s", flush=True)

    out = Path(args.out)
    with owned_folder(out, ADAPT_KIND, legacy_record=RECORD if args.adopt else None):
        result = adapt_sequence(
            args.scenes,
            args.checkpoint,
            out,
            cfg,
            args.source_scenes,
            args.source_val,
            report,
            executor,
        )
        runs = {cfg.labels: result}
        write_bytes(out / FIGURE_FILE, adaptation_figure(runs))
        write_text(out / TABLE_FILE, adaptation_table(runs) + f"\n![adaptation]({FIGURE_FILE})\n")
    s = result["summary"]
    if s.get("mean_after") is None:
        print("no scene has GT validation frames: nothing scored")
    else:
        final = f", after the sequence {s['mean_final']:.1f}" if "mean_final" in s else ""
        change = s.get("source_val_change")
        print(
            f"mean val mIoU: source model {s['mean_source_model']:.1f}, after adapting "
            f"{s['mean_after']:.1f}{final}"
            + (f"; source validation {change:+.1f}" if change is not None else "")
        )
    models = "model.pt" if cfg.mode == "sequential" else "models/"
    print(f"run folder: {out} ({RECORD_FILE}, {FIGURE_FILE}, {TABLE_FILE}, {models}, checkpoints/)")
    return 0
