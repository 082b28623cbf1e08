"""Report tables from a run's metrics: the thesis' rule in the thesis tables, both rules and
the coverage beside it, and records written before both rules were kept."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mapsam.evaluation import ConfusionMatrix
from mapsam.report.results import load_results
from mapsam.report.tables import all_tables


def evaluation(holes: int) -> dict:
    """DeepLab right everywhere, pseudo right but ``holes`` of 10 chair rows unknown, refined
    right with one row wrong."""
    gt = np.full((10, 10), 5, np.uint8)
    pseudo = gt.copy()
    pseudo[:holes] = 0
    refined = gt.copy()
    refined[0] = 7
    return {
        "deeplab": ConfusionMatrix().update(gt, gt).to_dict(),
        "pseudo": ConfusionMatrix().update(pseudo, gt).to_dict(),
        "refined": ConfusionMatrix().update(refined, gt).to_dict(),
    }


def write_run(root, evaluations: dict) -> None:
    scenes = {
        name: {"scene": name, "voxel_size": 0.05, "strategy": "calc", "options": "erd+nWm+Ns",
               "evaluation": ev, "timings": {}, "dirs": {}}
        for name, ev in evaluations.items()
    }  # fmt: skip
    (root / "metrics.json").write_text(json.dumps({"scenes": scenes}))
    (root / "config.json").write_text(json.dumps({"scenes": list(scenes)}))


def test_thesis_tables_score_under_its_rule_and_give_both_and_the_coverage(tmp_path):
    write_run(tmp_path, {"a": evaluation(4), "b": evaluation(2)})
    first, refined_ignore, refined_miss, delta, _timing = all_tables(load_results(tmp_path))
    assert "thesis protocol: unknown predictions ignored" in first.title
    assert first.header == ["Scene", "DeepLab", "Pseudo 5 cm", "DeepLab (miss)",
                            "Pseudo 5 cm (miss)", "Coverage pseudo 5 cm"]  # fmt: skip
    assert first.rows[0] == ["a", "100.0", "100.0", "100.0", "60.0", "60.0"]
    assert first.rows[-1] == ["Avg", "100.0", "100.0", "100.0", "70.0", "70.0"]
    assert "ignored" in refined_ignore.title and "misses" in refined_miss.title
    # refined: chair IoU 0.9 and a false class-7 row with IoU 0 -> (90 + 0) / 1 class in GT
    assert refined_ignore.rows[0][1:] == ["100.0", "90.0"]
    assert refined_miss.rows[0][1:] == ["60.0", "90.0"]
    assert delta.rows[0][3:] == ["-10.00", "0.00", "+20.00", "14.14", "70.0", "100.0"]


def test_records_from_before_both_rules_show_the_miss_figure_only(tmp_path):
    ev = evaluation(4)
    for entry in ev.values():
        del entry["protocols"], entry["coverage"]
    write_run(tmp_path, {"a": ev})
    first = all_tables(load_results(tmp_path))[0]
    assert first.rows[0] == ["a", "–", "–", "100.0", "60.0", "–"]
    assert load_results(tmp_path).cells[0].miou("a", "pseudo", "ignore") is None
    assert load_results(tmp_path).cells[0].miou("a", "pseudo") == pytest.approx(60)
