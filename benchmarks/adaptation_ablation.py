"""The self-training ingredients of ``mapsam adapt``, each on and off, on the same labelled scenes.

For every labelled seed (a finished ``mapsam run`` folder and its scenes) this runs
``mapsam adapt`` once per variant below (each resumes or is a cache when its folder holds a
finished run) and prints, per variant, the gain of every scene over the source model on its
validation frames (GT, never trained on), the mean, the count of scenes below -0.5 and below
+1, what the GT-free choice kept (``start`` = the scene kept the network it started from) and
the training seconds.

    .venv/bin/python benchmarks/adaptation_ablation.py --out runs/ablation \\
        --seed-run 11210 runs/labels11210 data11210/target-A_0000 data11210/target-B_0000 ... \\
        [--seed-run ...] [--variants base,holdout,...] [--threads 1]

Variants run at one torch thread each unless ``--threads`` says otherwise; give the machine to
one benchmark at a time when the seconds matter.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

from mapsam.io import read_json

CHECKPOINT = Path(__file__).resolve().parents[1] / "models" / "source_efficientnet_lite0.pt"
VARIANTS: dict[str, list[str]] = {
    "base": ["--recipe", "bn-domain", "--classmix", "0"],
    "classmix": ["--recipe", "bn-domain", "--classmix", "0.5"],
    "pixel-weight": ["--recipe", "bn-domain", "--classmix", "0", "--pixel-weight", "confidence"],
    "holdout-fallback": ["--recipe", "bn-domain", "--classmix", "0", "--holdout", "0.2",
                         "--fallback"],
    "head-l2sp": ["--recipe", "head-domain", "--classmix", "0.5", "--l2sp", "0.1"],
    "relabelled-3": ["--recipe", "bn-domain", "--classmix", "0.5", "--pixel-weight", "confidence",
                     "--relabelled-weight", "3"],
    "pseudo": ["--recipe", "bn-domain", "--classmix", "0", "--labels", "pseudo"],
    "pseudo-classmix": ["--recipe", "bn-domain", "--classmix", "0.5", "--labels", "pseudo"],
}  # fmt: skip
"""Name -> the flags of ``mapsam adapt`` over the default recipe."""


def adapt(out: Path, run: Path, scenes: list[str], flags: list[str], threads: int) -> dict:
    env = os.environ | {"OMP_NUM_THREADS": str(threads), "MAPSAM_PROGRESS": "none"}
    command = [
        sys.executable, "-m", "mapsam", "adapt", *scenes, "--checkpoint", str(CHECKPOINT),
        "--labels-from", str(run), "--source-val", "--out", str(out), *flags,
    ]  # fmt: skip
    subprocess.run(command, check=True, env=env, stdout=subprocess.DEVNULL)
    return read_json(out / "adapt.json", "adaptation record")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument(
        "--seed-run", nargs="+", action="append", required=True, metavar="SEED RUN SCENE",
        help="a seed's name, its `mapsam run` folder and its scenes",
    )  # fmt: skip
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    names = args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown} (known: {', '.join(VARIANTS)})")
    print("| variant | gain per scene | mean | < -0.5 | < +1 | kept start | train s |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name in names:
        gains, kept_start, seconds = [], 0, 0.0
        for seed, run, *scenes in args.seed_run:
            rec = adapt(args.out / seed / name, Path(run), scenes, VARIANTS[name], args.threads)
            for step in rec["steps"]:
                gains.append(step["after"] - step["before"])
                kept_start += step.get("kept") == "start"
                seconds += step["train_seconds"]
        shown = " / ".join(f"{g:+.2f}" for g in gains)
        print(
            f"| {name} | {shown} | {statistics.fmean(gains):+.2f} | "
            f"{sum(g < -0.5 for g in gains)} | {sum(g < 1 for g in gains)} | {kept_start} | "
            f"{seconds / len(gains):.0f} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
