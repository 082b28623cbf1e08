"""The independent mode and batch norm kept per domain: the source runs the source."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch
from adapt_fixtures import SIZE, config, same_weights, write_inputs

from mapsam.adaptation.config import AdaptConfig, recipe
from mapsam.adaptation.sequence import adapt_sequence
from mapsam.cli import main
from mapsam.data import Scene
from mapsam.errors import InputError
from mapsam.segmentation.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    return write_inputs(tmp_path_factory.mktemp("adapt"))


def test_independent_mode_starts_every_scene_from_the_source_weights(inputs, tmp_path):
    from mapsam.adaptation.layout import MODELS_DIR

    scenes, source, labels_run, ckpt = inputs
    cfg = config(labels_run, "thesis")
    both = adapt_sequence(scenes, ckpt, tmp_path / "both", cfg, [source], [source])
    alone = adapt_sequence(scenes[1:], ckpt, tmp_path / "alone", cfg, [source], [source])
    # The second scene's model is what training on it alone from the source gives.
    second = load_checkpoint(tmp_path / "both" / MODELS_DIR / "target_1.pt")
    only = load_checkpoint(tmp_path / "alone" / MODELS_DIR / "target_1.pt")
    assert same_weights(second.model.state_dict(), only.model.state_dict())
    first = load_checkpoint(tmp_path / "both" / MODELS_DIR / "target_0.pt")
    assert not same_weights(first.model.state_dict(), second.model.state_dict())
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
    assert same_weights(adapted.model.state_dict(), load_checkpoint(ckpt).model.state_dict())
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
    assert same_weights(adapted.model.state_dict(), own)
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
        assert same_weights(adapted.model.state_dict(), source_net), "the source runs the source"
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


def test_independent_mode_with_mix_replays_source_frames_only(inputs, tmp_path):
    from mapsam.adaptation.layout import MODELS_DIR

    scenes, source, labels_run, ckpt = inputs
    cfg = config(labels_run, "thesis", mix=1.0)
    both = adapt_sequence(scenes, ckpt, tmp_path / "both", cfg, [source], [source])
    assert [s["replay_frames"] for s in both["steps"]] == [5, 5], "source only, no earlier scene"
    adapt_sequence(scenes[1:], ckpt, tmp_path / "alone", cfg, [source], [source])
    second = load_checkpoint(tmp_path / "both" / MODELS_DIR / "target_1.pt")
    only = load_checkpoint(tmp_path / "alone" / MODELS_DIR / "target_1.pt")
    assert same_weights(second.model.state_dict(), only.model.state_dict())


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
