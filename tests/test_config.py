import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from mapsam.config import add_arguments, from_args, option, to_dict


@dataclass
class Inner:
    voxel: float = option(0.05, "voxel size in metres")
    mode: Literal["calc", "grid"] = option("calc", "prompting")


@dataclass
class Outer:
    size: tuple[int, int] = option((320, 240), "working size")
    every: int = option(1, "every k-th frame")
    fp16: bool = option(False, "half precision")
    out: Path | None = option(None, "output folder")
    classes: list[int] = option([1, 2], "class ids")
    share: float | None = option(0.25, "an optional threshold")
    inner: Inner = field(default_factory=Inner)


def test_flags_defaults_and_round_trip():
    p = argparse.ArgumentParser()
    add_arguments(p, Outer)
    cfg = from_args(Outer, p.parse_args([]))
    assert cfg == Outer()
    cfg = from_args(Outer, p.parse_args(
        ["--size", "640x480", "--every", "3", "--fp16", "--voxel", "0.03", "--mode", "grid",
         "--out", "x", "--classes", "5"]))  # fmt: skip
    assert cfg.size == (640, 480) and cfg.every == 3 and cfg.fp16 and cfg.out == Path("x")
    assert cfg.inner == Inner(0.03, "grid") and cfg.classes == [5]
    record = to_dict(cfg)
    assert record["size"] == [640, 480] and record["inner"]["voxel"] == 0.03
    assert from_args(Outer, record) == cfg, "a saved run record rebuilds the same config"


def test_help_shows_defaults():
    p = argparse.ArgumentParser()
    add_arguments(p, Outer)
    text = p.format_help()
    assert "voxel size in metres (default: 0.05)" in text and "(default: 320x240)" in text


@dataclass
class Needs:
    model: Path | None = option(None, "the model", required=True)


def test_a_required_field_must_be_given_and_is_never_none():
    p = argparse.ArgumentParser()
    add_arguments(p, Needs)
    with pytest.raises(SystemExit):
        p.parse_args([])
    assert "the model (required)" in p.format_help()
    assert from_args(Needs, p.parse_args(["--model", "none"])).model == Path("none")


def test_none_turns_an_optional_setting_off():
    p = argparse.ArgumentParser()
    add_arguments(p, Outer)
    assert from_args(Outer, p.parse_args(["--share", "none"])).share is None
    assert from_args(Outer, p.parse_args(["--share", "0.5"])).share == 0.5
    assert from_args(Outer, p.parse_args([])).share == 0.25


def test_unset_flags_keep_the_base_and_given_ones_override_it():
    """What ``mapsam adapt`` builds on: a recipe is a whole config, and only the flags given
    change it, even to the plain default's value."""
    base = Outer(every=5, fp16=True, inner=Inner(0.02, "grid"))
    p = argparse.ArgumentParser()
    add_arguments(p, Outer, unset="unless the base sets another")
    assert "(default: 1, unless the base sets another)" in " ".join(p.format_help().split())
    assert from_args(Outer, p.parse_args([]), base=base) == base
    cfg = from_args(Outer, p.parse_args(["--every", "1", "--no-fp16", "--voxel", "0.05"]), base)
    assert (cfg.every, cfg.fp16, cfg.inner) == (1, False, Inner(0.05, "grid"))
