"""Batch-norm statistics settled on a domain's frames: a share of the way from the model's own."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from mapsam.errors import InputError
from mapsam.segmentation.bn_domains import settle_statistics


def _net() -> nn.Sequential:
    torch.manual_seed(0)
    return nn.Sequential(nn.Conv2d(3, 4, 3), nn.Dropout(0.5), nn.BatchNorm2d(4))


def _batch_moments(net: nn.Sequential, batches: list[torch.Tensor]) -> tuple:
    """What AdaBN estimates: the mean over batches of each batch's mean and unbiased variance,
    of the features batch norm sees without dropout."""
    with torch.no_grad():
        feats = [net[0](x) for x in batches]
    mean = torch.stack([f.mean((0, 2, 3)) for f in feats]).mean(0)
    var = torch.stack([f.transpose(0, 1).flatten(1).var(1) for f in feats]).mean(0)
    return mean, var


def test_statistics_move_the_share_of_the_way_and_modes_are_kept():
    batches = [torch.randn(2, 3, 8, 8) * 3 + 1 for _ in range(3)]
    net = _net()
    bn = net[2]
    bn.running_mean.fill_(0.5)
    bn.running_var.fill_(2.0)
    bn.num_batches_tracked.fill_(7)
    net.train()
    net[1].eval()
    own_mean, own_var = bn.running_mean.clone(), bn.running_var.clone()

    settle_statistics(net, batches, 0.0)
    assert torch.equal(bn.running_mean, own_mean) and torch.equal(bn.running_var, own_var)

    mean, var = _batch_moments(net, batches)
    settle_statistics(net, batches, 1.0)
    assert torch.allclose(bn.running_mean, mean, atol=1e-5), "dropout off, every batch alike"
    assert torch.allclose(bn.running_var, var, atol=1e-4)

    net[2].running_mean.copy_(own_mean)
    net[2].running_var.copy_(own_var)
    settle_statistics(net, batches, 0.25)
    assert torch.allclose(bn.running_mean, own_mean + 0.25 * (mean - own_mean), atol=1e-5)
    assert torch.allclose(bn.running_var, own_var + 0.25 * (var - own_var), atol=1e-4)
    assert bn.momentum == 0.1 and int(bn.num_batches_tracked) == 7, "bookkeeping restored"
    assert net.training and bn.training and not net[1].training, "each module's mode restored"
    # No frames: a clear error, and the statistics left as they were.
    kept = bn.running_mean.clone(), bn.running_var.clone()
    with pytest.raises(InputError, match="no frames to estimate"):
        settle_statistics(net, [], 0.5)
    assert torch.equal(bn.running_mean, kept[0]) and torch.equal(bn.running_var, kept[1])
    assert bn.momentum == 0.1 and net.training and not net[1].training
