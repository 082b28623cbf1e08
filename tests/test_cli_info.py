import json

from conftest import write_tiny_scene
from mapsam.cli import main


def test_info_json_and_text(tmp_path, capsys):
    write_tiny_scene(tmp_path / "s", n=5, bad_pose=(1,), empty_gt=(4,))
    assert main(["info", str(tmp_path / "s"), "--json", "--size", "32x24"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames_total"] == 5 and info["skipped_poses"] == 1 and info["valid_frames"] == 3
    assert info["evaluation_frames"] == 2 and info["validation_frames"] == 1
    assert info["color_size"] == "64x48" and info["working_size"] == "32x24"
    assert sum(info["gt_class_pixels"].values()) > 0 and "unknown" not in info["gt_class_pixels"]
    assert main(["info", str(tmp_path / "s")]) == 0
    out = capsys.readouterr().out
    assert "skipped_poses" in out and "GT classes" in out


def test_info_bad_scene_is_a_clear_error(tmp_path, capsys):
    assert main(["info", str(tmp_path / "missing")]) == 2
    assert "missing: scene folder not found" in capsys.readouterr().err
