"""Depth units measured from the poses: tiny rooms whose depth is written at a known wrong scale."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from conftest import room_frames, write_room_scene, write_tiny_scene
from mapsam.cli import main
from mapsam.data import Scene
from mapsam.data.depth_check import check_scene_depth, common_scale, measure_scene_depth_scale
from mapsam.data.depth_scale import DepthView, measure_depth_factor


def suggested(warning: str) -> float:
    """The --depth-scale a warning tells to re-import with."""
    return float(re.search(r"--depth-scale ([\d.]+) ", warning).group(1))


def info_json(capsys, scene) -> dict:
    assert main(["info", str(scene), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("factor", [0.3, 2.0, 5.0])
def test_measured_scale_undoes_a_known_wrong_one(tmp_path, factor):
    write_room_scene(tmp_path / "s", factor)
    measured = measure_scene_depth_scale(Scene(tmp_path / "s", size=None))
    assert measured["units_per_metre"] == pytest.approx(1000 * factor, rel=0.02)
    low, high = measured["spread_units_per_metre"]
    assert low <= measured["units_per_metre"] <= high and measured["agreeing_share"] > 0.5


def test_info_names_the_measured_scale_where_the_median_guess_is_wrong(tmp_path, capsys):
    # 5000 units per metre read as millimetres: median 17.5 m; the median alone guesses 10000
    write_room_scene(tmp_path / "s", 5.0)
    info = info_json(capsys, tmp_path / "s")
    assert info["depth_scale"]["read_with"] == 1000
    assert info["depth_scale"]["measured"]["units_per_metre"] == pytest.approx(5000, rel=0.02)
    warning = info["depth_warning"]
    assert "implausible" in warning and "views agree" in warning
    assert "--depth-scale 5000 " in warning and "10000" not in warning
    assert main(["info", str(tmp_path / "s")]) == 0
    captured = capsys.readouterr()
    assert "the views agree at 49" in captured.out or "the views agree at 50" in captured.out
    assert "--depth-scale 5000 " in captured.err


def test_a_wrong_scale_with_a_plausible_median_is_caught(tmp_path, capsys):
    write_room_scene(tmp_path / "s", 2.0)  # median 7 m: plausible, but twice too deep
    info = info_json(capsys, tmp_path / "s")
    assert info["depth"]["median_m"] < 8
    assert suggested(info["depth_warning"]) == pytest.approx(2000, rel=0.02)
    write_room_scene(tmp_path / "t")
    assert info_json(capsys, tmp_path / "t")["depth_warning"] is None


def test_poses_without_translation_cannot_tell_and_the_warning_says_it_guesses(tmp_path, capsys):
    write_room_scene(tmp_path / "s", 5.0, translate=False)
    info = info_json(capsys, tmp_path / "s")
    measured = info["depth_scale"]["measured"]
    assert measured["units_per_metre"] is None and "without translation" in measured["reason"]
    assert "a guess" in info["depth_warning"] and "without translation" in info["depth_warning"]
    assert main(["info", str(tmp_path / "s")]) == 0
    assert "the views cannot tell" in capsys.readouterr().out


def test_too_few_valid_pixels_cannot_tell():
    frames = room_frames()
    views = [DepthView(f.depth.copy(), f.K_depth, f.pose) for f in frames[:2]]
    for v in views:
        v.depth[:, 3:] = 0
    found = measure_depth_factor([(views[0], views[1])])
    assert found.factor is None and "too few valid depth pixels" in found.reason


def test_moving_along_a_flat_wall_cannot_tell(tmp_path):
    write_tiny_scene(tmp_path / "s")  # every frame sees the same plane, the camera moves along x
    measured = measure_scene_depth_scale(Scene(tmp_path / "s", size=None))
    assert measured["units_per_metre"] is None and "parallax" in measured["reason"]


def test_map_warns_with_the_measured_scale_only_when_the_median_is_implausible(tmp_path, capsys):
    write_room_scene(tmp_path / "s", 5.0)
    warning = check_scene_depth(Scene(tmp_path / "s", size=None))
    assert warning and "views agree" in warning and "--depth-scale 5000 " in warning
    write_room_scene(tmp_path / "t", 2.0)
    assert check_scene_depth(Scene(tmp_path / "t", size=None)) is None  # not measured
    warning = check_scene_depth(Scene(tmp_path / "t", size=None), measure=True)
    assert suggested(warning) == pytest.approx(2000, rel=0.02)


def test_common_scale_snaps_only_near_a_round_one():
    assert common_scale(9992.0) == 10000 and common_scale(5180.0) == 5000
    assert common_scale(1990.0) == 1990 and common_scale(298.6) == 299
    assert np.isclose(common_scale(7123.0), 7120)
