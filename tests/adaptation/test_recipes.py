"""Recipes as whole configs, per-domain heads, relabelling rounds and content-keyed reruns."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from adapt_fixtures import SIZE, config, same_weights, write_inputs

from mapsam.adaptation.config import AdaptConfig, ReplayConfig, recipe
from mapsam.adaptation.sequence import adapt_sequence
from mapsam.cli import main
from mapsam.data import Scene
from mapsam.data.label_folder import write_labels
from mapsam.data.scene_config import SceneConfig
from mapsam.errors import InputError
from mapsam.io import write_json
from mapsam.pipeline.layout import SceneRun
from mapsam.segmentation.checkpoint import load_checkpoint
from mapsam.segmentation.config import TrainConfig


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    return write_inputs(tmp_path_factory.mktemp("adapt"))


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
    assert same_weights(adapted.model.state_dict(), source_net), "the source runs the source"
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
    assert same_weights(adapted.model.state_dict(), source_net), "the head put back after"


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
    assert same_weights(a.bn_domains["target_0"], b.bn_domains["target_0"])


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
