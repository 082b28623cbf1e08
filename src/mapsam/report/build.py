"""``write_report``: one self-contained HTML page (images inline) and a markdown summary."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

from mapsam.errors import InputError
from mapsam.evaluation import THESIS_RULE
from mapsam.io import write_bytes, write_text
from mapsam.report import figures, map_view, panels
from mapsam.report.results import CellResult, Results, load_results
from mapsam.report.tables import all_tables

REPORT_HTML = "report.html"
REPORT_MD = "report.md"
STYLE = """body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1300px;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.5em;font-size:13px}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f3f3f3}
td:first-child{text-align:left}.up{background:#dff3df}.down{background:#f8dede}
.note{color:#666;font-size:12px}img{max-width:100%}pre{background:#f6f6f6;padding:1em}"""


def _img(data: bytes, alt: str) -> str:
    encoded = base64.b64encode(data).decode()
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{encoded}">'


def _panel_pair(res: Results) -> tuple[CellResult, list[CellResult]] | None:
    """The calc cell that picks the frames and the cells shown (grid, calc) beside it."""
    matrix = res.group("matrix") or res.cells
    calc = next((c for c in matrix if c.strategy == "calc"), matrix[0] if matrix else None)
    if calc is None:
        return None
    same = [
        c for c in matrix if c.voxel == calc.voxel and c.name.split()[2:3] == calc.name.split()[2:3]
    ]
    grid = next((c for c in same if c.strategy == "grid"), None)
    return calc, [c for c in (grid, calc) if c is not None]


def adaptation_record(adapt_root: Path, res: Results) -> dict:
    """The record of the adaptation run ``adapt_root``, refused (before the report writes a
    file) when it adapted on none of the run's scenes."""
    from mapsam.adaptation.layout import RECORD_FILE
    from mapsam.io import read_json
    from mapsam.report.adaptation import adapted_scenes

    rec = read_json(adapt_root / RECORD_FILE, "adaptation record")
    theirs = adapted_scenes(rec)
    ours = {m.get("scene_id") for c in res.cells for m in c.per_scene.values()} | {
        str(Path(d).resolve()) for d in res.scene_dirs.values()
    }
    if res.scenes and not set(theirs) & ours:
        raise InputError(
            f"{adapt_root}: adapted on {', '.join(theirs)}, none of which is a scene of "
            f"{res.root} ({', '.join(res.scenes)}); give the adaptation run made on this run's "
            "labels"
        )
    return rec


def adaptation_section(adapt_root: Path, res: Results, rec: dict) -> tuple[list[str], list[str]]:
    """HTML and markdown of a ``mapsam adapt`` run: per scene the labels it trained on, the
    source model and the adapted network on its validation frames; the figure; the same frames
    side by side (``rec``: :func:`adaptation_record`). Images are also written into the run
    folder."""
    from mapsam.report.adaptation import adaptation_figure, examples_png, scene_table

    s = rec.get("summary", {})
    intro = (
        f"Recipe {rec.get('recipe', 'not recorded')} ({adapt_root}): the network adapted to each "
        "scene on the labels above, without GT, scored against GT on the scene's validation "
        "frames (the last 20% of its valid frames, never trained on)."
    )
    if s.get("mean_gain") is not None:
        intro += (
            f" Mean: source model {s['mean_source_model']:.1f}, adapted {s['mean_after']:.1f} "
            f"({s['mean_gain']:+.1f}); the training labels scored {s['mean_label_miou']:.1f}."
        )
    table = scene_table(rec)
    figure = adaptation_figure({rec.get("recipe", "adapted"): rec})
    write_bytes(res.root / "adaptation.png", figure)
    body = ["<h2>Adaptation</h2>", f"<p>{html.escape(intro)}</p>", table.to_html(),
            _img(figure, "adaptation figure")]  # fmt: skip
    md = ["## Adaptation", "", intro, "", table.to_markdown(), "![adaptation](adaptation.png)", ""]
    examples = examples_png(adapt_root, rec)
    if examples is not None:
        write_bytes(res.root / "adaptation_examples.png", examples)
        note = "RGB | GT | source model | adapted network — per-frame mIoU in each title"
        body += ["<h3>Validation frames</h3>", f"<p class='note'>{note}</p>",
                 _img(examples, "validation frames before and after adapting")]  # fmt: skip
        md += ["### Validation frames", "", note, "", "![examples](adaptation_examples.png)", ""]
    return body, md


def write_report(run_root: str | Path, adapt_root: str | Path | None = None) -> tuple[Path, Path]:
    """``RUN/report.html`` and ``RUN/report.md``; with ``adapt_root`` (a ``mapsam adapt`` run on
    this run's labels) an adaptation section too."""
    res = load_results(run_root)
    adapted = adaptation_record(Path(adapt_root), res) if adapt_root is not None else None
    tables = all_tables(res)
    body = [
        f"<h1>mapsam report: {html.escape(res.root.name)}</h1>",
        f"<p>{len(res.scenes)} scenes, {len(res.cells)} configuration(s). mIoU in percent "
        "against GT on the first 80% of valid frames. Tables compared with the thesis score "
        "under its evaluation code's rule (pixels predicted unknown are left out) and also "
        "give mapsam's (they count as misses) and the coverage.</p>",
    ]
    md = [f"# mapsam report: {res.root.name}", ""]
    for t in tables:
        body.append(t.to_html())
        md.append(t.to_markdown())
    views = map_view.run_views(res)
    if views:
        body += ["<h2>The semantic map in 3D</h2>", map_view.view_html(views)]
        md.append(
            "The semantic map of each scene can be turned in 3D in report.html (mesh files: "
            "`<scene>/map_*/mesh.ply`).\n"
        )
    matrix = res.group("matrix")
    if matrix and any(c.deltas(THESIS_RULE) for c in matrix):
        chart = figures.delta_bars(
            res, matrix, "Refined − pseudo per scene (thesis Figure 4.1, unknown ignored)"
        )
        body += ["<h2>Per-scene gain of refinement</h2>", _img(chart, "delta bar chart")]
        write_bytes(res.root / "delta_per_scene.png", chart)
        md.append("![refined minus pseudo per scene](delta_per_scene.png)\n")
    pair = _panel_pair(res)
    if pair:
        calc, shown = pair
        columns = ["RGB", "GT", "pseudo"] + [c.name for c in shown]
        picked = panels.pick_frames(res, calc)
        for kind, title in (
            ("best", "Where refinement helped most"),
            ("worst", "Failure cases: where refinement hurt most"),
        ):
            ids: set[int] = set()
            rows = [panels.panel(res, s, i, shown, ids) for s, i, _ in picked[kind]]
            if rows:
                data = panels.panel_png(rows, ids)
                body += [
                    f"<h2>{title}</h2>",
                    f"<p class='note'>{' | '.join(columns)} — per-frame mIoU in each title</p>",
                    _img(data, title),
                ]
                name = f"panels_{kind}.png"
                write_bytes(res.root / name, data)
                md.append(f"### {title}\n\n![{title}]({name})\n")
    if adapt_root is not None:
        adapt_body, adapt_md = adaptation_section(Path(adapt_root), res, adapted)
        body += adapt_body
        md += adapt_md
    record = {"run": res.config, "experiment": res.experiment}
    body += [
        "<h2>Configuration</h2>",
        f"<pre>{html.escape(json.dumps(record, indent=2))}</pre>",
    ]
    page = (
        "<!doctype html><html><head><meta charset='utf-8'><title>mapsam report</title>"
        f"<style>{STYLE}</style></head><body>{''.join(body)}</body></html>"
    )
    html_path, md_path = res.root / REPORT_HTML, res.root / REPORT_MD
    write_text(html_path, page)
    write_text(md_path, "\n".join(md))
    return html_path, md_path
