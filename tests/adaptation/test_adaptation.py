"""Continual adaptation: the replay pool, a short sequence that resumes, and bad input."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import write_coloured_scene
from mapsam.adaptation.config import AdaptConfig, ReplayConfig, recipe
from mapsam.adaptation.layout import RECORD_FILE, checkpoint_path
from mapsam.adaptation.replay import mixed_plan, replay_pool, spread
from mapsam.adaptation.scores import score, score_teacher
from mapsam.adaptation.sequence import adapt_sequence
from mapsam.cli import main
from mapsam.data import Scene
from mapsam.data.fingerprint import scene_id
from mapsam.data.label_folder import write_labels
from mapsam.data.scannet import LABEL_DIR
from mapsam.data.scene_config import SceneConfig
from mapsam.errors import InputError
from mapsam.io import write_json
from mapsam.pipeline.layout import SceneRun
from mapsam.segmentation.checkpoint import load_checkpoint, save_checkpoint
from mapsam.segmentation.config import TrainConfig
from mapsam.segmentation.dataset import scene_frames
from mapsam.segmentation.model import build_model

SIZE = (64, 48)


# -- replay -----------------------------------------------------------------------------------


def test_spread_takes_evenly_spaced_items():
    assert spread(list(range(10)), 3) == [0, 4, 9]
    assert spread([1, 2], 5) == [1, 2]
    assert spread([1, 2], 0) == []


def test_replay_pool_splits_the_buffer_over_earlier_scenes():
    earlier = [
        [("a", i) for i in range(50)],
        [("b", i) for i in range(50)],
        [("c", i) for i in range(5)],
    ]
    source = [("s", i) for i in range(40)]
    pool = replay_pool(earlier, source, ReplayConfig(replay=20, source_fraction=0.1, mix=1.0))
    names = [p[0] for p in pool]
    assert names.count("a") == 7 and names.count("b") == 7 and names.count("c") == 5
    assert names.count("s") == 4
    assert replay_pool([], source, ReplayConfig(source_fraction=0, mix=1.0)) == []
    assert replay_pool(earlier, source, ReplayConfig(mix=0)) == [], "replay off: no pool"


def test_mixed_plan_is_one_to_one_seeded_and_new_each_epoch():
    plan = mixed_plan(6, 20, 1.0, seed=3, position=1)
    order = plan(0)
    assert len(order) == 12
    assert sorted(i for i in order if i < 6) == list(range(6))
    assert all(order[k] < 6 <= order[k + 1] for k in range(0, 12, 2)), "current, replay, ..."
    assert len({i for i in order if i >= 6}) == 6, "no replay frame twice while the pool lasts"
    assert plan(0) == mixed_plan(6, 20, 1.0, seed=3, position=1)(0)
    assert plan(1) != order
    assert sorted(mixed_plan(6, 0, 1.0, 0, 0)(0)) == list(range(6)), "an empty pool: scene only"
    assert len(mixed_plan(4, 2, 1.0, 0, 0)(0)) == 8, "a small pool is drawn again"


# -- a short sequence -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Two target scenes with label folders as a finished `mapsam run` leaves them, a source
    scene and a small model."""
    root = tmp_path_factory.mktemp("adapt")
    scenes = [write_coloured_scene(root / f"target_{k}", frames=10, seed=10 + k) for k in range(2)]
    source = write_coloured_scene(root / "source", frames=10, seed=1)
    labels_run = root / "labels_run"
    rng = np.random.default_rng(0)
    for d in scenes:
        scene = Scene(d, size=SIZE)
        out = SceneRun(labels_run, scene.name)
        for name in ("pseudo", "refined"):
            folder = out.root / name
            for i in scene.frame_ids:
                noisy = scene.read_gt(i).copy()
                noisy[rng.random(noisy.shape) < (0.3 if name == "pseudo" else 0.1)] = 0
                write_labels(folder, i, noisy)
        dirs = {"pseudo": f"{scene.name}/pseudo", "refined": f"{scene.name}/refined"}
        write_json(out.metrics, {"scene_id": scene_id(scene), "dirs": dirs})
    torch.manual_seed(0)
    ckpt = root / "source.pt"
    save_checkpoint(ckpt, build_model("mobilenet_v3_large", pretrained=False), "mobilenet_v3_large")
    return scenes, source, labels_run, ckpt


