"""``mapsam map`` / ``mapsam render`` on a small exact scene, and the mapping benchmark."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from mapsam.bench import mapping as bench
from mapsam.cli import main
from mapsam.data import Scene, SceneWriter
from mapsam.io import read_single_channel, write_image
from mapsam.testing.analytic_scene import furnished_room, orbit_poses, pinhole

SIZE = (80, 60)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    """The furnished room seen from 16 poses (one without tracking), written as a scene."""
    root = tmp_path_factory.mktemp("room")
    room = furnished_room()
    frames = room.frames(orbit_poses(room, 16), pinhole(SIZE), SIZE)
    frames[3].pose = np.full((4, 4), -np.inf)
    writer = SceneWriter(root, color_ext="png")
    for f in frames:
        writer.write(f)
    return root


def test_map_then_render_gives_pseudo_labels_close_to_gt(scene_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MAPSAM_PROGRESS", "0")
    out = tmp_path / "map.npz"
    size = ["--size", "80x60"]
    assert main(["map", str(scene_dir), "--labels", "gt", "--voxel", "0.05", "--out", str(out),
                 *size]) == 0  # fmt: skip
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["counters"] == {"integrated": 15, "skipped_pose": 1}
    assert record["end_to_end_seconds"] > record["seconds"]  # saving and the mesh too
    fps = record["frames_per_second"], record["end_to_end_frames_per_second"]
    printed = capsys.readouterr().out
    assert f"integration {record['seconds']:.1f} s ({fps[0]:.1f} frames/s)" in printed
    assert f"end to end {record['end_to_end_seconds']:.1f} s ({fps[1]:.1f} frames/s)" in printed
    assert out.with_suffix(".ply").stat().st_size > 10_000
    pseudo = tmp_path / "pseudo"
    assert main(["render", str(out), str(scene_dir), "--out", str(pseudo), "--depth", *size]) == 0
    scene = Scene(scene_dir, size=SIZE)
    agree = total = 0
    for i in scene.frame_ids:
        if i == 3:
            assert not (pseudo / "3.png").exists()
            continue
        label = read_single_channel(pseudo / f"{i}.png", (np.uint8,), "label")
        conf = read_single_channel(pseudo / "confidence" / f"{i}.png", (np.uint8,), "conf")
        depth = read_single_channel(pseudo / "depth" / f"{i}.png", (np.uint16,), "depth")
        assert label.shape == conf.shape == depth.shape == (60, 80)
        gt = scene.read_gt(i)
        agree += int((label == gt).sum())
        total += gt.size
        assert (conf[label > 0] > 0).all()
    assert agree / total > 0.95
    assert json.loads((pseudo / "render.json").read_text())["frames"] == 15
    smoothed = tmp_path / "smoothed"
    assert main(["render", str(out), str(scene_dir), "--out", str(smoothed), "--every", "5",
                 "--smoothing-sigma", "1", *size]) == 0  # fmt: skip
    assert json.loads((smoothed / "render.json").read_text())["smoothing_sigma"] == 1
    differ = [(read_single_channel(smoothed / f"{i}.png", (np.uint8,), "label")
               != read_single_channel(pseudo / f"{i}.png", (np.uint8,), "label")).mean()
              for i in (0, 5, 10)]  # fmt: skip
    assert 0 < max(differ) < 0.05


def test_map_takes_a_label_folder_with_confidence(scene_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("MAPSAM_PROGRESS", "0")
    scene = Scene(scene_dir, size=SIZE)
    labels = tmp_path / "labels"
    for i in scene.frame_ids:  # odd frames: confident 7; even frames: unsure 9
        write_image(labels / f"{i}.png", np.full((60, 80), 7 if i % 2 else 9, np.uint8))
        conf = np.full((60, 80), 255 if i % 2 else 100, np.uint8)
        write_image(labels / "confidence" / f"{i}.png", conf)
    out = tmp_path / "map.npz"
    assert main(["map", str(scene_dir), "--labels", str(labels), "--out", str(out), "--size",
                 "80x60", "--min-confidence", "0.5", "--no-mesh"]) == 0  # fmt: skip
    assert not out.with_suffix(".ply").exists()
    pseudo = tmp_path / "pseudo"
    assert main(["render", str(out), str(scene_dir), "--out", str(pseudo), "--size", "80x60"]) == 0
    rendered = [read_single_channel(pseudo / f"{i}.png", (np.uint8,), "label") for i in (0, 1)]
    assert not any((label == 9).any() for label in rendered)
    assert (rendered[1] == 7).mean() > 0.8


def test_map_reports_bad_input_without_traceback(scene_dir, tmp_path, capsys):
    args = ["map", str(scene_dir), "--labels", str(tmp_path / "nowhere"), "--out", "x.npz"]
    assert main(args) == 2
    assert "--labels" in capsys.readouterr().err
    wrong = tmp_path / "wrong"
    for i in Scene(scene_dir).frame_ids:
        write_image(wrong / f"{i}.png", np.ones((10, 10), np.uint8))
    args = ["map", str(scene_dir), "--labels", str(wrong), "--out", str(tmp_path / "m.npz"),
            "--size", "80x60"]  # fmt: skip
    assert main(args) == 2
    assert "does not match" in capsys.readouterr().err
    args = ["map", str(scene_dir), "--out", str(tmp_path / "t.npz"), "--map-threads", "0"]
    assert main(args) == 2
    assert "threads 0" in capsys.readouterr().err
    assert not (tmp_path / "t.npz").exists()


def test_bench_reports_rates_and_accuracy():
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(
        ["--voxels", "0.1", "--sizes", "64x48", "--frames", "6", "--renders", "3", "--repeats",
         "1", "--no-open3d", "--room-voxel", "0.2", "--torch-ops"]
    )  # fmt: skip
    result = bench.run(args)
    run = result["runs"][0]
    for key in ("geometry_integrate_fps", "semantic_integrate_fps", "render_fps"):
        assert run[key] > 0 and run[f"torch_ops_{key}"] > 0
        assert run[f"compiled_vs_torch_ops_{key[:-4]}"] > 0
    for kind in ("geometry", "semantic"):
        for variant in ("reserved", "all_cores"):
            assert run[f"{kind}_integrate_{variant}_fps"] > 0
    assert run["render_all_cores_fps"] > 0
    assert run["depth_median_error_voxels"] < 0.25
    room = result["memory_10x10x3_room"]
    assert 0 < room["used_gib"] <= room["dense_gib"]
