"""The online loop: a bag streamed end to end, intake never waiting for training, the CLI."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import torch

from bag_builder import scene_to_bag
from mapsam.adaptation.config import OnlineConfig
from mapsam.adaptation.online import OnlineLoop
from mapsam.cli import main
from mapsam.data import Scene
from mapsam.data.rosbag import BagSource
from mapsam.mapping import MapConfig
from mapsam.segmentation.checkpoint import load_checkpoint, save_checkpoint
from mapsam.segmentation.config import TrainConfig
from mapsam.segmentation.model import build_model

pytestmark = pytest.mark.slow
SIZE = (80, 60)


@pytest.fixture(scope="module")
def stream(tmp_path_factory):
    """A small generated target scene, the same frames as a ROS 2 bag, and a small model."""
    from mapsam.data.synthetic import generate_scene

    root = tmp_path_factory.mktemp("online")
    scene = generate_scene(
        root / "target-B_0000", "target-B", frames=16, seed=5, color_size=SIZE, show_progress=False
    )
    topics = scene_to_bag(Scene(scene, size=SIZE), root / "bag")
    torch.manual_seed(0)
    ckpt = root / "model.pt"
    save_checkpoint(ckpt, build_model("mobilenet_v3_large", pretrained=False), "mobilenet_v3_large")
    return scene, root / "bag", topics, ckpt


def loop_config(**kw) -> OnlineConfig:
    cfg = OnlineConfig(
        integrate_every=2, keyframe_every=2, train_every=4, round_steps=2, min_keyframes=2,
        labels="pseudo", train=TrainConfig(batch_size=2, lr=1e-4, device="cpu"),
    )  # fmt: skip
    for k, v in kw.items():
        setattr(cfg, k, v)
    return cfg


def test_bag_streams_through_without_waiting_for_training(stream):
    _, bag, topics, _ = stream
    source = BagSource(bag, topics, SIZE)
    model = build_model("mobilenet_v3_large", pretrained=False)
    loop = OnlineLoop(model, None, loop_config(), MapConfig(voxel_size=0.1), device="cpu")
    # Hold the first training round until three more frames went in: if push waited for
    # training, those frames could never arrive and the round would time out.
    gate, held = threading.Event(), {"frames": 0}
    real_round = loop.trainer.run_round

    def gated_round(samples):
        if loop.status.rounds_started == 1:
            assert gate.wait(timeout=120), "intake stopped while a round was training"
        return real_round(samples)

    loop.trainer.run_round = gated_round
    for frame in source:
        labels = loop.push(frame)
        assert labels.shape == (SIZE[1], SIZE[0])
        if loop.training:
            held["frames"] += 1
            if held["frames"] >= 3:
                gate.set()
    status = loop.close()
    assert status.frames_in == len(source) == 16
    assert status.integrated == 8 and status.map_blocks > 0
    assert status.keyframes >= 2
    assert status.frames_while_training >= 3
    assert status.rounds_started >= 1 and status.rounds_done == status.rounds_started
    assert status.model_swaps == status.rounds_done
    assert status.last_loss is not None and np.isfinite(status.last_loss)
    assert status.scored_frames == 0 and status.miou is None, "a bag carries no GT"


def test_swapped_weights_are_the_trained_ones_and_interleaved_is_repeatable(stream):
    scene_dir, *_ = stream
    frames = list(Scene(scene_dir, size=SIZE))[:9]

    def run() -> OnlineLoop:
        torch.manual_seed(0)
        model = build_model("mobilenet_v3_large", pretrained=False)
        cfg = loop_config(background=False, round_steps=1, train_params="all")
        loop = OnlineLoop(model, None, cfg, MapConfig(voxel_size=0.1))
        before = {k: v.clone() for k, v in model.state_dict().items()}
        for f in frames:
            loop.push(f)
        loop.close()
        assert loop.status.frames_while_training == 0, "interleaved rounds run inside push"
        assert not torch.equal(
            before["classifier.4.weight"], model.state_dict()["classifier.4.weight"]
        )
        return loop

    a, b = run(), run()
    assert a.status == b.status
    for (k, x), y in zip(a.model.state_dict().items(), b.model.state_dict().values(), strict=True):
        assert torch.equal(x, y), k
    for (k, x), y in zip(
        a.model.state_dict().items(), a.trainer.model.state_dict().values(), strict=True
    ):
        assert torch.equal(x, y), f"live model lacks the trained {k}"


def test_per_domain_rounds_leave_the_source_tensors_and_swap_the_domain_set_in(stream):
    from mapsam.segmentation.bn_domains import bn_state, domain_parameters

    scene_dir, *_ = stream
    frames = list(Scene(scene_dir, size=SIZE))[:9]
    torch.manual_seed(0)
    model = build_model("mobilenet_v3_large", pretrained=False)
    source = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = loop_config(background=False, round_steps=2, eval_every=1, bn_lr=0.05)
    assert cfg.train_params == "bn", "per-domain batch norm is the default"
    loop = OnlineLoop(model, None, cfg, MapConfig(voxel_size=0.1), domain="target-B")
    for f in frames:
        loop.push(f)
    status = loop.close()
    assert status.rounds_done >= 1 and status.model_swaps == status.rounds_done
    for k, v in model.state_dict().items():
        assert torch.equal(v, source[k]), f"the live model's own {k} moved"
    params = set(domain_parameters(model, "bn"))
    trained = dict(loop.trainer.model.named_parameters())
    assert {n for n, p in trained.items() if p.requires_grad} == params
    assert all(torch.equal(p, source[n]) for n, p in trained.items() if n not in params)
    held = loop.bn_domains["target-B"]
    assert set(held) == set(bn_state(model, sorted(params)))
    assert any(not torch.equal(held[n], source[n]) for n in params), "the round trained nothing"
    # The live Labeler applies the domain's set; the source Labeler is the same object without
    # it. (This untrained network gives every pixel one class, so its outputs tell them apart.)
    assert loop.source.model is loop.model
    live, own = loop.labeler.predict(frames[-1].rgb), loop.source.predict(frames[-1].rgb)
    assert not torch.allclose(live.probs, own.probs)
    assert torch.equal(loop.source.predict(frames[-1].rgb).probs, own.probs), "set not undone"
    # Both models were scored on the same frames; before the first round they are one network.
    assert status.scored_frames == len(loop.scored) == len(frames)
    assert status.miou is not None and status.source_miou is not None
    first = loop.scored[0]
    assert first.index == 0 and np.array_equal(first.live.matrix, first.source.matrix)


def test_blended_rounds_hold_statistics_the_share_of_the_way_to_the_buffer(stream):
    from mapsam.adaptation.online import Trainer
    from mapsam.segmentation.bn_domains import STATISTICS

    scene_dir, *_ = stream
    samples = [(f.rgb, f.gt) for f in list(Scene(scene_dir, size=SIZE))[:4]]
    torch.manual_seed(0)
    model = build_model("mobilenet_v3_large", pretrained=False)
    source = {k: v.clone() for k, v in model.state_dict().items()}
    states = {}
    for share in (0.0, 0.5, 1.0):
        cfg = loop_config(bn="blend", stats_share=share, bn_lr=0.05)
        states[share], _ = Trainer(model, cfg, torch.device("cpu")).run_round(samples)
    stats = [k for k in states[0.0] if k.endswith(STATISTICS[:2])]
    assert stats and all(torch.equal(states[0.0][k], source[k]) for k in stats)
    assert any(not torch.allclose(states[1.0][k], source[k]) for k in stats)
    for k in stats:  # held while the round trained: the midpoint of the start's and the buffer's
        assert torch.allclose(states[0.5][k], (source[k] + states[1.0][k]) / 2, atol=1e-5)
    scale = [k for k in states[0.0] if k.endswith(".weight")]
    assert any(not torch.equal(states[0.0][k], source[k]) for k in scale), "scale trained"
    # Held across rounds too: at share 0 the statistics never leave the start's.
    trainer = Trainer(model, loop_config(bn="blend", stats_share=0.0), torch.device("cpu"))
    trainer.run_round(samples)
    again, _ = trainer.run_round(samples)
    assert all(torch.equal(again[k], source[k]) for k in stats)
    assert all(torch.equal(v, source[k]) for k, v in model.state_dict().items())


def test_last_part_sums_the_matrices_of_the_stream_s_last_third():
    from mapsam.adaptation.online import ScoredFrame, last_part
    from mapsam.evaluation import ConfusionMatrix

    gt = np.array([[1, 2]], np.uint8)

    def frame(i: int, live: list[int]) -> dict:
        cm = ConfusionMatrix().update(np.array([live], np.uint8), gt)
        return ScoredFrame(i, cm, ConfusionMatrix().update(np.array([[1, 1]], np.uint8), gt))

    scored = [frame(0, [2, 2]).to_dict(), frame(7, [1, 2]).to_dict(), frame(8, [1, 2]).to_dict()]
    part = last_part(scored, frames=9)
    assert part["from_frame"] == 6 and part["scored_frames"] == 2
    assert part["live"] == 100 and part["source"] == 25 and part["gain"] == 75
    assert last_part(scored[:1], frames=9)["live"] is None


def test_cli_online_over_a_scene_with_refined_labels(stream, tmp_path, capsys):
    scene_dir, _, _, ckpt = stream
    args = [
        "online", str(scene_dir), "--checkpoint", str(ckpt), "--out", str(tmp_path / "out"),
        "--size", "80x60", "--voxel-size", "0.1", "--integrate-every", "2", "--keyframe-every", "4",
        "--train-every", "8", "--round-steps", "1", "--min-keyframes", "2", "--batch-size", "2",
        "--device", "cpu", "--max-frames", "12", "--rerun-save", str(tmp_path / "online.rrd"),
    ]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "frames 12" in out and "model swaps" in out
    # --rerun-save: every frame with its live labels and GT, the three keyframes' labels, the map
    # growing (a mesh at frame 0, every 30 frames and at the end) and both scores (frames 0, 10).
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for c in RrdReader(tmp_path / "online.rrd").stream():
        rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    image = "/target-B/camera/image"
    assert rows[f"{image}/rgb"] == rows[f"{image}/live"] == rows[f"{image}/gt"] == 12
    assert rows[f"{image}/keyframe"] == 3 and rows[f"{image}/depth"] == 12
    assert rows["/target-B/miou/live"] == rows["/target-B/miou/source"] == 2
    assert rows["/target-B/mesh"] == 2
    record = json.loads((tmp_path / "out" / "online.json").read_text())
    status = record["status"]
    assert status["frames_in"] == 12 and status["keyframes"] == 3 and status["rounds_done"] >= 1
    assert record["config"]["online"]["labels"] == "refined"
    assert (tmp_path / "out" / "model.pt").is_file() and (tmp_path / "out" / "mesh.ply").is_file()
    assert "(source " in out, "the status line shows the source model's mIoU beside the live one"
    # Frames 0 (the first with GT) and 10 are scored, both models, with their matrices.
    assert [s["frame"] for s in record["scored"]] == [0, 10] and status["source_miou"] is not None
    assert status["label_miou"] is not None and status["keyframe_live_miou"] is not None
    assert 0 < status["label_coverage"] <= 100 and status["keyframe_live_miou_covered"] is not None
    assert status["label_miou_covered"] >= status["label_miou"], "covered pixels only: no misses"
    assert {"live_miou", "source_miou", "live", "source"} <= set(record["scored"][0])
    assert record["last_third"]["from_frame"] == 8 and record["last_third"]["scored_frames"] == 1
    # model.pt is saved as `mapsam adapt` saves it: the source weights, the domain's set beside.
    adapted, start = load_checkpoint(tmp_path / "out" / "model.pt"), load_checkpoint(ckpt)
    assert record["domain"] == "target-B" and set(adapted.bn_domains) == {"target-B"}
    assert "classifier.4.weight" not in adapted.bn_domains["target-B"]
    for k, v in adapted.model.state_dict().items():
        assert torch.equal(v, start.model.state_dict()[k]), k
    # Given as --checkpoint, it goes on from the domain's set.
    again = [*args[:3], str(tmp_path / "out" / "model.pt"), "--out", str(tmp_path / "again"),
             *args[6:], "--labels", "pseudo", "--max-frames", "3"]  # fmt: skip
    assert main(again) == 0
    record = json.loads((tmp_path / "again" / "online.json").read_text())
    assert record["started_from"] == "target-B"


def test_cli_online_over_a_bag(stream, tmp_path, capsys):
    _, bag, topics, ckpt = stream
    args = [
        "online", str(bag), "--checkpoint", str(ckpt), "--out", str(tmp_path / "out"),
        "--pose-topic", topics.pose_topic, "--size", "80x60", "--voxel-size", "0.1",
        "--labels", "pseudo", "--train-every", "4", "--round-steps", "1", "--min-keyframes", "2",
        "--keyframe-every", "2", "--batch-size", "2", "--device", "cpu", "--max-frames", "8",
    ]  # fmt: skip
    assert main(args) == 0
    status = json.loads((tmp_path / "out" / "online.json").read_text())["status"]
    assert status["frames_in"] == 8 and status["rounds_done"] >= 1 and status["miou"] is None
    assert set(load_checkpoint(tmp_path / "out" / "model.pt").bn_domains) == {"online"}
    assert main([*args[:1], str(tmp_path / "missing.bag"), *args[2:]]) == 2
    assert "missing.bag: bag not found" in capsys.readouterr().err
    (tmp_path / "photos").mkdir()
    assert main([*args[:1], str(tmp_path / "photos"), *args[2:]]) == 2
    assert "photos: neither a scene folder (no color/) nor a ROS 2 bag" in capsys.readouterr().err
    assert main([*args, "--max-frames", "-3", "--out", str(tmp_path / "neg")]) == 2
    assert "--max-frames must be >= 1, got -3" in capsys.readouterr().err
    assert main([*args, "--batch-size", "1", "--out", str(tmp_path / "one")]) == 2
    assert "--batch-size 1, --min-keyframes 2: a round trains on batches of 2" in (
        capsys.readouterr().err
    )
    assert not (tmp_path / "neg").exists() and not (tmp_path / "one").exists()


def test_bad_periods_are_clear_errors():
    from mapsam.errors import InputError

    model = build_model("mobilenet_v3_large", pretrained=False)
    with pytest.raises(InputError, match="keyframe_every 0: must be >= 1"):
        OnlineLoop(model, None, loop_config(keyframe_every=0))
    with pytest.raises(InputError, match=r"stats share 1\.5: need one of blend, domain"):
        OnlineLoop(model, None, loop_config(bn="blend", stats_share=1.5))


def test_the_trainer_takes_the_optimizer_it_is_told(stream):
    from mapsam.adaptation.online import Trainer

    model = build_model("mobilenet_v3_large", pretrained=False)
    for name, kind in (("adam", torch.optim.Adam), ("sgd", torch.optim.SGD)):
        cfg = loop_config(train=TrainConfig(optimizer=name, batch_size=2, lr=1e-4, device="cpu"))
        assert type(Trainer(model, cfg, torch.device("cpu")).optimizer) is kind
