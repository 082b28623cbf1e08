"""Source training on cached encoder features, the warm-up schedule, and `mapsam evaluate`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import write_coloured_scene
from mapsam.cli import main
from mapsam.data import Scene
from mapsam.errors import InputError
from mapsam.io import read_json, write_json
from mapsam.report.training import training_curve
from mapsam.segmentation.config import HeadStageConfig, SourceConfig, TrainConfig
from mapsam.segmentation.dataset import scene_frames
from mapsam.segmentation.feature_cache import build_feature_cache, evaluate_cached
from mapsam.segmentation.inference import Labeler, evaluate
from mapsam.segmentation.model import build_model, to_input
from mapsam.segmentation.source_training import stage_path, train_source
from mapsam.segmentation.train import lr_factor

SIZE = (64, 48)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return write_coloured_scene(tmp_path_factory.mktemp("cache") / "scene", frames=6)


@pytest.fixture(scope="module")
def samples(scene_dir):
    return scene_frames(Scene(scene_dir, size=SIZE))


@pytest.fixture(scope="module")
def model() -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model("efficientnet_lite0")


def test_cache_holds_the_encoder_output_of_each_frame_and_its_flip(tmp_path, samples, model):
    cache = build_feature_cache(model.backbone, "efficientnet_lite0", samples, tmp_path, SIZE)
    assert cache.features.shape[:2] == (6, 2) and cache.features.dtype == np.float16
    rgb = samples[2].scene.read_rgb(samples[2].frame_id)
    with torch.inference_mode():
        x = to_input(rgb)
        plain, flipped = (model.backbone.eval()(v)["out"][0] for v in (x, x.flip(-1)))
    assert torch.allclose(cache.item(2, 0)[0], plain, atol=2e-2, rtol=1e-2)
    assert torch.allclose(cache.item(2, 1)[0], flipped, atol=2e-2, rtol=1e-2)
    gt = samples[2].scene.read_gt(samples[2].frame_id)
    assert np.array_equal(cache.item(2, 0)[1], gt) and np.array_equal(
        cache.item(2, 1)[1], gt[:, ::-1]
    )
    # Written once: a second build reads it back without running the encoder.
    stamp = (tmp_path / "features.npy").stat().st_mtime_ns
    calls = []
    hook = model.backbone.register_forward_hook(lambda *a: calls.append(1))
    try:
        again = build_feature_cache(model.backbone, "efficientnet_lite0", samples, tmp_path, SIZE)
    finally:
        hook.remove()
    assert not calls and (tmp_path / "features.npy").stat().st_mtime_ns == stamp
    assert np.array_equal(again.features, cache.features)
    # Head on cached features = the whole network on the images, in eval mode.
    whole = evaluate(Labeler(model, "cpu"), samples).matrix
    cached = evaluate_cached(model, cache).matrix
    assert np.abs(whole - cached).sum() <= 0.002 * whole.sum()


def test_an_interrupted_build_continues(tmp_path, samples, model):
    full = build_feature_cache(model.backbone, "efficientnet_lite0", samples, tmp_path / "a", SIZE)
    part = tmp_path / "b"
    build_feature_cache(model.backbone, "efficientnet_lite0", samples, part, SIZE, batch_size=4)
    record = read_json(part / "cache.json")
    write_json(part / "cache.json", {**record, "done": 4})  # as if killed after the 1st batch
    np.load(part / "features.npy", mmap_mode="r+")[4:] = 0
    resumed = build_feature_cache(model.backbone, "efficientnet_lite0", samples, part, SIZE)
    assert np.array_equal(resumed.features, full.features)


def test_a_cache_from_another_backbone_size_or_frame_set_is_refused(tmp_path, samples, model):
    build_feature_cache(model.backbone, "efficientnet_lite0", samples, tmp_path, SIZE)
    with pytest.raises(InputError, match="another backbone"):
        build_feature_cache(model.backbone, "mobilenet_v3_large", samples, tmp_path, SIZE)
    with pytest.raises(InputError, match="another image size"):
        build_feature_cache(model.backbone, "efficientnet_lite0", samples, tmp_path, (96, 72))
    with pytest.raises(InputError, match="another frame set"):
        build_feature_cache(model.backbone, "efficientnet_lite0", samples[:3], tmp_path, SIZE)
    other = build_model("efficientnet_lite0", pretrained=False)
    with pytest.raises(InputError, match="other encoder weights"):
        build_feature_cache(other.backbone, "efficientnet_lite0", samples, tmp_path, SIZE)
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="not a feature cache"):
        build_feature_cache(model.backbone, "efficientnet_lite0", samples, tmp_path / "x", SIZE)


def test_warm_up_then_poly_decay():
    cfg = TrainConfig(warmup_steps=4, poly_power=1.0)
    assert [lr_factor(s, 12, cfg) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert lr_factor(4, 12, cfg) == 1.0 and lr_factor(8, 12, cfg) == 0.5
    assert lr_factor(3, 12, TrainConfig()) == (1 - 3 / 12) ** 0.9


def _cached_config() -> SourceConfig:
    return SourceConfig(
        size=SIZE,
        train_eval=3,
        head=HeadStageConfig(
            cache_features=True, head_epochs=2, head_batch_size=3, head_warmup_steps=1
        ),
        train=TrainConfig(epochs=1, batch_size=3, device="cpu", seed=3),
    )


def test_cached_run_killed_and_resumed_ends_with_the_same_weights(tmp_path, scene_dir):
    cfg = _cached_config()

    def run(out: Path, stop_at: tuple[str, int] | None = None) -> torch.nn.Module:
        def stop(entry: dict) -> None:
            if (entry.get("stage", "full"), entry["epoch"]) == stop_at:
                raise KeyboardInterrupt

        try:
            return train_source([scene_dir], out, cfg, [scene_dir], on_epoch=stop).model
        except KeyboardInterrupt:
            return run(out)  # a new process, starting over from the same command

    straight = run(tmp_path / "a" / "m.pt")
    killed_in_head = run(tmp_path / "b" / "m.pt", stop_at=("head", 1))
    killed_in_fine_tuning = run(tmp_path / "c" / "m.pt", stop_at=("full", 1))
    for other in (killed_in_head, killed_in_fine_tuning):
        for (k, a), b in zip(
            straight.state_dict().items(), other.state_dict().values(), strict=True
        ):
            assert torch.equal(a, b), k
    record = json.loads((tmp_path / "b" / "m.json").read_text())
    assert [h["stage"] for h in record["head_history"]] == ["head", "head"]
    assert all("train_miou" in h and "val_miou" in h for h in record["head_history"])
    assert "train_miou" in record["history"][0] and record["complete"]
    assert stage_path(tmp_path / "b" / "m.pt", "head").is_file()
    assert training_curve(record)[:4] == b"\x89PNG", "the record draws the training curve"
    assert (tmp_path / "b" / "m.features" / "train" / "cache.json").is_file()


def test_head_only_run_writes_the_final_checkpoint(tmp_path, scene_dir):
    cfg = _cached_config()
    cfg.train.epochs = 0
    result = train_source([scene_dir], tmp_path / "m.pt", cfg, [scene_dir])
    record = json.loads((tmp_path / "m.json").read_text())
    assert record["complete"] and len(record["history"]) == 2 and result.validation["pixels"] > 0


def test_warm_restart_starts_from_the_given_checkpoint(tmp_path, scene_dir):
    cfg = _cached_config()
    cfg.train.epochs = 0
    first = train_source([scene_dir], tmp_path / "a.pt", cfg, [scene_dir]).model
    restart = SourceConfig(
        size=SIZE, init=str(tmp_path / "a.pt"), train=TrainConfig(epochs=1, batch_size=3, lr=0.0)
    )
    again = train_source([scene_dir], tmp_path / "b.pt", restart, [scene_dir]).model
    weights = {k: v for k, v in again.state_dict().items() if "running" not in k}
    for k, v in weights.items():  # lr 0: only batch-norm statistics may move
        if v.is_floating_point():
            assert torch.equal(v, first.state_dict()[k]), k
    record = json.loads((tmp_path / "b.json").read_text())
    assert "init_sha256" in record["config"]
    # The record carries the epochs that made the starting point, for the curve of the chain.
    assert [(e["stage"], e["run"]) for e in record["earlier_history"]] == [("head", 0)] * 2
    assert training_curve(record)[:4] == b"\x89PNG"
    with pytest.raises(InputError, match="exclude each other"):
        train_source(
            [scene_dir],
            tmp_path / "c.pt",
            SourceConfig(
                size=SIZE, init=str(tmp_path / "a.pt"), head=HeadStageConfig(cache_features=True)
            ),
            [scene_dir],
        )
    with pytest.raises(InputError, match=r"missing\.pt"):
        train_source(
            [scene_dir],
            tmp_path / "d.pt",
            SourceConfig(size=SIZE, init=str(tmp_path / "missing.pt")),
            [scene_dir],
        )


def test_cli_evaluate_groups_scenes_by_domain(tmp_path, scene_dir, model, capsys):
    from mapsam.segmentation.checkpoint import save_checkpoint

    ckpt = tmp_path / "m.pt"
    save_checkpoint(ckpt, model, "efficientnet_lite0")
    target = write_coloured_scene(tmp_path / "target-A_0000", frames=4, seed=1)
    meta = read_json(target / "mapsam.json")
    write_json(target / "mapsam.json", {**meta, "domain": "target-A"})
    source = tmp_path / "source_0000"
    source.symlink_to(scene_dir)
    args = ["evaluate", str(source), str(target), "--checkpoint", str(ckpt), "--size", "64x48"]
    assert main([*args, "--json", "--out", str(tmp_path / "e.json")]) == 0
    result = json.loads(capsys.readouterr().out)
    groups = result["groups"]
    assert set(groups) == {"source", "target-A"} and groups["target-A"]["frames"] == 4
    assert set(result["shared_classes"]) == {"wall", "floor", "table", "chair"}
    assert groups["source"]["drop_miou"] == 0
    assert groups["target-A"]["drop_miou"] == pytest.approx(
        groups["source"]["miou"] - groups["target-A"]["miou"]
    )
    assert json.loads((tmp_path / "e.json").read_text())["groups"].keys() == groups.keys()
    assert main(args) == 0 and "mIoU shared classes" in capsys.readouterr().out
