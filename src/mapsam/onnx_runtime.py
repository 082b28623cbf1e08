"""onnxruntime sessions as every ONNX network in mapsam opens them (SAM's encoder and decoder,
a user's ONNX segmentation network): CUDA when onnxruntime has it, threads fitted to the cores
this process may use."""

from __future__ import annotations

import os
from pathlib import Path

from mapsam.errors import InputError


def available_cores() -> int:
    """Cores this process may run on (the affinity mask, not the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def open_session(model: Path | bytes, threads: int, what: Path):
    """An onnxruntime session on CUDA when onnxruntime has it, else the CPU; a file it cannot
    load is an InputError naming ``what``."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    providers = ["CPUExecutionProvider"]
    if "CUDAExecutionProvider" in ort.get_available_providers():
        providers.insert(0, "CUDAExecutionProvider")
    try:
        source = str(model) if isinstance(model, Path) else model
        session = ort.InferenceSession(source, opts, providers=providers)
    except Exception as e:  # onnxruntime raises its own exception types for corrupt files
        raise InputError(f"{what}: onnxruntime cannot load it ({e})") from None
    return session