def config(
    labels_run: Path | None, name: str = "sequential-replay", mix: float | None = None, **changes
) -> AdaptConfig:
    """The recipe ``name`` on the tiny scenes (a small pool; ``mix`` the recipe's unless given)."""
    start = recipe(name)
    mix = start.replay.mix if mix is None else mix
    replay = ReplayConfig(replay=4, source_fraction=0.5, mix=mix)
    return dataclasses.replace(
        start,
        labels="refined",
        labels_from=labels_run,
        scene=SceneConfig(size=SIZE),
        train=TrainConfig(epochs=2, batch_size=4, lr=1e-3, device="cpu"),
        replay=replay,
        rounds=1,
        **changes,
    )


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


def test_killed_sequence_resumes_to_the_same_weights(inputs, tmp_path):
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


# -- independent mode and batch norm per domain -------------------------------------------------


def _same_weights(a: dict, b: dict) -> bool:
    return all(torch.equal(a[k], b[k]) for k in a)


def test_independent_mode_starts_every_scene_from_the_source_weights(inputs, tmp_path):
    from mapsam.adaptation.layout import MODELS_DIR

    scenes, source, labels_run, ckpt = inputs
    cfg = config(labels_run, "thesis")
    both = adapt_sequence(scenes, ckpt, tmp_path / "both", cfg, [source], [source])
    alone = adapt_sequence(scenes[1:], ckpt, tmp_path / "alone", cfg, [source], [source])
    # The second scene's model is what training on it alone from the source gives.
    second = load_checkpoint(tmp_path / "both" / MODELS_DIR / "target_1.pt")
    only = load_checkpoint(tmp_path / "alone" / MODELS_DIR / "target_1.pt")
    assert _same_weights(second.model.state_dict(), only.model.state_dict())
    first = load_checkpoint(tmp_path / "both" / MODELS_DIR / "target_0.pt")
    assert not _same_weights(first.model.state_dict(), second.model.state_dict())
    assert all(s["replay_frames"] == 0 for s in both["steps"]), "no replay: the thesis code"
    assert both["steps"][1]["before"] == both["baseline"]["scenes"]["target_1"]
    assert both["steps"][1]["after"] == alone["steps"][0]["after"]
    assert "final" not in both and "source_val_change" in both["summary"]
    # The same training under --bn adapt: its source score is what the domain run records for it.
    cfg.bn = "adapt"
    plain = adapt_sequence(scenes[1:], ckpt, tmp_path / "adapt", cfg, [source], [source])
    assert plain["steps"][0]["after"] == alone["steps"][0]["after"]
    assert plain["steps"][0]["source_val_after"] == pytest.approx(
        alone["steps"][0]["source_val_after_adapted_bn"]
    )
    assert "source_val_change_adapted_bn" in both["summary"]
    assert both["summary"]["mean_teacher_margin"] == pytest.approx(
        np.mean([s["label_miou"] - s["before"] for s in both["steps"]])
    )


