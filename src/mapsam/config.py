"""Dataclass configs as the single source of truth for defaults, the CLI and the run record.

A stage declares its settings once, as a dataclass whose fields carry help text
(:func:`option`); :func:`add_arguments` turns it into command-line flags, :func:`from_args`
back into the dataclass, and :func:`to_dict` into the JSON saved beside every output.
Nested dataclass fields are flattened into one flag namespace: fields of the same name in
different configs (e.g. ``device``) share one flag and so one value.
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from mapsam.camera import format_size, parse_size
from mapsam.errors import InputError

C = TypeVar("C")


def option(
    default: Any,
    help: str,
    choices: tuple | None = None,
    aliases: tuple[str, ...] = (),
    required: bool = False,
    **kw: Any,
) -> Any:
    """A dataclass field with CLI help (and optional choices and other spellings of its flag,
    e.g. ``aliases=("--voxel",)``, so that every command accepts the same words). A
    ``required`` flag must be given on the command line and cannot be turned off with 'none';
    ``default`` then stands only for configs built in code or read from a record."""
    meta = {"help": help, "choices": choices, "aliases": aliases, "required": required}
    if isinstance(default, list | dict):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta, **kw)


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _parser_for(tp: Any) -> Any:
    if tp == tuple[int, int]:
        return parse_size
    if typing.get_origin(tp) is typing.Literal:
        return type(typing.get_args(tp)[0])
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        words = [a for a in typing.get_args(tp) if typing.get_origin(a) is typing.Literal]
        rest = [a for a in typing.get_args(tp) if a not in words]
        if words and len(rest) == 1:
            return _or_words(_parser_for(rest[0]), [w for a in words for w in typing.get_args(a)])
    return tp


def _or_words(parse: Any, words: list[str]) -> Any:
    """``parse``, but each of ``words`` passes as itself: a number or a word such as 'auto'
    (a field typed ``float | Literal["auto"]``)."""

    def parse_or_word(text: str) -> Any:
        word = text.strip().lower()
        return word if word in words else parse(text)

    # argparse's error message: "invalid float or 'auto' value: 'x'"
    parse_or_word.__name__ = " or ".join([getattr(parse, "__name__", "value"), *map(repr, words)])
    return parse_or_word


def _or_none(parse: Any) -> Any:
    """``parse``, but the word 'none' gives None (turns an optional setting off)."""

    def parse_or_none(text: str) -> Any:
        return None if text.strip().lower() == "none" else parse(text)

    parse_or_none.__name__ = getattr(parse, "__name__", "value")  # argparse's error messages
    return parse_or_none


def _walk(cfg: Any) -> typing.Iterator[tuple[dataclasses.Field, Any, Any]]:
    """(field, type, default) of every leaf field; defaults come from the instance ``cfg``,
    so a parent that builds a nested config with other defaults shows those."""
    hints = typing.get_type_hints(type(cfg))
    for f in dataclasses.fields(cfg):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            yield from _walk(getattr(cfg, f.name))
        else:
            yield f, tp, getattr(cfg, f.name)


class _Unset:
    def __repr__(self) -> str:
        return "UNSET"


UNSET = _Unset()
"""The parsed value of a flag that was not given, under ``add_arguments(..., unset=True)``:
:func:`from_args` then keeps its base's value (a recipe's, say) instead of the flag's default."""


