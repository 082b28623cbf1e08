"""The thesis' tables (4.1-4.4) from a run's results, as markdown and HTML."""

from __future__ import annotations

import html
from dataclasses import dataclass, field

from mapsam.evaluation import THESIS_RULE, UnknownRule
from mapsam.report.results import CellResult, Results


@dataclass
class Table:
    title: str
    header: list[str]
    rows: list[list[str]]
    note: str = ""
    signed: set[int] = field(default_factory=set)
    """Columns holding deltas, coloured green / red in HTML."""

    def to_markdown(self) -> str:
        lines = [
            f"### {self.title}",
            "",
            "| " + " | ".join(self.header) + " |",
            "|" + "---|" * len(self.header),
        ]
        lines += ["| " + " | ".join(r) + " |" for r in self.rows]
        if self.note:
            lines += ["", self.note]
        return "\n".join(lines) + "\n"

    def to_html(self) -> str:
        head = "".join(f"<th>{html.escape(h)}</th>" for h in self.header)
        body = []
        for row in self.rows:
            cells = []
            for j, v in enumerate(row):
                cls = ""
                if j in self.signed and v.startswith("+") and v != "+0.00":
                    cls = ' class="up"'
                elif j in self.signed and v.startswith("-"):
                    cls = ' class="down"'
                cells.append(f"<td{cls}>{html.escape(v)}</td>")
            body.append("<tr>" + "".join(cells) + "</tr>")
        note = f"<p class='note'>{html.escape(self.note)}</p>" if self.note else ""
        return (
            f"<h3>{html.escape(self.title)}</h3><table><thead><tr>{head}</tr></thead>"
            f"<tbody>{''.join(body)}</tbody></table>{note}"
        )


def fmt(v: float | None, signed: bool = False) -> str:
    if v is None:
        return "–"
    return f"{v:+.2f}" if signed else f"{v:.1f}"


