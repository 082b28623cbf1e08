"""``mapsam adapt-report RUN... --out DIR``: compare adaptation runs in one table and figure.

Each run is a ``mapsam adapt`` folder; the unadapted source model (from the first run's record)
appears as "no adaptation", so the runs must share the scenes, the source checkpoint and the
source-validation scenes. Writes DIR/adaptation.md and DIR/adaptation.png.
"""

from __future__ import annotations

import argparse

HELP = "table and figure comparing `mapsam adapt` runs"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("adapt-report", help=HELP)
    p.add_argument("runs", nargs="+", help="adaptation run folders")
    p.add_argument("--names", nargs="*", default=None, help="a label per run (default: folder)")
    p.add_argument("--out", required=True, help="folder for adaptation.md and adaptation.png")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mapsam.adaptation.layout import RECORD_FILE
    from mapsam.errors import InputError
    from mapsam.io import read_json, write_bytes, write_text
    from mapsam.output_folder import owned_folder
    from mapsam.report.adaptation import adaptation_figure, adaptation_table, adapted_scenes

    names = args.names or [Path(r).name for r in args.runs]
    if len(names) != len(args.runs):
        raise InputError(f"{len(names)} names for {len(args.runs)} runs")
    runs = {
        n: read_json(Path(r) / RECORD_FILE, "adaptation metrics")
        for n, r in zip(names, args.runs, strict=True)
    }
    scenes = {n: adapted_scenes(rec) for n, rec in runs.items()}
    if len(set(scenes.values())) > 1:
        listed = "; ".join(f"{n}: {', '.join(ids)}" for n, ids in scenes.items())
        raise InputError(
            f"the runs adapted on different scene sequences ({listed}); compare like with like"
        )
    # "no adaptation" is the first run's source model on its source-validation set: every run's
    # gains and source change must be against the same one.
    references = {n: (rec["checkpoint"], tuple(rec["source_val"])) for n, rec in runs.items()}
    if len(set(references.values())) > 1:
        listed = "; ".join(
            f"{n}: {ckpt}, source val {val[0] if val else 'none'}"
            + (f" (+{len(val) - 1} more)" if len(val) > 1 else "")
            for n, (ckpt, val) in references.items()
        )
        raise InputError(
            "the runs start from different source checkpoints or score different source "
            f"validation scenes, so they share no 'no adaptation' ({listed}); compare like "
            "with like"
        )
    out = Path(args.out)
    table = adaptation_table(runs)
    with owned_folder(out, "adapt-report"):  # a folder of the user's is never written over
        write_bytes(out / "adaptation.png", adaptation_figure(runs))
        write_text(out / "adaptation.md", table + "\n![adaptation](adaptation.png)\n")
    print(table)
    print(f"wrote {out / 'adaptation.md'} and {out / 'adaptation.png'}")
    return 0