def add_arguments(
    parser: argparse.ArgumentParser,
    cls: type,
    skip: tuple[str, ...] = (),
    base: Any = None,
    unset: str | None = None,
) -> None:
    """Add a ``--flag`` for every (nested) field of ``cls`` except those in ``skip``; defaults
    are ``base``'s (an instance of ``cls``), else ``cls()``'s. With ``unset`` (words the help
    adds after each default) a flag not given parses to :data:`UNSET`, so that
    :func:`from_args` can tell a given value from a default one."""
    group = parser.add_argument_group(cls.__name__)
    seen = set(skip)
    for f, tp, default in _walk(base if base is not None else cls()):
        if f.name in seen:
            continue
        seen.add(f.name)
        flags = ("--" + f.name.replace("_", "-"), *f.metadata.get("aliases", ()))
        inner, optional = _unwrap_optional(tp)
        required = f.metadata.get("required", False)
        shown = format_size(default) if inner == tuple[int, int] and default else default
        told = "required" if required else f"default: {shown}{f', {unset}' if unset else ''}"
        help_text = f"{f.metadata.get('help', '')} ({told})"
        choices = f.metadata.get("choices")
        if typing.get_origin(inner) is typing.Literal:
            choices = typing.get_args(inner)
        if inner is bool:
            group.add_argument(
                *flags,
                dest=f.name,
                action=argparse.BooleanOptionalAction,
                required=required,
                default=UNSET if unset else default,
                help=help_text,
            )
        elif typing.get_origin(inner) is list:
            elem = typing.get_args(inner)[0]
            group.add_argument(
                *flags,
                dest=f.name,
                type=_parser_for(elem),
                nargs="*",
                required=required,
                default=UNSET if unset else default,
                help=help_text,
            )
        else:
            parse = _parser_for(inner)
            group.add_argument(
                *flags,
                dest=f.name,
                type=_or_none(parse) if optional and not (choices or required) else parse,
                default=UNSET if unset else default,
                choices=choices,
                required=required,
                help=help_text,
            )


def from_args(cls: type[C], ns: argparse.Namespace | dict[str, Any], base: C | None = None) -> C:
    """Build ``cls`` (and its nested configs) from parsed flags or a dict saved by to_dict.

    Keys that are missing or :data:`UNSET` keep the default (of ``base``, else of ``cls()``),
    so adding a field never breaks an old run record.
    """
    values = vars(ns) if isinstance(ns, argparse.Namespace) else ns
    base = base if base is not None else cls()
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            nested = values.get(f.name) if isinstance(values.get(f.name), dict) else values
            kwargs[f.name] = from_args(tp, nested, getattr(base, f.name))
        elif f.name in values and values[f.name] is not UNSET:
            value = values[f.name]
            inner, _ = _unwrap_optional(tp)
            if value is not None and inner == tuple[int, int]:
                value = parse_size(value if isinstance(value, str) else tuple(value))
            elif value is not None and inner is Path:
                value = Path(value)
            kwargs[f.name] = value
    return dataclasses.replace(base, **kwargs)


def unknown_keys(cls: type, record: dict[str, Any], prefix: str = "") -> list[str]:
    """The keys of ``record`` (a saved config, nesting kept) that name no field of ``cls``, as
    dotted paths: what :func:`from_args` would silently drop."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: hints[f.name] for f in dataclasses.fields(cls)}
    out = []
    for key, value in record.items():
        if key not in fields:
            out.append(prefix + key)
        elif dataclasses.is_dataclass(fields[key]) and isinstance(value, dict):
            out += unknown_keys(fields[key], value, f"{prefix}{key}.")
    return out


def to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-ready dict of a config (paths as strings, tuples as lists), nesting kept."""

    def convert(v: Any) -> Any:
        if isinstance(v, Path):
            return str(v)
        if isinstance(v, tuple | list):
            return [convert(x) for x in v]
        if isinstance(v, dict):
            return {k: convert(x) for k, x in v.items()}
        return v

    return {
        f.name: to_dict(getattr(cfg, f.name))
        if dataclasses.is_dataclass(getattr(cfg, f.name))
        else convert(getattr(cfg, f.name))
        for f in dataclasses.fields(cfg)
    }


DEVICE_NAME = re.compile(r"auto|cpu|cuda(:\d+)?")
DEVICE_HELP = "auto, cpu, cuda or cuda:N"
"""Help of a torch device field: the names :func:`check_device_name` accepts."""
MAX_SEED = 2**32 - 1
"""numpy's legacy seed takes 32 bits, so every larger seed would alias a smaller one."""


def check_device_name(name: str, what: str = "device") -> str:
    """``name`` unless it is not a device mapsam runs on (checked before any work starts)."""
    if not isinstance(name, str) or not DEVICE_NAME.fullmatch(name):
        raise InputError(f"{what} {name!r}: not a device; use auto, cpu, cuda or cuda:N")
    return name


def check_seed(seed: int, what: str = "seed") -> int:
    """``seed`` unless it is not an integer in 0..2**32-1 (the seeds numpy accepts)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise InputError(f"{what} {seed!r}: must be an integer in 0..{MAX_SEED}")
    return seed
