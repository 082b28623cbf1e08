"""SAM2 backend PLUMBING ONLY, with a randomly initialised tiny model (no SAM2 weights exist here).

These tests show that configs and checkpoints load, embeddings round-trip through the cache and
every prompt kind decodes to one mask per prompt at the right size. The masks of a random model
mean nothing, so nothing here measures quality.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import sam2
import torch
from omegaconf import OmegaConf

from mapsam.errors import InputError
from mapsam.refinement import EmbeddingCache, Prompt, RefineConfig, prepare_frame, refine
from mapsam.refinement.sam2_backend import Sam2Segmenter
from mapsam.testing.degrade import blocky
from mapsam.testing.shapes import render_shapes

# sam2's own code calls torch.jit.script, which torch now warns about
pytestmark = pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:FutureWarning")


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory) -> str:
    """SAM2.1 hiera-t's config shrunk to a few hundred thousand random parameters."""
    base = os.path.join(os.path.dirname(sam2.__file__), "configs/sam2.1/sam2.1_hiera_t.yaml")
    cfg = OmegaConf.load(base)
    m = cfg.model
    m.image_encoder.trunk.update(embed_dim=8, num_heads=1, stages=[1, 1, 1, 1])
    m.image_encoder.trunk.global_att_blocks = []
    m.image_encoder.neck.backbone_channel_list = [64, 32, 16, 8]
    m.image_encoder.neck.d_model = 32
    m.image_encoder.neck.position_encoding.num_pos_feats = 32
    m.memory_attention.update(num_layers=1, d_model=32)
    layer = m.memory_attention.layer
    layer.update(d_model=32, dim_feedforward=32)
    layer.self_attention.embedding_dim = 32
    layer.cross_attention.update(embedding_dim=32, kv_in_dim=16)
    m.memory_encoder.update(out_dim=16)
    m.memory_encoder.fuser.layer.dim = 32
    m.memory_encoder.position_encoding.num_pos_feats = 16
    path = tmp_path_factory.mktemp("sam2") / "tiny.yaml"
    OmegaConf.save(cfg, path)
    return str(path)


@pytest.fixture(scope="module")
def tiny_random(tiny_config) -> Sam2Segmenter:
    return Sam2Segmenter(tiny_config, None, device="cpu", random_weights=True)


def test_sam2_plumbing_with_random_tiny_model(tiny_random, tmp_path):
    rgb, gt = render_shapes((64, 48), seed=0)
    predictor = prepare_frame(tiny_random, rgb, cache=EmbeddingCache(directory=tmp_path))
    prompts = [
        Prompt(point=(20, 30), box=(10, 20, 40, 46)),
        Prompt(box=(0, 0, 63, 20)),
        Prompt(point=(50, 10)),
        Prompt(point=(5, 5), box=(1, 1, 9, 9)),
    ]
    batch = predictor.predict(prompts)
    assert batch.masks.shape == (4, 48, 64) and batch.masks.dtype == bool
    assert np.isfinite(batch.scores).all()
    # the embedding comes back from disk and decodes identically
    again = prepare_frame(tiny_random, rgb, cache=EmbeddingCache(directory=tmp_path))
    assert again.encoder_seconds == 0
    np.testing.assert_array_equal(again.predict(prompts).masks, batch.masks)
    pseudo = blocky(gt, 8)
    for cfg in (RefineConfig(), RefineConfig(strategy="grid", grid_spacing=16)):
        result = refine(predictor, pseudo, cfg)
        assert result.labels.shape == pseudo.shape and result.labels.dtype == np.uint8


def test_sam2_checkpoint_loading_with_random_tiny_model(tiny_config, tiny_random, tmp_path):
    ckpt = tmp_path / "tiny.pt"
    torch.save({"model": tiny_random._predictor.model.state_dict()}, ckpt)
    loaded = Sam2Segmenter(tiny_config, ckpt, device="cpu", seed=1)  # other init, same weights
    rgb, _ = render_shapes((64, 48), seed=1)
    a, b = tiny_random.embed(rgb), loaded.embed(rgb)
    np.testing.assert_allclose(a.arrays["image_embed"], b.arrays["image_embed"], atol=1e-6)
    assert loaded.model_id != tiny_random.model_id
    with pytest.raises(InputError, match="checkpoint is needed"):
        Sam2Segmenter(tiny_config, None, device="cpu")
    with pytest.raises(InputError, match="not found"):
        Sam2Segmenter(tiny_config, tmp_path / "missing.pt", device="cpu")
    wrong = tmp_path / "wrong.pt"
    torch.save({"model": {"no_such.weight": torch.zeros(1)}}, wrong)
    with pytest.raises(InputError, match="does not match"):
        Sam2Segmenter(tiny_config, wrong, device="cpu")
    with pytest.raises(InputError, match="cannot load"):
        Sam2Segmenter("configs/no/such.yaml", ckpt, device="cpu")
