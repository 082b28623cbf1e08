"""A hostile but realistic user against the README's promises (issue 32), on one tiny generated
scene shared by the module: a finished run of it, a map of it, and another room.

Every case is one command line. A refused one must exit 2 with a message naming the bad value
or file, print no traceback, and leave every file and folder as it was (nothing lost, changed or
added); one that is right to run must exit 0 and lose or change no file that was there.
"""

from __future__ import annotations

import errno
import hashlib
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from mapsam.cli import main
from mapsam.io import read_rgb, write_image, write_matrix

pytestmark = pytest.mark.slow
SIZE = "160x120"


@dataclass
class World:
    """What the cases start from: scene S, finished run RUN (``--every 6``), map MAP of S,
    another room O, and a folder per case for what its set-up adds."""

    root: Path
    scene: Path
    ckpt: Path
    run: Path
    map: Path
    other: Path

    def case_dir(self, name: str) -> Path:
        folder = self.root / "cases" / name
        folder.mkdir(parents=True)
        return folder

    def run_args(self, *extra: str, out: Path | None = None, scene: Path | None = None) -> list:
        return ["run", str(scene or self.scene), "--checkpoint", str(self.ckpt),
                "--out", str(out or self.run), "--every", "6", "--size", SIZE, "--device", "cpu",
                *extra]  # fmt: skip

    def map_args(self, *extra: str, out: Path | None = None) -> list:
        return ["map", str(self.scene), "--out", str(out or self.map), "--size", SIZE,
                "--voxel", "0.1", *extra]  # fmt: skip

    def render_args(self, name: str, scene: Path, *extra: str) -> list:
        return ["render", self.map, scene, "--out", self.root / "cases" / name / "p",
                "--size", SIZE, *extra]  # fmt: skip

    def experiment_args(self, name: str, *extra: str) -> list:
        return ["experiment", self.scene, "--checkpoint", self.ckpt, "--out",
                self.root / "cases" / name / "e", "--size", SIZE, *extra]  # fmt: skip

    def copy_scene(self, name: str) -> Path:
        """A copy of S to break (under its case's folder)."""
        return Path(shutil.copytree(self.scene, self.case_dir(name) / "scene"))


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> World:
    from mapsam.data.synthetic import generate_scene
    from mapsam.segmentation.checkpoint import save_checkpoint
    from mapsam.segmentation.model import build_model

    mp = pytest.MonkeyPatch()
    mp.setenv("MAPSAM_PROGRESS", "0")
    root = tmp_path_factory.mktemp("hostile")
    scene = generate_scene(root / "S", "target-A", frames=12, seed=1, color_size=(160, 120),
                           show_progress=False)  # fmt: skip
    other = generate_scene(root / "O", "target-B", frames=4, seed=2, color_size=(160, 120),
                           show_progress=False)  # fmt: skip
    ckpt = root / "tiny.pt"
    save_checkpoint(ckpt, build_model("mobilenet_v3_large", pretrained=False), "mobilenet_v3_large")
    w = World(root, scene, ckpt, root / "RUN", root / "maps" / "room.npz", other)
    assert main(w.run_args()) == 0
    assert main(w.map_args()) == 0
    yield w
    mp.undo()


