"""Every command's flags and defaults come from the config dataclasses: one source for each."""

from __future__ import annotations

import argparse
import dataclasses
import sys

import pytest

from mapsam.camera import format_size
from mapsam.cli import COMMANDS, build_parser, main
from mapsam.cli.bench import BENCHES
from mapsam.config import UNSET, _walk
from mapsam.mapping.config import scene_map_config


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


@pytest.fixture(scope="module")
def commands() -> dict[str, argparse.ArgumentParser]:
    return subcommands(build_parser("*"))


def config_classes() -> dict[str, type]:
    """Every config dataclass of mapsam (all of them are imported once every command is)."""
    found = {}
    for name, module in list(sys.modules.items()):
        if name.split(".")[0] != "mapsam":
            continue
        for value in vars(module).values():
            if isinstance(value, type) and dataclasses.is_dataclass(value):
                found[value.__name__] = value
    return found


def leaf_defaults(classes: dict[str, type]) -> dict[str, set]:
    """Field name -> the defaults the dataclasses that declare it give it."""
    out: dict[str, set] = {}
    for cls in classes.values():
        if not any("help" in f.metadata for f in dataclasses.fields(cls)):
            continue  # plain data, not a config
        cfg = cls()
        for f in dataclasses.fields(cls):
            value = getattr(cfg, f.name)
            if not dataclasses.is_dataclass(value) and "help" in f.metadata:
                out.setdefault(f.name, set()).add(repr(value))
    return out


OTHER_MEANING = {
    ("generate", "workers"),  # rendering processes, not TrainConfig's data loader processes
    ("map", "labels"),  # gt | none | DIR, not the training label source
    ("render", "depth"),  # a switch, not an importer's depth file pattern
    ("import-bag", "size"),  # 'native' by default: a written scene, not a working size
}
"""Hand-written flags that share a config field's name but not its meaning."""
BASES = {("map", "MapConfig"): scene_map_config()}
"""Commands whose config group takes its defaults from an instance rather than the class."""


def check_config_groups(name: str, parser: argparse.ArgumentParser, classes: dict) -> set[str]:
    """Assert that every flag mapsam.config.add_arguments made defaults to its field and says
    so; returns their dests."""
    in_groups = set()
    for group in parser._action_groups:
        cls = classes.get(group.title)
        if cls is None:
            continue
        base = BASES.get((name, group.title)) or cls()
        expected = {f.name: default for f, _, default in _walk(base)}
        for action in group._group_actions:
            in_groups.add(action.dest)
            default = expected[action.dest]
            if action.default is UNSET:  # the value comes from a base picked at run time
                shown = format_size(default) if isinstance(default, tuple) else default
                assert f"(default: {shown}, " in action.help, (name, action.dest)
                continue
            assert action.default == default, (name, action.dest)
            told = "(required)" if action.required else "(default: "
            assert told in action.help, (name, action.dest)
    return in_groups


def test_every_command_shows_the_defaults_of_its_configs(commands):
    assert set(commands) == set(COMMANDS)
    classes = config_classes()
    declared = leaf_defaults(classes)
    checked = 0
    mismatched = []
    for name, parser in commands.items():
        in_groups = check_config_groups(name, parser, classes)
        checked += len(in_groups)
        for action in parser._actions:
            if action.dest in in_groups or action.dest not in declared or not action.option_strings:
                continue
            # a hand-written flag named like a config field must default as that field does
            if (name, action.dest) in OTHER_MEANING:
                continue
            if repr(action.default) not in declared[action.dest]:
                mismatched.append((name, action.dest, action.default))
    assert mismatched == [], mismatched
    assert checked > 300


def test_every_bench_shows_the_defaults_of_its_configs(commands):
    # only the config groups: a bench's own flags size its workload (fewer frames, fixed
    # sizes, the CPU), unlike the stage's settings on purpose
    benches = subcommands(commands["bench"])
    assert set(benches) == set(BENCHES)
    classes = config_classes()
    checked = sum(len(check_config_groups(name, p, classes)) for name, p in benches.items())
    assert checked > 50  # bench online takes every online setting


@pytest.mark.parametrize("stage", BENCHES)
def test_every_bench_shows_its_help(stage, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["bench", stage, "--help"])
    assert exit_.value.code == 0
    assert capsys.readouterr().out.startswith(f"usage: mapsam bench {stage} ")


def test_stage_flags_are_config_fields(commands):
    """The flags that were hand-written once come from their configs' fields now."""
    classes = config_classes()
    stage = {"every", "device", "map_threads"}
    wanted = {
        "info": {"every"},
        "segment": {"every"},
        "evaluate": {"every"},
        "map": stage,
        "render": stage,
        "online": {"checkpoint", "bn_domain"},
        "adapt": {"size", "label_map"},
    }
    for name, dests in wanted.items():
        groups = [g for g in commands[name]._action_groups if g.title in classes]
        assert dests <= {a.dest for g in groups for a in g._group_actions}, name
    checkpoint = next(a for a in commands["online"]._actions if a.dest == "checkpoint")
    assert checkpoint.required


def test_the_voxel_flag_is_spelled_alike_everywhere(commands):
    for name in ("map", "run", "online"):
        flags = {s for a in commands[name]._actions for s in a.option_strings}
        assert {"--voxel", "--voxel-size"} <= flags, name
    args = commands["run"].parse_args(["s", "--out", "o", "--voxel", "0.03"])
    assert args.voxel_size == 0.03


def test_online_offers_only_what_its_trainer_uses(commands):
    flags = {s for a in commands["online"]._actions for s in a.option_strings}
    assert "--optimizer" in flags and not {"--poly-power", "--warmup-steps", "--epochs"} & flags


def test_segment_batch_size_is_the_run_default(commands):
    from mapsam.segmentation.config import NetworkConfig

    for name in ("segment", "evaluate", "run"):
        action = next(a for a in commands[name]._actions if a.dest == "batch_size")
        assert action.default == NetworkConfig().batch_size == 8, name
