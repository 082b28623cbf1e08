"""Errors of writing name the file, why, and what to do (a read-only disk is not a full one)."""

from __future__ import annotations

import errno

import pytest

from mapsam.errors import InputError
from mapsam.io import make_dirs, output_error


def test_a_read_only_file_system_says_so_not_free_space(tmp_path):
    e = output_error(tmp_path / "a.png", OSError(errno.EROFS, "Read-only file system"))
    assert "a.png: could not be written (Read-only file system)" in str(e)
    assert "the file system is read-only: write to another --out" in str(e)
    assert "free space" not in str(e)
    full = output_error(tmp_path / "a.png", OSError(errno.ENOSPC, "No space left on device"))
    assert "free space and run the command again, it resumes" in str(full)


def test_a_dangling_symbolic_link_is_named(tmp_path):
    (tmp_path / "out").symlink_to(tmp_path / "gone")
    with pytest.raises(InputError, match=r"out is a symbolic link to .*gone, which does not exist"):
        make_dirs(tmp_path / "out" / "run")


def test_a_checkpoint_torch_cannot_write_is_named(tmp_path, monkeypatch):
    import torch

    from mapsam.segmentation import checkpoint

    def full(obj, f):
        raise RuntimeError("[enforce fail at inline_container.cc:778] . PytorchStreamWriter failed")

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(InputError, match=r"model\.pt: could not be written .*nothing was lost"):
        checkpoint.save_checkpoint(tmp_path / "model.pt", torch.nn.Linear(1, 1), "x")
    assert list(tmp_path.iterdir()) == []