def snapshot(root: Path) -> dict[str, str]:
    """Every file's sha256 and every folder, by path under ``root``."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = "folder" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def cli(argv: list) -> int:
    """The exit status of ``mapsam ARGV`` (argparse's refusals exit 2 through SystemExit)."""
    try:
        return main([str(a) for a in argv])
    except SystemExit as e:
        return int(e.code or 0)


# set-ups: each breaks something under its case's folder and returns the command line -------


def theirs(world: World, name: str, *files: str) -> Path:
    """A folder of the user's, holding ``files``."""
    folder = world.case_dir(name) / "theirs"
    folder.mkdir()
    for f in files:
        (folder / f).write_text('{"mine": true}\n')
    return folder


def their_stage_folder(world: World, name: str) -> Path:
    """A copy of the finished run with the user's own map_20cm/ in its scene folder."""
    run = Path(shutil.copytree(world.run, world.case_dir(name) / "run"))
    (run / "S" / "map_20cm").mkdir()
    (run / "S" / "map_20cm" / "map.npz").write_bytes(b"my map")
    return run


def broken_intrinsics(text: str | None) -> Callable[[World, str], Path]:
    def make(world: World, name: str) -> Path:
        scene = world.copy_scene(name)
        path = scene / "intrinsic" / "intrinsic_color.txt"
        if text is None:
            path.unlink()
        else:
            path.write_text(text)
        return scene

    return make


def broken_colour(how: str) -> Callable[[World, str], Path]:
    def make(world: World, name: str) -> Path:
        scene = world.copy_scene(name)
        path = scene / "color" / "5.jpg"
        data = path.read_bytes()
        if how == "empty":
            path.write_bytes(b"")
        elif how == "truncated":
            path.write_bytes(data[: len(data) * 9 // 10])
        else:  # another size
            write_image(path, read_rgb(path)[:60, :80])
        return scene

    return make


def mirrored_pose(world: World, name: str) -> Path:
    scene = world.copy_scene(name)
    pose = np.loadtxt(scene / "pose" / "3.txt")
    pose[:3, 0] *= -1
    write_matrix(scene / "pose" / "3.txt", pose)
    return scene


def incomplete(world: World, name: str) -> Path:
    """What a generate killed after 4 of 12 frames leaves."""
    scene = world.copy_scene(name)
    meta = json.loads((scene / "mapsam.json").read_text())
    (scene / "mapsam.json").write_text(json.dumps({**meta, "complete": False}))
    for sub, ext in (("color", "jpg"), ("depth", "png"), ("pose", "txt"), ("label-filt", "png")):
        for i in range(4, 12):
            (scene / sub / f"{i}.{ext}").unlink()
    return scene


def generated_with_notes(world: World, name: str) -> list:
    out = world.case_dir(name) / "data"
    args = ["generate", out, "--domain", "target-A", "--frames", "2", "--color-size", "32x24",
            "--depth-size", "32x24"]  # fmt: skip
    assert cli(args) == 0
    (out / "target-A_0000" / "notes.txt").write_text("mine")
    return [*args, "--overwrite"]


def generate_over_their_record(world: World, name: str) -> list:
    out = world.case_dir(name)
    (out / "generate.json").write_text('{"my": "notes"}')
    return ["generate", out, "--frames", "2", "--color-size", "32x24", "--depth-size", "32x24"]


GEN = ["--frames", "2", "--color-size", "32x24", "--depth-size", "32x24"]


def json_replaced(where: str, text: str = "[1]") -> Callable[[World, str], Path]:
    """A copy of the finished run (``run/...``) or of S (``scene/...``) with one JSON file
    replaced by ``text``; returns the copy."""

    def make(world: World, name: str) -> Path:
        kind, rel = where.split("/", 1)
        if kind == "run":
            root = Path(shutil.copytree(world.run, world.case_dir(name) / "run"))
        else:
            root = world.copy_scene(name)
        (root / rel).write_text(text)
        return root

    return make


def adapt_with_pipeline_config(text: str) -> Callable[[World, str], list]:
    def make(world: World, name: str) -> list:
        config = theirs(world, name) / "pipeline.json"
        config.write_text(text)
        out = config.parent.parent / "a"
        return ["adapt", world.scene, "--checkpoint", world.ckpt, "--size", SIZE, "--device",
                "cpu", "--pipeline-config", config, "--out", out]  # fmt: skip

    return make


def broken_pseudo(how: str) -> Callable[[World, str], list]:
    """refine of S on a copy of the run's pseudo-labels with frame 6 broken."""

    def make(world: World, name: str) -> list:
        pseudo = Path(shutil.copytree(world.run / "S" / "pseudo_5cm", world.case_dir(name) / "p"))
        labels = np.full((120, 160) if how == "label-200" else (120, 120), 1, np.uint8)
        labels[0, 0] = 200 if how == "label-200" else 1
        write_image(pseudo / "6.png", labels)
        return ["refine", world.scene, "--pseudo", pseudo, "--out", pseudo.parent / "r"]

    return make


def evaluate_args(world: World, out: Path) -> list:
    return ["evaluate", world.scene, "--checkpoint", world.ckpt, "--out", out, "--size", SIZE,
            "--device", "cpu"]  # fmt: skip


# (name, set-up -> command line, exit status, words the error must hold)
CASES: list[tuple[str, Callable[[World, str], list], int, str]] = [
    # 1, 7: bad settings on a finished run change nothing
    *[
        (f"run-{name}", lambda w, n, flag=flag, value=value: w.run_args(flag, value), 2, words)
        for name, flag, value, words in (
            ("voxel-negative", "--voxel", "-1", "voxel_size"),
            ("voxel-zero", "--voxel", "0", "voxel_size"),
            ("voxel-nan", "--voxel", "nan", "voxel_size"),
            ("voxel-inf", "--voxel", "inf", "voxel_size"),
            ("voxel-10m", "--voxel", "10", "too large"),
            ("every-0", "--every", "0", "every must be"),
            ("every-negative", "--every", "-3", "every must be"),
            ("integrate-every-0", "--integrate-every", "0", "integrate_every"),
            ("seed-negative", "--seed", "-1", "seed -1"),
            ("seed-huge", "--seed", str(2**40), "seed"),
            ("device-tpu", "--device", "tpu", "'tpu'"),
            ("sam-device-tpu", "--sam-device", "tpu", "sam_device 'tpu'"),
            ("batch-size-0", "--batch-size", "0", "batch_size"),
            ("sam-threads-0", "--sam-threads", "0", "sam_threads"),
            ("encoder-size-100", "--encoder-size", "100", "encoder size 100"),
            ("min-depth-above-max", "--min-depth", "6", "min_depth"),
            ("unknown-preset", "--preset", "erd+xyz", "'xyz'"),
            ("size-0x0", "--size", "0x0", "size"),
        )
    ],
    (
        "run-new-folder-bad-seed",
        lambda w, n: w.run_args("--seed", "-1", out=w.root / "cases" / n / "new"),
        2,
        "seed",
    ),
    (
        "run-new-folder-no-checkpoint",
        lambda w, n: [
            *w.run_args(out=w.root / "cases" / n / "new"),
            "--checkpoint",
            w.root / "none.pt",
        ],
        2,
        "none.pt",
    ),
    ("run-out-is-a-file", lambda w, n: w.run_args(out=w.run / "config.json"), 2, "is a file"),
    (
        "run-over-their-stage-folder",
        lambda w, n: w.run_args("--voxel", "0.2", out=their_stage_folder(w, n)),
        2,
        "map_20cm: holds files but no stage.json",
    ),
    (
        "experiment-voxel-negative",
        lambda w, n: w.experiment_args(n, "--voxels", "-1"),
        2,
        "voxel_size",
    ),
    (
        "experiment-strategy-unknown",
        lambda w, n: w.experiment_args(n, "--strategies", "foo"),
        2,
        "'foo'",
    ),
    # 2: no folder without the marker is taken over
    (
        "run-into-unmarked-config",
        lambda w, n: w.run_args(out=theirs(w, n, "config.json")),
        2,
        "--adopt",
    ),
    (
        "experiment-into-unmarked",
        lambda w, n: [
            "experiment",
            w.scene,
            "--checkpoint",
            w.ckpt,
            "--out",
            theirs(w, n, "experiment.json"),
            "--size",
            SIZE,
        ],
        2,
        "--adopt",
    ),
    (
        "adapt-into-unmarked",
        lambda w, n: [
            "adapt",
            w.scene,
            "--checkpoint",
            w.ckpt,
            "--out",
            theirs(w, n, "metrics.json"),
        ],
        2,
        "--adopt",
    ),
    (
        "adopt-without-a-record",
        lambda w, n: w.run_args("--adopt", out=theirs(w, n, "a.txt")),
        2,
        "holds no config.json",
    ),
    (
        "segment-into-unmarked",
        lambda w, n: [
            "segment",
            w.scene,
            "--checkpoint",
            w.ckpt,
            "--out",
            theirs(w, n, "0.png"),
            "--size",
            SIZE,
        ],
        2,
        "no .mapsam.json",
    ),
    (
        "render-into-the-run",
        lambda w, n: ["render", w.map, w.scene, "--out", w.run, "--size", SIZE],
        2,
        "not a render folder",
    ),
    # 3: map --out never replaces files it did not write
    (
        "map-beside-their-json",
        lambda w, n: w.map_args(out=theirs(w, n, "room.json") / "room.npz"),
        2,
        "room.json: not written by mapsam map",
    ),
    (
        "map-beside-their-ply",
        lambda w, n: w.map_args(out=theirs(w, n, "room.ply") / "room.npz"),
        2,
        "room.ply: not written by mapsam map",
    ),
    (
        "map-out-not-npz",
        lambda w, n: w.map_args(out=theirs(w, n) / "x.json"),
        2,
        "must end in .npz",
    ),
    # 4: refine's folder is owned
    (
        "refine-into-unmarked",
        lambda w, n: [
            "refine",
            w.scene,
            "--pseudo",
            w.run / "S" / "pseudo_5cm",
            "--out",
            theirs(w, n, "0.png"),
        ],
        2,
        "no .mapsam.json",
    ),
    # 6: a map knows its scene
    ("render-into-another-scene", lambda w, n: w.render_args(n, w.other), 2, "--other-scene"),
    (
        "render-into-another-scene-said-so",
        lambda w, n: w.render_args(n, w.other, "--other-scene"),
        0,
        "",
    ),
    ("render-into-its-scene", lambda w, n: w.render_args(n, w.scene), 0, ""),
    # 7: bad values of the stage commands
    ("map-device-tpu", lambda w, n: w.map_args("--device", "tpu"), 2, "'tpu'"),
    ("map-voxel-10m", lambda w, n: w.map_args("--voxel", "10"), 2, "too large"),
    ("map-every-0", lambda w, n: w.map_args("--every", "0"), 2, ""),
    ("map-threads-0", lambda w, n: w.map_args("--map-threads", "0"), 2, "threads"),
    (
        "generate-seed-negative",
        lambda w, n: ["generate", w.root / "cases" / n, "--seed", "-1", *GEN],
        2,
        "seed -1",
    ),
    (
        "generate-frames-0",
        lambda w, n: [
            "generate",
            w.root / "cases" / n,
            "--frames",
            "0",
            "--color-size",
            "32x24",
            "--depth-size",
            "32x24",
        ],
        2,
        "frames",
    ),
    (
        "generate-workers-0",
        lambda w, n: ["generate", w.root / "cases" / n, "--workers", "0", *GEN],
        2,
        "workers",
    ),
    ("info-every-0", lambda w, n: ["info", w.scene, "--every", "0"], 2, ""),
    # 8: generate never deletes what it did not write; a killed one is refused
    ("generate-over-their-record", generate_over_their_record, 2, "generate.json: not a record"),
    ("generate-overwrite-with-their-file", generated_with_notes, 2, "notes.txt"),
    ("info-incomplete-scene", lambda w, n: ["info", incomplete(w, n)], 2, "incomplete scene"),
    (
        "run-incomplete-scene",
        lambda w, n: w.run_args(scene=incomplete(w, n)),
        2,
        "incomplete scene",
    ),
    # 10: info refuses what run refuses; a mirrored pose names its determinant
    *[
        (
            f"{cmd}-{what}",
            lambda w, n, cmd=cmd, make=make: (
                ["info", make(w, n)] if cmd == "info" else w.run_args(scene=make(w, n))
            ),
            2,
            words,
        )
        for cmd in ("info", "run")
        for what, make, words in (
            ("fx-zero", broken_intrinsics("0 0 80 0\n0 0 60 0\n0 0 1 0\n0 0 0 1\n"), "focal"),
            ("intrinsics-nan", broken_intrinsics("nan " * 16), "focal"),
            ("intrinsics-missing", broken_intrinsics(None), "intrinsic_color.txt"),
            ("jpeg-empty", broken_colour("empty"), "5.jpg: not a readable image"),
            ("jpeg-truncated", broken_colour("truncated"), "5.jpg: truncated JPEG"),
            ("colour-other-size", broken_colour("size"), "5.jpg: colour image is 80x60"),
            ("pose-mirrored", mirrored_pose, "determinant -1"),
        )
    ],
    # issue 44, 8-9: a file outside a folder mapsam owns is replaced only when mapsam wrote it
    (
        "evaluate-out-over-the-checkpoint",
        lambda w, n: evaluate_args(w, w.ckpt),
        2,
        "tiny.pt: exists and was not written by mapsam",
    ),
    (
        "evaluate-out-over-the-scene-metadata",
        lambda w, n: evaluate_args(w, w.scene / "mapsam.json"),
        2,
        "mapsam.json: exists and was not written by mapsam",
    ),
    (
        "train-source-over-their-record",
        lambda w, n: [
            "train-source",
            w.scene,
            "--out",
            theirs(w, n, "model.json") / "model.pt",
            "--epochs",
            "1",
            "--size",
            SIZE,
            "--device",
            "cpu",
        ],
        2,
        "model.json: exists and was not written by mapsam",
    ),
    (
        "run-adopt-their-config",
        lambda w, n: w.run_args("--adopt", out=theirs(w, n, "config.json", "metrics.json")),
        2,
        "config.json: not a record mapsam wrote (no scenes, frames, network, map)",
    ),
    (
        "adapt-adopt-their-record",
        lambda w, n: [
            "adapt",
            w.scene,
            "--checkpoint",
            w.ckpt,
            "--adopt",
            "--out",
            theirs(w, n, "adapt.json"),
        ],
        2,
        "adapt.json: not a record mapsam wrote",
    ),
    # issue 44, 7, 11: a pipeline config is checked whole before any scene is labelled
    *[
        (f"adapt-pipeline-config-{label}", adapt_with_pipeline_config(text), 2, words)
        for label, text, words in (
            ("unknown-key", '{"map": {"voxel": 0.05}, "colour": 1}', "map.voxel, colour: not "),
            ("voxel-negative", '{"map": {"voxel_size": -3}}', "voxel_size"),
        )
    ],
    (
        "adapt-pipeline-config-beside-labels-from",
        lambda w, n: [
            "adapt",
            w.scene,
            "--checkpoint",
            w.ckpt,
            "--labels-from",
            w.run,
            "--pipeline-config",
            w.run / "config.json",
            "--out",
            w.root / "cases" / n / "a",
        ],
        2,
        "with --labels-from and one round none is",
    ),
    # issue 44, 4: a label folder of one scene is not fused or refined along another's poses
    (
        "map-labels-of-another-scene",
        lambda w, n: [
            "map",
            w.other,
            "--labels",
            w.run / "S" / "deeplab",
            "--out",
            w.case_dir(n) / "m.npz",
            "--size",
            SIZE,
            "--voxel",
            "0.1",
        ],
        2,
        "--labels",
    ),
    (
        "refine-pseudo-of-another-scene",
        lambda w, n: [
            "refine",
            w.other,
            "--pseudo",
            w.run / "S" / "pseudo_5cm",
            "--out",
            w.case_dir(n) / "r",
        ],
        2,
        "--other-scene",
    ),
    # issue 44, 11: every input is checked before the first byte is written
    ("refine-pseudo-label-200", broken_pseudo("label-200"), 2, "6.png: label ids must lie in"),
    ("refine-pseudo-square", broken_pseudo("square"), 2, "differ in aspect ratio"),
    ("run-sam-size-square", lambda w, n: w.run_args("--sam-size", "10x10"), 2, "--sam-size"),
    (
        "run-labels-from-another-scene",
        lambda w, n: w.run_args("--labels-from", w.run / "S" / "deeplab", scene=w.other),
        2,
        "deeplab: labels of another scene (S, id trajectory:",
    ),
    # issue 44, 12: a JSON file that holds no object is named, not a traceback
    (
        "info-metadata-a-list",
        lambda w, n: ["info", json_replaced("scene/mapsam.json")(w, n)],
        2,
        "mapsam.json: scene metadata must be a JSON object, found list",
    ),
    *[
        (
            f"run-{label}-a-list",
            lambda w, n, rel=rel: w.run_args(out=json_replaced(f"run/{rel}")(w, n)),
            2,
            f"{Path(rel).name}: ",
        )
        for label, rel in (
            ("stage-record", "S/deeplab/stage.json"),
            ("marker", ".mapsam.json"),
            ("config", "config.json"),
        )
    ],
]


@pytest.mark.parametrize(("name", "setup", "status", "words"), CASES, ids=[c[0] for c in CASES])
def test_a_hostile_command(world, capsys, name, setup, status, words):
    argv = setup(world, name)
    capsys.readouterr()
    before = snapshot(world.root)
    assert cli(argv) == status
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert words in err, err
    after = snapshot(world.root)
    if status != 0:
        assert after == before, "a refused command changes nothing"
    else:
        assert {k: after.get(k) for k in before} == before, "nothing lost or changed"


# a full disk, in map, run and segment ------------------------------------------------------


def full_disk_after(monkeypatch, calls: int) -> None:
    """Every file written through ``Path.write_bytes`` after the first ``calls`` fails as a full
    disk does (the map's np.savez at once)."""
    import mapsam.mapping.storage as storage

    left = [calls]
    real = Path.write_bytes

    def write_bytes(self, data):
        if left[0] <= 0:
            raise OSError(errno.ENOSPC, "No space left on device", str(self))
        left[0] -= 1
        return real(self, data)

    def savez(f, **arrays):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Path, "write_bytes", write_bytes)
    monkeypatch.setattr(storage.np, "savez", savez)


@pytest.mark.parametrize("command", ["map", "run", "segment"])
def test_a_full_disk_names_the_file_and_loses_nothing(world, monkeypatch, capsys, command):
    case = world.case_dir(f"full-disk-{command}")
    if command == "map":
        argv = world.map_args(out=world.map)
    elif command == "run":
        run = Path(shutil.copytree(world.run, case / "run"))
        (run / "S" / "deeplab" / "6.png").unlink()  # the rerun segments frame 6 again
        argv = world.run_args(out=run)
    else:
        out = case / "labels"
        argv = ["segment", world.scene, "--checkpoint", world.ckpt, "--out", out, "--size", SIZE]
    before = snapshot(world.root)
    full_disk_after(monkeypatch, 0)
    capsys.readouterr()
    assert cli(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "No space left on device" in err
    assert "nothing was lost" in err
    written = {"map": "room.npz", "run": "6.png", "segment": "0.png"}[command]
    assert f"{written}: could not be written" in err, err
    after = snapshot(world.root)
    assert {k: after.get(k) for k in before} == before, "every file there before is whole"
    assert not [k for k in after if ".mapsam-tmp-" in k], "no temporary file left"
