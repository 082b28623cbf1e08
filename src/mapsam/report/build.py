"""``write_report``: one self-contained HTML page (images inline) and a markdown summary."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

from mapsam import labels as nyu40
from mapsam.evaluation import THESIS_RULE
from mapsam.io import write_bytes, write_text
from mapsam.report import figures, panels
from mapsam.report.results import CellResult, Results, load_results
from mapsam.report.tables import all_tables

REPORT_HTML = "report.html"
REPORT_MD = "report.md"
STYLE = """body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1300px;color:#222}
table{border-collapse:collapse;margin:.5em 0 1.5em;font-size:13px}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f3f3f3}
td:first-child{text-align:left}.up{background:#dff3df}.down{background:#f8dede}
.note{color:#666;font-size:12px}img{max-width:100%}pre{background:#f6f6f6;padding:1em}
.legend span{display:inline-block;margin:2px 8px 2px 0;font-size:12px}
.legend i{display:inline-block;width:12px;height:12px;margin-right:4px;vertical-align:middle}"""


def _img(data: bytes, alt: str) -> str:
    encoded = base64.b64encode(data).decode()
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{encoded}">'


def _legend(res: Results) -> str:
    ids = set()
    for c in res.cells:
        for m in c.per_scene.values():
            ev = m.get("evaluation") or {}
            ids |= {nyu40.ID[n] for n in ev.get("pseudo", {}).get("per_class_iou", {})}
    spans = "".join(
        f"<span><i style='background:rgb{tuple(int(x) for x in nyu40.PALETTE[i])}'>"
        f"</i>{nyu40.NAMES[i]}</span>"
        for i in sorted(ids)
    )
    return f"<div class='legend'>{spans}</div>"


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


def write_report(run_root: str | Path) -> tuple[Path, Path]:
    res = load_results(run_root)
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
            rows = [panels.panel(res, s, i, shown) for s, i, _ in picked[kind]]
            if rows:
                data = panels.panel_png(rows)
                body += [
                    f"<h2>{title}</h2>",
                    f"<p class='note'>{' | '.join(columns)} — per-frame mIoU in each title</p>",
                    _img(data, title),
                ]
                name = f"panels_{kind}.png"
                write_bytes(res.root / name, data)
                md.append(f"### {title}\n\n![{title}]({name})\n")
        body.append(_legend(res))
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