def _mean(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


RULE_NOTE = {
    "ignore": "thesis protocol: unknown predictions ignored",
    "miss": "unknown predictions counted as misses",
}
"""How a table title names the ``unknown`` rule it was scored under."""
COVERAGE_NOTE = (
    "ignore: the thesis' evaluation code leaves pixels predicted unknown out; miss: mapsam's "
    "rule counts them wrong; coverage: percent of GT-labelled pixels that got a label."
)


def pseudo_table(res: Results) -> Table:
    """Table 4.1: per scene, DeepLab and the pseudo-labels of each voxel size, under both
    rules, with the pseudo-labels' coverage."""
    by_voxel: dict[float, CellResult] = {}
    for c in res.cells:
        by_voxel.setdefault(c.voxel, c)
    voxels = sorted(by_voxel)
    names = ["DeepLab", *[f"Pseudo {v * 100:g} cm" for v in voxels]]
    header = ["Scene", *names, *[f"{n} (miss)" for n in names]]
    header += [f"Coverage {n[0].lower()}{n[1:]}" for n in names[1:]]
    first = by_voxel[voxels[0]] if voxels else None
    rows, cols = [], [[] for _ in range(len(header) - 1)]
    for s in res.scenes:
        vals = []
        for rule in (THESIS_RULE, "miss"):
            vals += [first.miou(s, "deeplab", rule) if first else None]
            vals += [by_voxel[v].miou(s, "pseudo", rule) for v in voxels]
        vals += [by_voxel[v].coverage(s, "pseudo") for v in voxels]
        for col, v in zip(cols, vals, strict=True):
            col.append(v)
        rows.append([s, *[fmt(v) for v in vals]])
    rows.append(["Avg", *[fmt(_mean(c)) for c in cols]])
    return Table(
        f"DeepLab and pseudo-label mIoU per scene (thesis Table 4.1; {RULE_NOTE[THESIS_RULE]})",
        header,
        rows,
        note=COVERAGE_NOTE,
    )


def cells_table(
    res: Results, cells: list[CellResult], title: str, reference: str, unknown: UnknownRule
) -> Table:
    """Refined mIoU of each cell per scene, beside the pseudo-labels it started from."""
    header = ["Scene", reference, *[c.name for c in cells]]
    rows = []
    base = cells[0] if cells else None
    for s in res.scenes:
        rows.append(
            [
                s,
                fmt(base.miou(s, "pseudo", unknown) if base else None),
                *[fmt(c.miou(s, "refined", unknown)) for c in cells],
            ]
        )
    rows.append(
        [
            "Avg",
            fmt(_mean([base.miou(s, "pseudo", unknown) for s in res.scenes]) if base else None),
            *[fmt(_mean([c.miou(s, "refined", unknown) for s in res.scenes])) for c in cells],
        ]
    )
    return Table(f"{title} ({RULE_NOTE[unknown]})", header, rows)


def delta_table(res: Results, cells: list[CellResult], title: str) -> Table:
    """Table 4.4: mean and std over scenes of refined - pseudo, per configuration, under the
    thesis' rule and under ``miss``, with the mean coverage before and after refinement."""
    rows = []
    for c in cells:
        row = [
            c.name,
            fmt(_mean([c.miou(s, "pseudo", THESIS_RULE) for s in res.scenes])),
            fmt(_mean([c.miou(s, "refined", THESIS_RULE) for s in res.scenes])),
        ]
        for rule in (THESIS_RULE, "miss"):
            stats = c.delta_stats(rule)
            row += [fmt(stats[0], True), f"{stats[1]:.2f}"] if stats else ["–", "–"]
        row += [fmt(_mean([c.coverage(s, k) for s in res.scenes])) for k in ("pseudo", "refined")]
        rows.append(row)
    return Table(
        f"{title} ({RULE_NOTE[THESIS_RULE]})",
        [
            "Configuration",
            "Pseudo",
            "Refined",
            "Mean delta",
            "Std",
            "Mean delta (miss)",
            "Std (miss)",
            "Coverage pseudo",
            "Coverage refined",
        ],
        rows,
        note="Thesis (ScanNet 0-9): 3 cm calc +0.71 (0.90), grid +0.69 (1.62); "
        "5 cm calc +1.77 (1.26), grid +1.85 (2.09). " + COVERAGE_NOTE,
        signed={3, 5},
    )


def timing_table(res: Results) -> Table:
    """Wall time per stage: seconds per scene and per computed frame (first cell that ran it)."""
    rows = []
    for s in res.scenes:
        for stage in ("segment", "integrate", "render", "refine"):
            seen = None
            for c in res.cells:
                t = c.per_scene.get(s, {}).get("timings", {}).get(stage)
                if t and (t.get("frames_computed") or t.get("frames")):
                    seen = (c.name, t)
                    break
            if seen:
                name, t = seen
                n = t.get("frames_computed", t.get("frames"))
                per = t["seconds"] / n if n else None
                rows.append(
                    [
                        s,
                        stage,
                        name if stage == "refine" else "",
                        f"{t['seconds']:.1f}",
                        str(n),
                        f"{1000 * per:.0f}" if per else "–",
                    ]
                )
    return Table(
        "Wall time per stage",
        ["Scene", "Stage", "Cell", "Seconds", "Frames", "ms/frame"],
        rows,
        note="Machine: as recorded in the run; refine times include SAM's encoder "
        "only for the first cell that embedded a frame (later cells reuse it).",
    )


def all_tables(res: Results) -> list[Table]:
    matrix, ablations = res.group("matrix"), res.group("ablation")
    tables = [pseudo_table(res)]
    if matrix:
        for rule in (THESIS_RULE, "miss"):
            tables.append(
                cells_table(
                    res,
                    matrix,
                    "Refined mIoU per scene and configuration",
                    "Pseudo (first cell)",
                    rule,
                )
            )
        title = "Refined minus pseudo mIoU over scenes, per configuration (thesis Table 4.4)"
        tables.append(delta_table(res, matrix, title))
    if ablations:
        reference = f"Pseudo {ablations[0].voxel * 100:g} cm"
        for rule in (THESIS_RULE, "miss"):
            tables.append(
                cells_table(
                    res,
                    ablations,
                    "Ablations of the calculated strategy (thesis Table 4.2)",
                    reference,
                    rule,
                )
            )
        tables.append(delta_table(res, ablations, "Ablations: refined minus pseudo over scenes"))
    tables.append(timing_table(res))
    return tables
