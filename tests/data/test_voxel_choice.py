"""``--voxel auto``: a voxel fitted to the scene's view, how it is recorded, and the warning."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from conftest import room_frames
from mapsam.cli import build_parser, main
from mapsam.config import add_arguments, from_args
from mapsam.data import Frame, Scene, SceneWriter
from mapsam.data.voxel_choice import TARGET_PX, choose_voxel_size, scene_voxel_choice
from mapsam.errors import InputError
from mapsam.mapping import MapConfig, SemanticMap
from mapsam.mapping.config import scene_map_config
from mapsam.pipeline.config import RunConfig
from mapsam.pipeline.run import scene_voxels


def write_box_scene(root, scale: float):
    """``room_frames``' box and camera path shrunk by ``scale`` about the origin: the same
    views of a box ``scale`` times smaller (median depth 3.66 m x scale; fx 256 at 320x240)."""
    writer = SceneWriter(root, color_ext="png")
    for f in room_frames(n=4, size=(64, 48)):
        pose = f.pose.copy()
        pose[:3, 3] *= scale
        depth = f.depth * np.float32(scale)
        writer.write(Frame(f.index, f.rgb, depth, pose, f.K_color, f.K_depth))
    return root


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """A room (5 cm span 3.5 px at its median depth) and the box at close range (35 px)."""
    root = tmp_path_factory.mktemp("voxel")
    return write_box_scene(root / "room", 1.0), write_box_scene(root / "close", 0.1)


def test_the_rule_keeps_rooms_at_5cm_and_fits_close_views():
    assert choose_voxel_size(3.3, 288.6) == 0.05  # a generated room: 4.4 px at 5 cm
    assert choose_voxel_size(1.354, 288.6) == 0.05  # the closest generated bathroom: 10.7 px
    assert choose_voxel_size(1.0, 288.6) == 0.03  # 14.4 px at 5 cm, 8.7 at 3 cm
    assert choose_voxel_size(0.508, 307.6) == 0.01  # the real shelf: 12.1 px at 2 cm
    assert choose_voxel_size(0.05, 307.6) == 0.01  # never finer than the list
    assert choose_voxel_size(None, 300.0) == 0.05  # no depth: nothing to fit


def test_scene_choice_at_close_range_and_in_a_room(scenes):
    room, close = (scene_voxel_choice(Scene(s)) for s in scenes)
    assert room.voxel_size == 0.05 and room.median_depth_m == pytest.approx(3.66, abs=0.01)
    assert room.fx == pytest.approx(256) and room.frames_sampled == 4
    assert close.voxel_size == 0.01 and close.footprint_px == pytest.approx(7.0, abs=0.1)
    assert close.footprint_of(0.02) > TARGET_PX  # the next size up is too coarse
    # the working size sets the footprint: at 160x120, 3 cm spans 10.5 px there
    assert scene_voxel_choice(Scene(scenes[1], size=(160, 120))).voxel_size == 0.03


def test_info_reports_the_suggested_voxel(scenes, capsys):
    assert main(["info", str(scenes[1]), "--json"]) == 0
    suggested = json.loads(capsys.readouterr().out)["suggested_voxel"]
    assert suggested["voxel_size"] == 0.01 and suggested["rule"] == "auto"
    assert suggested["footprints_px"]["0.05"] == pytest.approx(35, abs=0.5)
    assert main(["info", str(scenes[1])]) == 0
    assert "suggested_voxel    0.01 m (7.0 px at the median depth 0.37 m" in capsys.readouterr().out


def test_map_voxel_auto_by_default_records_the_choice(scenes, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MAPSAM_PROGRESS", "0")
    out = tmp_path / "map.npz"
    assert main(["map", str(scenes[1]), "--labels", "none", "--no-mesh", "--out", str(out)]) == 0
    assert "--voxel auto chose 0.01 m (7.0 px" in capsys.readouterr().err
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["config"]["voxel_size"] == 0.01 and record["voxel_warning"] is None
    assert record["voxel_choice"]["rule"] == "auto"
    assert record["voxel_choice"]["voxel_size"] == 0.01
    assert SemanticMap.load(out).config.voxel_size == 0.01


@pytest.mark.parametrize(
    ("which", "voxel", "warned"), [(1, "0.05", True), (1, "0.03", False), (0, "0.05", False)]
)
def test_map_warns_when_the_voxel_is_too_coarse_for_the_view(
    scenes, tmp_path, monkeypatch, capsys, which, voxel, warned
):
    monkeypatch.setenv("MAPSAM_PROGRESS", "0")
    out = tmp_path / "map.npz"
    assert main(["map", str(scenes[which]), "--labels", "none", "--no-mesh", "--voxel", voxel,
                 "--out", str(out)]) == 0  # fmt: skip
    err = capsys.readouterr().err
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["voxel_choice"] is None and record["config"]["voxel_size"] == float(voxel)
    if warned:
        assert f"warning: {scenes[which]}: a 0.05 m voxel spans 35 px" in err
        assert "use --voxel 0.01 (7.0 px) or --voxel auto" in err
        assert record["voxel_warning"].startswith("a 0.05 m voxel spans 35 px")
    else:
        assert "voxel spans" not in err and record["voxel_warning"] is None


def test_run_chooses_and_warns_once_per_scene_before_mapping(scenes, capsys):
    cfg = RunConfig()
    cfg.map.voxel_size = 0.05
    choices = scene_voxels([Scene(s) for s in scenes], cfg)
    assert {name: c.voxel_size for name, c in choices.items()} == {"room": 0.05, "close": 0.01}
    err = capsys.readouterr().err
    assert "warning: close: a 0.05 m voxel spans 35 px" in err and "room" not in err
    scene_voxels([Scene(s) for s in scenes], RunConfig())  # the default: auto
    err = capsys.readouterr().err
    assert "notice: close: --voxel auto chose 0.01 m" in err
    assert "notice: room: --voxel auto chose 0.05 m" in err and "warning" not in err


@pytest.mark.parametrize(("argv", "default"), [
    (["run", "x", "--out", "o"], "auto"),
    (["map", "x", "--out", "o"], "auto"),
    (["online", "x", "--checkpoint", "c", "--out", "o"], 0.05),  # a stream has no scene to fit
])  # fmt: skip
def test_commands_that_map_whole_scenes_fit_the_voxel_by_default(argv, default):
    assert build_parser(argv[0]).parse_args(argv).voxel_size == default


def test_the_flag_takes_auto_and_the_map_itself_keeps_5cm():
    assert RunConfig().map.voxel_size == scene_map_config().voxel_size == "auto"
    parser = argparse.ArgumentParser()
    add_arguments(parser, MapConfig)
    assert from_args(MapConfig, parser.parse_args([])).voxel_size == 0.05
    assert from_args(MapConfig, parser.parse_args(["--voxel", "Auto"])).voxel_size == "auto"
    assert from_args(MapConfig, parser.parse_args(["--voxel", "0.02"])).voxel_size == 0.02
    with pytest.raises(SystemExit):
        parser.parse_args(["--voxel", "fine"])
    assert MapConfig(voxel_size="auto").validate(auto=True).voxel_size == "auto"
    with pytest.raises(InputError, match="voxel_size 'auto' is chosen per scene"):
        SemanticMap(MapConfig(voxel_size="auto"))  # a command that maps no scene of its own
    with pytest.raises(InputError, match="voxel_size must be metres or 'auto', got 'fine'"):
        MapConfig(voxel_size="fine").validate(auto=True)


def test_online_refuses_auto_before_any_work(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["online", str(tmp_path / "stream"), "--checkpoint", str(tmp_path / "none.pt"),
                 "--voxel", "auto", "--out", str(out)]) == 2  # fmt: skip
    assert "voxel_size 'auto' is chosen per scene" in capsys.readouterr().err
    assert not out.exists()
