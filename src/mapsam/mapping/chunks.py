"""Splitting vectorised work into cache-sized chunks (run on one thread: mapsam.device).

On this kind of CPU a torch pass over 16k floats costs ~0.3 ns per element, over 1M floats
~1.8 ns: a chunk's temporaries must stay in the core's cache. Chunks of 16k elements keep them
there while the per-operation overhead (a few microseconds) stays small. Splitting such small
operations across cores (torch's intra-op threads) gains little, and when other processes
share the cores its spinning threads make each operation many times slower, so map work runs
its operations on one thread (leaving the other cores to e.g. the segmentation network);
Python threads do not help either, as the per-operation overhead holds the GIL. A GPU wants
the opposite, few large launches: on CUDA a chunk is everything.
"""

from __future__ import annotations

from collections.abc import Iterator

import torch

CHUNK = 32768
"""Elements per chunk on the CPU."""


def chunk_length(device: torch.device) -> int:
    return 1 << 30 if device.type == "cuda" else CHUNK


def chunks(n: int, length: int) -> Iterator[slice]:
    """Consecutive slices covering ``range(n)``, each at most ``length`` long."""
    for start in range(0, n, length):
        yield slice(start, min(n, start + length))
