"""The replay pool, its 1:1 mixing and batch norm routed by each frame's own domain."""

from __future__ import annotations

import pytest
import torch

from mapsam.adaptation.config import ReplayConfig
from mapsam.adaptation.replay import mixed_plan, replay_pool, spread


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
