import json
from pathlib import Path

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


def test_help_and_version_start_without_torch():
    import subprocess
    import sys

    probe = (
        "import sys\nfrom mapsam.cli import main\n"
        "for argv in (['--version'], ['--help'], ['import', 'tum', '--help']):\n"
        "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
        "print('torch loaded' if 'torch' in sys.modules else 'no torch')\n"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip().endswith("no torch") and "mapsam 0.1.0" in out.stdout


def test_every_command_module_is_a_command_and_registers():
    """A module of mapsam/cli that defines ``register`` is a command (else it is unreachable),
    and the parser offers every command."""
    import mapsam.cli
    from mapsam.cli import COMMANDS, build_parser

    folder = Path(mapsam.cli.__file__).parent
    modules = {
        f"mapsam.cli.{p.stem}" for p in folder.glob("*.py") if "\ndef register(" in p.read_text()
    }
    assert modules == set(COMMANDS.values())
    parser = build_parser("*")
    sub = next(a for a in parser._actions if a.dest == "command")
    assert list(sub.choices) == list(COMMANDS)


def test_info_without_gt_prints_no_empty_class_table(tmp_path, capsys):
    from conftest import write_room_scene

    write_room_scene(tmp_path / "s")
    assert main(["info", str(tmp_path / "s")]) == 0
    out = capsys.readouterr().out
    assert "GT classes" not in out and "none (no frame has GT labels)" in out
