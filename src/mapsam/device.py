"""Choosing where tensors live (CUDA when present, never assumed) and how many CPU threads
small operations get."""

from __future__ import annotations

import contextlib
import functools
import random
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import numpy as np
import torch

from mapsam.config import check_device_name
from mapsam.errors import InputError

F = TypeVar("F", bound=Callable[..., Any])


def pick_device(name: str = "auto") -> torch.device:
    """'auto' -> cuda if available else cpu; 'cpu', 'cuda', 'cuda:1' are taken as given."""
    check_device_name(name)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {name!r}: CUDA is not available on this machine")
    return device


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python, numpy and torch; return a numpy Generator for code that takes one."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """torch CPU operations run on the calling thread inside (restored on exit).

    For many small operations: splitting them across cores gains little, and on a machine whose
    cores are shared (or are hyperthreads of one core) the waiting threads' spinning makes each
    one several times slower (SAM's prompt decoder: 138 ms for one prompt on 2 threads, 43 ms
    on one; mapping's per-block passes likewise)."""
    threads = torch.get_num_threads()
    if threads > 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if threads > 1:
            torch.set_num_threads(threads)


def one_thread(fn: F) -> F:
    """Decorator: run ``fn`` inside :func:`single_threaded`."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with single_threaded():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
