"""The embedding folder: shared by caches (and processes) on the same folder, bounded in size
with the least recently used going first, and never trusting an entry it cannot read back."""

from __future__ import annotations

import multiprocessing
import time

import numpy as np
import pytest

from mapsam.errors import InputError
from mapsam.refinement.config import SamConfig
from mapsam.refinement.embedding_cache import EMBEDDING_DIR_ENV, EmbeddingCache, open_cache
from mapsam.refinement.segmenter import ImageEmbedding, MaskBatch, PromptableSegmenter


class CountingSegmenter(PromptableSegmenter):
    """Embeds an image as 64 KB of numbers derived from its pixels, counting encoder calls."""

    model_id = "counting"

    def __init__(self) -> None:
        self.calls = 0

    def embed(self, rgb):
        self.calls += 1
        value = np.full((128, 128), float(rgb.sum()), np.float32)
        return ImageEmbedding(self.model_id, (rgb.shape[1], rgb.shape[0]), {"image": value})

    def predict(self, embedding, prompts):  # pragma: no cover - not decoded here
        return MaskBatch(np.zeros((0, 1, 1), bool), np.zeros(0, np.float32))


def image(k: int) -> np.ndarray:
    return np.full((8, 8, 3), k, np.uint8)


def test_a_second_cache_on_the_folder_skips_the_encoder(tmp_path):
    seg = CountingSegmenter()
    first, second = EmbeddingCache(directory=tmp_path), EmbeddingCache(directory=tmp_path)
    a, hit = first.embed(seg, image(1))
    b, hit2 = second.embed(seg, image(1))
    assert (hit, hit2, seg.calls) == (False, True, 1)
    np.testing.assert_array_equal(a.arrays["image"], b.arrays["image"])
    second.embed(seg, image(2))  # other pixels: another entry
    assert seg.calls == 2 and len(list(tmp_path.glob("*.npz"))) == 2


@pytest.mark.parametrize("damage", ["cut", "garbage", "other model"])
def test_an_entry_that_cannot_be_read_back_is_computed_again(tmp_path, damage):
    seg = CountingSegmenter()
    EmbeddingCache(directory=tmp_path).embed(seg, image(3))
    (entry,) = tmp_path.glob("*.npz")
    if damage == "cut":
        entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 2])
    elif damage == "garbage":
        entry.write_bytes(b"not an npz at all")
    else:
        arrays = {"image": np.zeros((128, 128), np.float32)}
        with open(entry, "wb") as f:  # a well-formed entry of another model under this key
            np.savez(f, **arrays, __meta__=np.array(["another", "8", "8"]))
    cache = EmbeddingCache(directory=tmp_path)
    again, hit = cache.embed(seg, image(3))
    assert not hit and seg.calls == 2 and cache.corrupt == 1
    assert float(again.arrays["image"][0, 0]) == image(3).sum()
    assert EmbeddingCache(directory=tmp_path).embed(seg, image(3))[1]  # rewritten, whole


def test_the_folder_stays_under_its_bound_and_keeps_what_was_used_last(tmp_path):
    seg = CountingSegmenter()
    entry_bytes = 128 * 128 * 4 + 1000
    cache = EmbeddingCache(directory=tmp_path, max_bytes=3 * entry_bytes)
    for k in range(3):
        cache.embed(seg, image(k))
        time.sleep(0.02)  # distinct modification times
    EmbeddingCache(directory=tmp_path).embed(seg, image(0))  # used again: now the most recent
    time.sleep(0.02)
    cache.embed(seg, image(3))
    sizes = [p.stat().st_size for p in tmp_path.glob("*.npz")]
    assert sum(sizes) <= 3 * entry_bytes and cache.evicted == 1
    fresh = EmbeddingCache(directory=tmp_path)
    assert fresh.embed(seg, image(0))[1] and fresh.embed(seg, image(3))[1]
    assert not fresh.embed(seg, image(1))[1]  # the least recently used went


def fill(folder: str, start: int) -> None:
    seg = CountingSegmenter()
    cache = EmbeddingCache(directory=folder, max_bytes=6 * (128 * 128 * 4 + 1000))
    for k in range(start, start + 20):
        cache.embed(seg, image(k % 25))


def test_two_processes_share_one_bounded_folder(tmp_path):
    ctx = multiprocessing.get_context("spawn")
    workers = [ctx.Process(target=fill, args=(str(tmp_path), s)) for s in (0, 5)]
    for w in workers:
        w.start()
    for w in workers:
        w.join(60)
    assert [w.exitcode for w in workers] == [0, 0]
    entries = list(tmp_path.glob("*.npz"))
    assert 0 < len(entries) <= 6 and not list(tmp_path.glob(".mapsam-tmp*"))
    cache = EmbeddingCache(directory=tmp_path)
    for entry in entries:  # every entry left reads back whole
        assert cache.get(entry.stem) is not None
    assert cache.corrupt == 0


def test_the_setting_names_the_folder(tmp_path, monkeypatch):
    monkeypatch.setenv(EMBEDDING_DIR_ENV, str(tmp_path / "auto"))
    assert open_cache("auto", 1.0).directory == tmp_path / "auto"
    assert open_cache("none", 1.0).directory is None
    mine = open_cache(str(tmp_path / "mine"), 0.5)
    assert mine.directory == tmp_path / "mine" and mine.max_bytes == 500_000_000
    with pytest.raises(InputError, match="embedding_cache_gb must be > 0"):
        SamConfig(embedding_cache_gb=0).validate()
