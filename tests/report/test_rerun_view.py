"""``mapsam view --save``: a recording that Rerun's own reader reads back with the frames, the
poses, every label image (named by the NYU40 annotation context) and the semantic mesh."""

from __future__ import annotations

import sys

import pytest

from mapsam import labels as nyu40
from mapsam.cli import main
from mapsam.errors import InputError

rerun_chunk = pytest.importorskip("rerun.chunk", reason="the view extra (rerun-sdk) is missing")


def read_back(path):
    chunks = list(rerun_chunk.RrdReader(path).stream())
    rows: dict[str, int] = {}
    for c in chunks:
        rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    (context,) = [c for c in chunks if c.entity_path == "/"]
    batch = context.to_record_batch()
    (classes,) = batch.column(batch.schema.names.index("AnnotationContext:context")).to_pylist()[0]
    info = [c["class_description"]["info"] for c in classes]
    return rows, {c["id"]: (c["label"], c["color"].to_bytes(4, "big")[:3]) for c in info}


def test_view_saves_a_run_as_a_recording_that_reads_back(plane_run, tmp_path, capsys):
    run, scene_dir, _ = plane_run
    rrd = tmp_path / "out" / "run.rrd"
    assert main(["view", str(run), "--save", str(rrd)]) == 0
    assert "view: 3 frames to" in capsys.readouterr().out
    rows, names = read_back(rrd)
    s = f"/{scene_dir.name}"
    for entity in ("camera", "camera/image", "camera/image/rgb", "camera/image/depth",
                   "camera/image/pseudo", "camera/image/refined", "camera/image/gt"):  # fmt: skip
        assert rows.get(f"{s}/{entity}") == 3, entity  # one row a frame
    assert rows[f"{s}/mesh"] == 1 and rows[f"{s}/path"] == 1
    assert f"{s}/camera/image/deeplab" not in rows  # the run holds no DeepLab folder
    assert names == {i: (n, bytes(nyu40.PALETTE[i])) for i, n in enumerate(nyu40.NAMES)}
    assert [p.name for p in rrd.parent.iterdir()] == ["run.rrd"]  # no temporary left

    # A scene folder alone: its frames, depth, poses and GT; every second frame with --every 2.
    assert main(["view", str(scene_dir), "--save", str(tmp_path / "s.rrd"), "--every", "2"]) == 0
    rows, _ = read_back(tmp_path / "s.rrd")
    assert rows[f"{s}/camera/image/gt"] == 2 and f"{s}/mesh" not in rows


def test_view_refusals_name_the_problem(plane_run, tmp_path, capsys, monkeypatch):
    run, _, _ = plane_run
    assert main(["view", str(run), "--scene", "nope", "--save", str(tmp_path / "a.rrd")]) == 2
    assert "no scene nope" in capsys.readouterr().err
    assert not (tmp_path / "a.rrd").exists()
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(run)]) == 2  # no --save and no screen: says what to do
    assert "no screen to show the Rerun viewer on" in capsys.readouterr().err
    from mapsam.report import rerun_log

    monkeypatch.setitem(sys.modules, "rerun", None)
    with pytest.raises(InputError, match=r"pip install 'mapsam\[view\]'"):
        rerun_log.import_rerun()