def test_domain_batch_norm_is_saved_reloaded_and_picked_by_scene(inputs, tmp_path, capsys):
    from mapsam.adaptation.layout import MODEL_FILE
    from mapsam.segmentation.bn_domains import bn_state
    from mapsam.segmentation.inference import Labeler

    scenes, source, labels_run, ckpt = inputs
    cfg = config(labels_run)
    rec = adapt_sequence(scenes, ckpt, tmp_path / "run", cfg, [source], [source])
    adapted = load_checkpoint(tmp_path / "run" / MODEL_FILE)
    assert set(adapted.bn_domains) == {"target_0", "target_1"}
    # The model's own statistics are still the source's; the adapted ones differ from them.
    own, original = bn_state(adapted.model), bn_state(load_checkpoint(ckpt).model)
    assert all(torch.equal(own[k], original[k]) for k in own)
    stats = adapted.bn_domains["target_0"]
    assert any(not torch.equal(stats[k], own[k]) for k in own if k.endswith("running_mean"))
    # Scoring a target scene picks its statistics; "source" forces the model's own.
    scene = Scene(scenes[0], size=SIZE)
    rgb = np.stack([scene.read_rgb(i) for i in scene.frame_ids[:4]])
    auto = Labeler(adapted.model, "cpu", bn_domains=adapted.bn_domains)
    plain = Labeler(adapted.model, "cpu", bn_domains=adapted.bn_domains, domain="source")
    by_name = Labeler(adapted.model, "cpu", bn_domains=adapted.bn_domains, domain="target_0")
    assert auto.domain_for(scene) == "target_0" and plain.domain_for(scene) == "source"
    assert torch.equal(auto.predict(rgb, scene).probs, by_name.predict(rgb).probs)
    assert not torch.equal(auto.predict(rgb, scene).probs, plain.predict(rgb, scene).probs)
    assert torch.equal(plain.predict(rgb).probs, auto.predict(rgb).probs), "no scene: source"
    assert rec["final"]["source_val"] is not None
    # An unknown domain is refused before any work, naming the known ones.
    with pytest.raises(InputError, match="no batch-norm statistics for domain 'kitchen'"):
        Labeler(adapted.model, "cpu", bn_domains=adapted.bn_domains, domain="kitchen")
    args = ["segment", str(scenes[0]), "--checkpoint", str(tmp_path / "run" / MODEL_FILE),
            "--size", "64x48", "--out", str(tmp_path / "labels")]  # fmt: skip
    assert main([*args, "--bn-domain", "kitchen"]) == 2
    assert "known: source, target_0, target_1" in capsys.readouterr().err
    assert main([*args, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["bn_domain"] == "target_0"


def test_frozen_batch_norm_keeps_the_source_statistics(inputs, tmp_path):
    from mapsam.adaptation.layout import MODEL_FILE
    from mapsam.segmentation.bn_domains import bn_state

    scenes, source, labels_run, ckpt = inputs
    cfg = config(labels_run)
    cfg.bn = "frozen"
    adapt_sequence(scenes[:1], ckpt, tmp_path / "run", cfg, [source], [source])
    adapted = load_checkpoint(tmp_path / "run" / MODEL_FILE)
    assert adapted.bn_domains == {}
    own, original = bn_state(adapted.model), bn_state(load_checkpoint(ckpt).model)
    assert all(torch.equal(own[k], original[k]) for k in own)


def test_bn_only_training_keeps_every_source_weight_and_adapts_per_domain(inputs, tmp_path):
    from mapsam.adaptation.layout import MODEL_FILE
    from mapsam.segmentation.inference import Labeler

    scenes, source, labels_run, ckpt = inputs
    cfg = config(labels_run, mix=0.0)
    cfg.train_params, cfg.bn_lr = "bn", 1e-2
    rec = adapt_sequence(scenes, ckpt, tmp_path / "run", cfg, [source], [source])
    adapted = load_checkpoint(tmp_path / "run" / MODEL_FILE)
    # Nothing the source domain uses moved: every weight and statistic is the checkpoint's.
    assert _same_weights(adapted.model.state_dict(), load_checkpoint(ckpt).model.state_dict())
    assert rec["final"]["source_val"] == rec["baseline"]["source_val"]
    assert recipe("bn-domain").merge == 1, "kept whole"
    stats = adapted.bn_domains["target_0"]
    own = adapted.model.state_dict()
    scale = [k for k in stats if k.endswith(".weight")]
    assert scale and all(k[: -len("weight")] + "bias" in stats for k in scale)
    assert any(not torch.equal(stats[k], own[k]) for k in scale), "the scale trained"
    # A domain's scale and shift are applied at inference and the model's own put back after.
    scene = Scene(scenes[0], size=SIZE)
    rgb = np.stack([scene.read_rgb(i) for i in scene.frame_ids[:4]])
    auto = Labeler(adapted.model, "cpu", bn_domains=adapted.bn_domains)
    plain = Labeler(adapted.model, "cpu", bn_domains=adapted.bn_domains, domain="source")
    assert not torch.equal(auto.predict(rgb, scene).probs, plain.predict(rgb, scene).probs)
    assert _same_weights(adapted.model.state_dict(), own)
    cfg.bn = "adapt"
    with pytest.raises(InputError, match="it needs --bn blend or domain, not --bn adapt"):
        adapt_sequence(scenes[:1], ckpt, tmp_path / "run2", cfg, [source], [source])
    with pytest.raises(InputError, match=r"--mix 1 \(from --recipe sequential-replay\)"):
        adapt_sequence(scenes[:1], ckpt, tmp_path / "run3",
                       dataclasses.replace(config(labels_run), train_params="bn"))  # fmt: skip


def test_blended_batch_norm_holds_statistics_the_share_of_the_way_to_the_scene(inputs, tmp_path):
    from mapsam.adaptation.layout import MODELS_DIR
    from mapsam.segmentation.bn_domains import STATISTICS

    scenes, source, labels_run, ckpt = inputs
    source_net = load_checkpoint(ckpt).model.state_dict()
    domain = {}
    for share in (0.0, 0.5, 1.0):
        cfg = config(labels_run, "bn-blend", stats_share=share, bn_lr=1e-2)
        rec = adapt_sequence(scenes[:1], ckpt, tmp_path / f"run{share}", cfg, [source], [source])
        assert rec["config"]["bn"] == "blend" and rec["config"]["train_params"] == "bn"
        adapted = load_checkpoint(tmp_path / f"run{share}" / MODELS_DIR / "target_0.pt")
        assert _same_weights(adapted.model.state_dict(), source_net), "the source runs the source"
        domain[share] = adapted.bn_domains["target_0"]
    means = [k for k in domain[1.0] if k.endswith(STATISTICS[:2])]
    assert means and all(torch.equal(domain[0.0][k], source_net[k]) for k in means)
    assert any(not torch.allclose(domain[1.0][k], source_net[k]) for k in means)
    # Held while training: the half-way set is the midpoint of the source's and the scene's.
    for k in means:
        assert torch.allclose(domain[0.5][k], (source_net[k] + domain[1.0][k]) / 2, atol=1e-5)
    scale = [k for k in domain[0.0] if k.endswith(".weight")]
    assert any(not torch.equal(domain[0.0][k], source_net[k]) for k in scale), "scale trained"
    with pytest.raises(InputError, match=r"--stats-share 1\.5: must be in"):
        AdaptConfig(stats_share=1.5).validate()


def test_only_independent_labelling_is_spread_over_workers(inputs):
    """Sequential scene k is labelled by the model adapted on the scenes before it: no parallel
    labelling there; independent scenes are all labelled by the source model."""
    from mapsam.adaptation.labelling import parallel_labelling
    from mapsam.pipeline.executor import ExecutorConfig

    _, _, labels_run, _ = inputs
    ray = ExecutorConfig(executor="ray")
    cfg = config(None).validate()
    with pytest.raises(InputError, match="--mode sequential labels each scene with the model"):
        parallel_labelling(cfg, ray)
    assert not parallel_labelling(cfg, ExecutorConfig())
    assert parallel_labelling(config(None, "thesis").validate(), ray)
    assert not parallel_labelling(config(labels_run).validate(), ray), "--labels-from: nothing"


def test_routed_batch_norm_normalises_replay_frames_by_their_own_statistics():
    """A replay frame is normalised by its domain's stored statistics, which stay as they are;
    only the trained domain's frames move its running statistics; the loss is the batch's."""
    from mapsam.segmentation.bn_domains import BNRouting, bn_state
    from mapsam.segmentation.train import train_step

    torch.manual_seed(0)
    model = torch.nn.Sequential(
        torch.nn.Conv2d(3, 4, 1), torch.nn.BatchNorm2d(4), torch.nn.Conv2d(4, 3, 1)
    )
    other = {k: v + 5 for k, v in bn_state(model).items()}  # another domain's statistics
    kept = {k: v.clone() for k, v in other.items()}
    start = {k: v.clone() for k, v in model.state_dict().items()}
    x = torch.randn(5, 3, 6, 6)
    x[3:] += 10  # the replay frames: another domain entirely
    y = torch.randint(0, 3, (5, 6, 6))
    routing = BNRouting((None, None, None, other, other))
    trained, stored = routing.groups([0, 1, 2, 3, 4])
    assert trained == [0, 1, 2] and len(stored) == 1 and stored[0][1] == [3, 4]
    lone, rest = BNRouting((None, other, other)).groups([0, 1, 2])
    assert lone == [] and [p for _, p in rest] == [[0], [1, 2]], "one own frame: running stats"

    opt = torch.optim.SGD(model.parameters(), lr=0.0)
    model.train()
    loss = train_step(model, opt, x, y, None, routing.parts(model, [0, 1, 2, 3, 4]))
    assert all(m.training for m in model.modules()), "modes restored"
    assert all(torch.equal(v, kept[k]) for k, v in other.items()), "stored: unchanged"
    # The running statistics moved by the trained frames alone, as a batch of those three gives.
    alone = torch.nn.Sequential(*[type(m)(*_args(m)) for m in model])
    alone.load_state_dict(start)
    alone.train()
    alone(x[:3])
    assert torch.allclose(model[1].running_mean, alone[1].running_mean)
    assert torch.allclose(model[1].running_var, alone[1].running_var)
    # The loss is the whole batch's mean: the replay part under the other domain's statistics.
    model.load_state_dict(start)
    with torch.no_grad():
        own = model(x[:3])
        model.eval()
        model[1].running_mean.copy_(other["1.running_mean"])
        model[1].running_var.copy_(other["1.running_var"])
        replay = model(x[3:])
    want = torch.nn.functional.cross_entropy(torch.cat([own, replay]), y)
    assert loss == pytest.approx(want.item(), rel=1e-5)


def _args(m: torch.nn.Module) -> tuple:
    if isinstance(m, torch.nn.Conv2d):
        return (m.in_channels, m.out_channels, m.kernel_size)
    return (m.num_features,)


def test_independent_mode_with_mix_replays_source_frames_only(inputs, tmp_path):
    from mapsam.adaptation.layout import MODELS_DIR

    scenes, source, labels_run, ckpt = inputs
    cfg = config(labels_run, "thesis", mix=1.0)
    both = adapt_sequence(scenes, ckpt, tmp_path / "both", cfg, [source], [source])
    assert [s["replay_frames"] for s in both["steps"]] == [5, 5], "source only, no earlier scene"
    adapt_sequence(scenes[1:], ckpt, tmp_path / "alone", cfg, [source], [source])
    second = load_checkpoint(tmp_path / "both" / MODELS_DIR / "target_1.pt")
    only = load_checkpoint(tmp_path / "alone" / MODELS_DIR / "target_1.pt")
    assert _same_weights(second.model.state_dict(), only.model.state_dict())


def test_independent_network_is_kept_half_way_to_the_trained_weights(inputs, tmp_path):
    from mapsam.adaptation.layout import MODELS_DIR
    from mapsam.adaptation.scores import trained_end
    from mapsam.report.adaptation import adaptation_table

    scenes, source, labels_run, ckpt = inputs
    cfg = config(labels_run, "thesis")
    rec = adapt_sequence(scenes[:1], ckpt, tmp_path / "half", cfg, [source], [source])
    step = rec["steps"][0]
    assert step["merge"] == 0.5, "the independent mode's default share"
    start = load_checkpoint(ckpt).model.state_dict()
    trained = load_checkpoint(tmp_path / "half" / step["checkpoint"]).model.state_dict()
    kept = load_checkpoint(tmp_path / "half" / MODELS_DIR / "target_0.pt")
    domain = kept.bn_domains["target_0"]
    for k, v in kept.model.state_dict().items():
        if not v.is_floating_point():
            continue
        if k in domain:  # the model's own statistics stay the source's; the scene's are merged
            assert torch.equal(v, start[k])
            v = domain[k]
        assert torch.allclose(v, (start[k] + trained[k]) / 2, atol=1e-6), k
    assert not torch.allclose(trained["classifier.4.weight"], start["classifier.4.weight"])
    # The trained end is scored too: what the same run kept whole (--merge 1) scores.
    cfg.merge = 1.0
    whole = adapt_sequence(scenes[:1], ckpt, tmp_path / "whole", cfg, [source], [source])
    assert whole["steps"][0]["trained"] is None
    assert step["trained"]["after"] == pytest.approx(whole["steps"][0]["after"])
    assert step["trained"]["source_val_after"] == pytest.approx(
        whole["steps"][0]["source_val_after"]
    )
    assert rec["summary"]["mean_gain_trained"] == pytest.approx(whole["summary"]["mean_gain"])
    kept_whole = trained_end(rec)
    assert kept_whole["summary"]["mean_gain"] == pytest.approx(whole["summary"]["mean_gain"])
    assert kept_whole["summary"]["source_val_change"] == pytest.approx(
        whole["summary"]["source_val_change"]
    )
    assert trained_end(whole) is None
    table = adaptation_table({"half": rec}).splitlines()
    names = [r.split(" | ")[0] for r in table[2:]]
    assert names == ["| half", "| half: trained weights, not merged"]
    # Another share on a copy of the run reuses its training: the same trained checkpoint.
    shutil.copytree(tmp_path / "half", tmp_path / "quarter")
    trained_bytes = (tmp_path / "half" / step["checkpoint"]).read_bytes()
    cfg.merge = 0.25
    quarter = adapt_sequence(scenes[:1], ckpt, tmp_path / "quarter", cfg, [source], [source])
    assert (tmp_path / "quarter" / step["checkpoint"]).read_bytes() == trained_bytes
    assert quarter["steps"][0]["trained"] == step["trained"]
    kept = load_checkpoint(tmp_path / "quarter" / MODELS_DIR / "target_0.pt").model.state_dict()
    k = "classifier.4.weight"
    assert torch.allclose(kept[k], 0.75 * start[k] + 0.25 * trained[k], atol=1e-6)
    cfg.merge = 1.5
    with pytest.raises(InputError, match="must be in"):
        adapt_sequence(scenes[:1], ckpt, tmp_path / "bad", cfg, [source], [source])


# -- recipes, per-domain heads, relabelling rounds ---------------------------------------------


def test_recipes_are_whole_configs_and_given_values_override():
    from mapsam.adaptation.config import RECIPES

    default = AdaptConfig().validate()
    assert default.recipe == "bn-domain" and default == RECIPES["bn-domain"]
    assert (default.mode, default.bn, default.train_params) == ("independent", "domain", "bn")
    assert (default.merge, default.replay.mix, default.augment.crop) == (1.0, 0.0, 0.5)
    assert (default.train.loss, default.rounds) == ("plain", 1)
    assert (default.augment.classmix, default.pixel_weight, default.holdout) == (0.5, "none", 0)
    assert recipe("bn-blend").augment.classmix == 0, "only bn-domain's"
    mixless = AdaptConfig(augment=dataclasses.replace(AdaptConfig().augment, classmix=0.0))
    assert mixless.validate().augment.classmix == 0, "a given --classmix 0 overrides"
    thesis = recipe("thesis").validate()
    assert (thesis.train_params, thesis.merge, thesis.train.loss) == ("all", 0.5, "balanced")
    for name, whole in RECIPES.items():  # every recipe runs as it is: none refuses itself
        assert whole.recipe == name and recipe(name).validate() == whole
    changed = recipe("thesis")
    changed.train.epochs = 99
    assert RECIPES["thesis"].train.epochs == 10, "a recipe's copy is the caller's own"
    with pytest.raises(InputError, match="--recipe nope: unknown"):
        recipe("nope")
    # A given value overrides the recipe's, the rest stays the recipe's.
    over = dataclasses.replace(recipe("sequential-replay"), merge=0.7).validate()
    assert (over.mode, over.merge, over.replay.mix) == ("sequential", 0.7, 1.0)
    # Batches of 2 are refused only where the recipe replays (batch norm needs 2 own frames).
    small = TrainConfig(batch_size=2)
    assert AdaptConfig(train=small).validate().train.batch_size == 2
    with pytest.raises(InputError, match=r"--batch-size 2 with --mix 1 \(from --recipe sequen"):
        dataclasses.replace(recipe("sequential-replay"), train=small).validate()
    # A contradiction names both flags and where each came from.
    with pytest.raises(InputError) as e:
        AdaptConfig(replay=ReplayConfig(mix=1.0)).validate()
    assert "--train-params bn (from --recipe bn-domain)" in str(e.value)
    assert "--mix 1 (given)" in str(e.value)
    whole = dataclasses.replace(recipe("bn-domain"), train_params="all", merge=0.5)
    assert whole.validate().merge == 0.5


def test_cli_adapt_states_its_recipe_and_refuses_contradictions(inputs, tmp_path, capsys):
    scenes, _, labels_run, ckpt = inputs
    with pytest.raises(SystemExit):
        main(["adapt", "--help"])
    text = "".join(capsys.readouterr().out.split())
    assert "(default:bn-domain)" in text and "bn-domain:eachscenefromthesourcemodel" in text
    assert "bn-blend:asbn-domain,butbatchnorm" in text
    out = tmp_path / "refused"
    args = ["adapt", str(scenes[0]), "--checkpoint", str(ckpt), "--out", str(out),
            "--labels-from", str(labels_run)]  # fmt: skip
    assert main([*args, "--train-params", "bn-head", "--bn", "frozen"]) == 2
    err = capsys.readouterr().err
    assert "--train-params bn-head (given)" in err and "--bn frozen (given)" in err
    # the recipe's values hold where no flag is given, a flag given overrides its own setting
    assert main([*args, "--recipe", "sequential-replay", "--train-params", "bn"]) == 2
    err = capsys.readouterr().err
    assert "--train-params bn (given)" in err and "--mix 1 (from --recipe sequential-replay)" in err
    assert not out.exists(), "refused before the folder was made"


def test_head_domain_keeps_the_source_network_and_a_head_per_domain(inputs, tmp_path):
    from mapsam.adaptation.layout import MODELS_DIR
    from mapsam.segmentation.inference import Labeler

    scenes, source, labels_run, ckpt = inputs
    cfg = config(labels_run, "head-domain", bn_lr=1e-2, head_lr=1e-2)
    rec = adapt_sequence(scenes[:1], ckpt, tmp_path / "run", cfg, [source], [source])
    assert rec["recipe"] == "head-domain" and rec["config"]["train_params"] == "bn-head"
    adapted = load_checkpoint(tmp_path / "run" / MODELS_DIR / "target_0.pt")
    source_net = load_checkpoint(ckpt).model.state_dict()
    assert _same_weights(adapted.model.state_dict(), source_net), "the source runs the source"
    assert rec["steps"][0]["source_val_after"] == rec["baseline"]["source_val"]
    own = adapted.bn_domains["target_0"]
    head = [k for k in own if k.startswith("classifier.") and not k.endswith(("running_mean",
            "running_var", "num_batches_tracked"))]  # fmt: skip
    assert "classifier.4.weight" in head and "classifier.1.weight" in head
    assert not torch.equal(own["classifier.4.weight"], source_net["classifier.4.weight"])
    assert not any(k.startswith("backbone.") and k.endswith("conv.weight") for k in own)
    scene = Scene(scenes[0], size=SIZE)
    rgb = np.stack([scene.read_rgb(i) for i in scene.frame_ids[:4]])
    auto = Labeler(adapted.model, "cpu", bn_domains=adapted.bn_domains)
    plain = Labeler(adapted.model, "cpu", bn_domains=adapted.bn_domains, domain="source")
    assert not torch.equal(auto.predict(rgb, scene).probs, plain.predict(rgb, scene).probs)
    assert _same_weights(adapted.model.state_dict(), source_net), "the head put back after"


@pytest.mark.slow
def test_a_second_round_labels_with_the_adapted_network_and_resumes(inputs, tmp_path,
                                                                     monkeypatch):  # fmt: skip
    """Round 2 relabels the scene through the pipeline with round 1's network (its domain's
    batch norm applied) and trains again from the source; a kill inside round 2 resumes to the
    same network."""
    import mapsam.adaptation.sequence as sequence
    from mapsam.adaptation.layout import MODELS_DIR, labels_root, round_model_path
    from mapsam.config import to_dict
    from mapsam.io import file_sha256
    from mapsam.pipeline.config import RunConfig

    scenes, source, labels_run, ckpt = inputs
    run_cfg = RunConfig()
    run_cfg.frames.every = 2
    run_cfg.map.voxel_size = 0.1
    write_json(tmp_path / "pipeline.json", to_dict(run_cfg))
    cfg = config(labels_run, "bn-blend")
    cfg.rounds, cfg.labels = 2, "pseudo"
    cfg.pipeline_config, cfg.bn_lr = tmp_path / "pipeline.json", 1e-2
    whole = adapt_sequence(scenes[:1], ckpt, tmp_path / "whole", cfg, [source], [source])
    first, second = whole["steps"][0]["rounds"]
    assert Path(first["labels"]).parent.parent == labels_run
    r2 = labels_root(tmp_path / "whole", 1) / "target_0"
    assert Path(second["labels"]).parent == r2
    stage = json.loads((r2 / "deeplab" / "stage.json").read_text())
    kept = round_model_path(tmp_path / "whole", 0, "target_0", 0)
    assert stage["params"]["checkpoint"] == file_sha256(kept), "labelled by round 1's network"
    assert load_checkpoint(kept).bn_domains["target_0"], "with its domain's batch norm"
    r2_metrics = json.loads(
        SceneRun(labels_root(tmp_path / "whole", 1), "target_0").metrics.read_text()
    )
    assert set(r2_metrics["dirs"]) == {"deeplab", "pseudo"}, "pseudo-label rounds skip SAM"
    assert {"deeplab", "pseudo"} <= set(r2_metrics["evaluation"]) and "refined" not in r2_metrics[
        "evaluation"
    ]
    assert whole["steps"][0]["after"] == second["after"]
    assert [r["round"] for r in whole["summary"]["rounds"]] == [1, 2]

    real_fit = sequence.fit

    def killed_in_round_two(*args, **kw):
        if kw["run_config"].get("round") == 2:
            raise KeyboardInterrupt
        return real_fit(*args, **kw)

    monkeypatch.setattr(sequence, "fit", killed_in_round_two)
    with pytest.raises(KeyboardInterrupt):
        adapt_sequence(scenes[:1], ckpt, tmp_path / "killed", cfg, [source], [source])
    monkeypatch.setattr(sequence, "fit", real_fit)
    r2_stage = labels_root(tmp_path / "killed", 1) / "target_0" / "deeplab" / "stage.json"
    labelled = r2_stage.stat().st_mtime_ns
    resumed = adapt_sequence(scenes[:1], ckpt, tmp_path / "killed", cfg, [source], [source])
    assert r2_stage.stat().st_mtime_ns == labelled, "round 2's labels reused, not made again"
    assert resumed["steps"][0]["rounds"][1]["after"] == second["after"]
    a = load_checkpoint(tmp_path / "whole" / MODELS_DIR / "target_0.pt")
    b = load_checkpoint(tmp_path / "killed" / MODELS_DIR / "target_0.pt")
    assert _same_weights(a.bn_domains["target_0"], b.bn_domains["target_0"])


def test_a_rerun_on_changed_labels_or_images_trains_the_scene_again(inputs, tmp_path, capsys):
    """adapt's resume key holds what a scene trained on by content: a rerun after its labels
    or its colour images changed trains it again, and one on the same inputs is a cache."""
    from mapsam.io import read_rgb, write_image

    scenes, _, labels_run, ckpt = inputs
    scene = Path(shutil.copytree(scenes[0], tmp_path / "target_0"))
    labels = Path(shutil.copytree(labels_run, tmp_path / "labels"))
    cfg = AdaptConfig(labels_from=labels, scene=SceneConfig(size=SIZE),
                      train=TrainConfig(epochs=1, batch_size=4, device="cpu"))  # fmt: skip
    run = tmp_path / "run"

    def adapted() -> dict[str, torch.Tensor]:
        capsys.readouterr()
        adapt_sequence([scene], ckpt, run, cfg)
        return load_checkpoint(run / "models" / "target_0.pt").bn_domains["target_0"]

    first = adapted()
    assert all(torch.equal(first[k], v) for k, v in adapted().items())
    assert "changed since" not in capsys.readouterr().err
    write_labels(labels / "target_0" / "refined", 0, np.full((48, 64), 1, np.uint8))
    relabelled = adapted()
    assert "trained on labels that changed since; training again" in capsys.readouterr().err
    assert any(not torch.equal(first[k], v) for k, v in relabelled.items())
    image = scene / "color" / "3.png"
    write_image(image, 255 - read_rgb(image))
    adapted()
    assert "trained on images that changed since; training again" in capsys.readouterr().err
