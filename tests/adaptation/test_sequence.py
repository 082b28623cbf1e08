"""A short sequence of scenes: scores, resume, pseudo labels, bad input and the CLI."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from adapt_fixtures import SIZE, config, write_inputs

from conftest import write_coloured_scene
from mapsam.adaptation.layout import RECORD_FILE, checkpoint_path
from mapsam.adaptation.scores import score, score_teacher
from mapsam.adaptation.sequence import adapt_sequence
from mapsam.cli import main
from mapsam.data import Scene
from mapsam.data.fingerprint import scene_id
from mapsam.data.label_folder import write_labels
from mapsam.data.scannet import LABEL_DIR
from mapsam.errors import InputError
from mapsam.io import write_json
from mapsam.pipeline.layout import SceneRun
from mapsam.segmentation.checkpoint import load_checkpoint, save_checkpoint
from mapsam.segmentation.dataset import scene_frames
from mapsam.segmentation.model import build_model


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    return write_inputs(tmp_path_factory.mktemp("adapt"))


def test_sequence_scores_before_after_and_forgetting(inputs, tmp_path):
    scenes, source, labels_run, ckpt = inputs
    rec = adapt_sequence(scenes, ckpt, tmp_path / "run", config(labels_run), [source], [source])
    assert [s["scene"] for s in rec["steps"]] == ["target_0", "target_1"]
    first, second = rec["steps"]
    # Frames before the validation part train (10 valid frames: 8 train, 2 validate).
    assert first["train_frames"] == 8 and first["val_frames"] == 2
    assert first["replay_frames"] == 5, "no earlier scene yet: half the source's 10 frames"
    assert second["replay_frames"] == 4 + 5
    assert first["before"] == rec["baseline"]["scenes"]["target_0"]
    assert first["after"] != first["before"], "training changed the model"
    assert 0 < first["label_miou"] <= 100
    # The refined labels are GT with a tenth of the pixels dropped: right wherever they speak.
    taught = first["rounds"][0]
    assert taught["label_miou_covered"] == pytest.approx(100)
    assert 85 < taught["label_coverage"] < 95
    assert taught["teacher_margin_covered"] == pytest.approx(100 - taught["network_miou_covered"])
    assert first["teacher_margin_covered"] == taught["teacher_margin_covered"]
    assert set(rec["final"]["scenes"]) == {"target_0", "target_1"}
    assert rec["final"]["source_val"] is not None
    s = rec["summary"]
    assert s["mean_gain"] == pytest.approx(
        np.mean([st["after"] - st["before"] for st in rec["steps"]])
    )
    assert s["forgetting"] == pytest.approx(first["after"] - rec["final"]["scenes"]["target_0"])
    saved = json.loads((tmp_path / "run" / RECORD_FILE).read_text())
    assert saved["final"] == rec["final"]
    for k, d in enumerate(scenes):
        assert checkpoint_path(tmp_path / "run", k, Path(d).name).is_file()


def test_teacher_scored_on_the_pixels_its_labels_cover(inputs):
    scenes, _, labels_run, ckpt = inputs
    model = load_checkpoint(ckpt).model
    scene = Scene(scenes[0], size=SIZE)
    gt = scene_frames(scene)  # GT as the labels: they cover every pixel and are right
    full = score_teacher(model, gt, torch.device("cpu"))
    assert full["label_miou"] == full["label_miou_covered"] == pytest.approx(100)
    assert full["label_coverage"] == pytest.approx(100)
    assert full["network_miou_covered"] == pytest.approx(score(model, gt, torch.device("cpu")))
    pseudo = scene_frames(scene, label_dir=SceneRun(labels_run, scene.name).root / "pseudo")
    holes = score_teacher(model, pseudo, torch.device("cpu"))
    assert holes["label_miou"] < holes["label_miou_covered"] == pytest.approx(100)
    assert 60 < holes["label_coverage"] < 80, "the pseudo-labels drop 30 % of the pixels"
    unlabelled = write_coloured_scene(scenes[0].parent / "no_gt", frames=2, seed=3)
    shutil.rmtree(unlabelled / LABEL_DIR)
    blind = [dataclasses.replace(f, scene=Scene(unlabelled, size=SIZE)) for f in pseudo[:2]]
    assert all(v is None for v in score_teacher(model, blind, torch.device("cpu")).values())


def test_killed_sequence_resumes_to_thesame_weights(inputs, tmp_path):
    scenes, source, labels_run, ckpt = inputs
    cfg = config(labels_run)
    straight = adapt_sequence(scenes, ckpt, tmp_path / "a", cfg, [source], [source])

    calls = {"n": 0}

    def stop_after_first(step):
        calls["n"] += 1
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        adapt_sequence(scenes, ckpt, tmp_path / "b", cfg, [source], [source], stop_after_first)
    assert not checkpoint_path(tmp_path / "b", 1, "target_1").exists()
    resumed = adapt_sequence(scenes, ckpt, tmp_path / "b", cfg, [source], [source])
    assert resumed["final"] == straight["final"]
    a = load_checkpoint(checkpoint_path(tmp_path / "a", 1, "target_1")).model.state_dict()
    b = load_checkpoint(checkpoint_path(tmp_path / "b", 1, "target_1")).model.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    # Finished: a third call trains nothing and reports the same.
    again = adapt_sequence(scenes, ckpt, tmp_path / "b", cfg, [source], [source])
    assert again["final"] == straight["final"]
    assert all(
        st["train_seconds"] == s2["train_seconds"]
        for st, s2 in zip(again["steps"], resumed["steps"], strict=True)
    )


def test_replay_off_and_pseudo_labels_are_other_runs(inputs, tmp_path):
    scenes, source, labels_run, ckpt = inputs
    cfg = config(labels_run, mix=0.0)
    cfg.labels = "pseudo"
    rec = adapt_sequence(scenes[:1], ckpt, tmp_path / "run", cfg, [source], [source])
    assert rec["steps"][0]["labels"].endswith("pseudo")
    assert rec["config"]["replay"]["mix"] == 0.0
    assert rec["steps"][0]["replay_frames"] == 0


def test_source_scenes_default_to_the_checkpoints_record(inputs, tmp_path, capsys):
    scenes, source, labels_run, _ = inputs
    ckpt = tmp_path / "recorded.pt"
    record = {"scenes": [str(source)], "val_scenes": [str(source), str(tmp_path / "gone")]}
    model = build_model("mobilenet_v3_large", pretrained=False)
    save_checkpoint(ckpt, model, "mobilenet_v3_large", record)
    cfg = config(labels_run)
    cfg.train.epochs = 1
    rec = adapt_sequence(scenes[:1], ckpt, tmp_path / "run", cfg, None, None)
    assert rec["source_train"] == rec["source_val"] == [str(source.resolve())]
    assert rec["steps"][0]["replay_frames"] == 5
    assert "1 of the checkpoint's val_scenes are not on this machine" in capsys.readouterr().err


def test_bad_input_is_a_clear_error(inputs, tmp_path):
    scenes, _, labels_run, ckpt = inputs
    few = write_coloured_scene(tmp_path / "target_few", frames=3)
    run = SceneRun(labels_run, "target_few")
    for i in range(3):
        write_labels(run.root / "refined", i, Scene(few, size=SIZE).read_gt(i))
    write_json(
        run.metrics,
        {"scene_id": scene_id(Scene(few)), "dirs": {"refined": "target_few/refined"}},
    )
    with pytest.raises(InputError, match="target_few: 2 labelled training frames"):
        cfg = config(labels_run)
        cfg.train.batch_size = 4
        adapt_sequence([few], ckpt, tmp_path / "run", cfg)
    with pytest.raises(InputError, match="target_0's pipeline metrics not found"):
        adapt_sequence(scenes[:1], ckpt, tmp_path / "run2", config(tmp_path / "nowhere"))
    with pytest.raises(InputError, match="use --batch-size >= 6 or a smaller --mix"):
        adapt_sequence(scenes[:1], ckpt, tmp_path / "run5", config(labels_run, mix=2.0))
    with pytest.raises(InputError, match="need replay >= 0"):
        adapt_sequence(scenes[:1], ckpt, tmp_path / "run4", config(labels_run, mix=-1.0))
    with pytest.raises(InputError, match="checkpoint file not found"):
        adapt_sequence(scenes[:1], tmp_path / "none.pt", tmp_path / "run3", config(labels_run))


def test_cli_adapt_and_report(inputs, tmp_path, capsys):
    scenes, source, labels_run, ckpt = inputs
    args = [
        "adapt", *map(str, scenes), "--checkpoint", str(ckpt), "--out", str(tmp_path / "run"),
        "--labels-from", str(labels_run), "--size", "64x48", "--epochs", "1", "--batch-size", "4",
        "--device", "cpu", "--replay", "4", "--rounds", "1",
        "--source-scenes", str(source), "--source-val", str(source),
    ]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "recipe bn-domain: --mode independent --bn domain --train-params bn --merge 1" in out
    assert "target_0: 8 frames + 0 replay, val mIoU" in out and "mean val mIoU" in out
    assert (tmp_path / "run" / "adapt.png").read_bytes()[:4] == b"\x89PNG"
    record = json.loads((tmp_path / "run" / RECORD_FILE).read_text())
    assert record["recipe"] == "bn-domain" and record["config"]["train_params"] == "bn"
    assert record["config"]["augment"]["crop"] == 0.5 and record["config"]["replay"]["mix"] == 0
    # The pipeline run's report gains the adaptation section: table, figure, frames side by side.
    pipeline = tmp_path / "pipeline_run"
    pipeline.mkdir()
    write_json(pipeline / "metrics.json", {"scenes": {}})
    write_json(pipeline / "config.json", {"scenes": []})
    assert main(["report", str(pipeline), "--adapt", str(tmp_path / "run")]) == 0
    page = (pipeline / "report.html").read_text()
    assert "<h2>Adaptation</h2>" in page and "Recipe bn-domain" in page
    md = (pipeline / "report.md").read_text()
    assert "## Adaptation" in md and "| target_0 |" in md and "| target_1 |" in md
    assert (pipeline / "adaptation_examples.png").read_bytes()[:4] == b"\x89PNG"
    # The adaptation of other rooms is refused under a run's table, before any file is written.
    elsewhere = tmp_path / "elsewhere_run"
    elsewhere.mkdir()
    room = {"scene": "room", "scene_id": "trajectory:another", "evaluation": {}, "dirs": {}}
    write_json(elsewhere / "metrics.json", {"scenes": {"room": room}})
    write_json(elsewhere / "config.json", {"scenes": [str(tmp_path / "room")]})
    assert main(["report", str(elsewhere), "--adapt", str(tmp_path / "run")]) == 2
    assert "none of which is a scene of" in capsys.readouterr().err
    assert sorted(p.name for p in elsewhere.iterdir()) == ["config.json", "metrics.json"]
    assert (
        main(
            [
                "adapt-report",
                str(tmp_path / "run"),
                str(tmp_path / "run"),
                "--names",
                "a",
                "b",
                "--out",
                str(tmp_path / "rep"),
            ]
        )
        == 0
    )
    table = (tmp_path / "rep" / "adaptation.md").read_text()
    assert "| a |" in table and "| b |" in table
    other = tmp_path / "other_val"  # the same run as if scored on other source rooms
    other.mkdir()
    (other / RECORD_FILE).write_text(json.dumps({**record, "source_val": ["/elsewhere/room"]}))
    report = ["adapt-report", str(tmp_path / "run"), str(other), "--out", str(tmp_path / "r2")]
    assert main(report) == 2
    err = capsys.readouterr().err
    assert "share no 'no adaptation'" in err and "other_val: " in err and "/elsewhere/room" in err
    assert not (tmp_path / "r2").exists(), "nothing written for runs that do not compare"


@pytest.mark.slow
def test_without_labels_from_each_scene_is_labelled_by_the_pipeline(inputs, tmp_path):
    """The continual default: the pipeline labels each scene with the model adapted so far."""
    from mapsam.config import to_dict
    from mapsam.data.synthetic import generate_scene
    from mapsam.pipeline.config import RunConfig

    _, _, _, ckpt = inputs
    size = (80, 60)
    scenes = [
        generate_scene(tmp_path / f"target-A_{k}", "target-A", frames=10, seed=20 + k,
                       color_size=size, show_progress=False)
        for k in range(2)
    ]  # fmt: skip
    run_cfg = RunConfig()
    run_cfg.frames.every = 2
    run_cfg.map.voxel_size = 0.1
    write_json(tmp_path / "pipeline.json", to_dict(run_cfg))
    cfg = config(None)
    cfg.scene.size, cfg.pipeline_config = size, tmp_path / "pipeline.json"
    rec = adapt_sequence(scenes, ckpt, tmp_path / "run", cfg)
    first, second = rec["steps"]
    assert Path(first["labels"]).parent == tmp_path / "run" / "labels" / "target-A_0"
    assert Path(first["labels"]).name.startswith("refined_")
    assert first["train_frames"] >= 2 and second["train_frames"] >= 2
    # The second scene was segmented by the model adapted on the first, not the source model.
    stage = json.loads((tmp_path / "run/labels/target-A_1/deeplab/stage.json").read_text())
    seg0 = json.loads((tmp_path / "run/labels/target-A_0/deeplab/stage.json").read_text())
    assert stage["params"]["checkpoint"] != seg0["params"]["checkpoint"]
