"""Command-line options derived from the configuration dataclasses.

Every field of a config dataclass becomes one `--flag` (its name with dashes, or the `flag`
of its `lga.config.opt` metadata) carrying the field's help text and default; `Literal`
fields get their choices, `bool` fields a `--x / --no-x` pair, tuples a comma-separated list,
nested dataclasses (TrainConfig.model) their own fields. Nothing is set unless given, so a
preset's defaults stay in force for what the user leaves out (`apply`).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from collections.abc import Callable
from typing import Any, Literal, TypeVar

from lga.config import Range
from lga.errors import InputError

T = TypeVar("T")

MAX_LIST = 1000  # values of one comma-separated option


def in_range(flag: str, value: float, bounds: Range | None) -> None:
    """Raise argparse's error for a value outside the field's range (lga.config.Range), so a
    value that would crash or exhaust memory later never starts a run.
    """
    problem = "" if bounds is None else bounds.problem(value)
    if problem:
        raise argparse.ArgumentTypeError(f"{flag} {problem}, got {value:g}")


def flag_of(f: dataclasses.Field) -> str:
    """The command-line flag of a config field: `--` and its metadata's `flag` or its name, with
    dashes for underscores.

    Args:
        f: a field of a config dataclass (lga.config.opt sets its metadata).

    Returns:
        The flag, e.g. "--steps-per-iteration".
    """
    return "--" + (f.metadata.get("flag") or f.name).replace("_", "-")


def _number(kind: type, flag: str, bounds: Range | None = None) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} must be {'an integer' if kind is int else 'a number'}, "
                                             f"got {text[:40]!r}") from None
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{flag} must be a finite number, got {text!r}")
        in_range(flag, value, bounds)
        return value
    return parse


class _NoneGiven:
    """An optional field set to none on the command line (None in the namespace means not given)."""

    def __repr__(self) -> str:
        return "none"


NONE = _NoneGiven()


def _optional(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    def parse_or_none(text: str) -> Any:
        return NONE if text.lower() == "none" else parse(text)
    return parse_or_none


def _listed(parse: Callable[[str], Any], choices: tuple[Any, ...] | None, flag: str) -> Callable[[str], Any]:
    def parse_list(text: str) -> tuple[Any, ...]:
        parts = [v.strip() for v in text.split(",")]
        if not any(parts):
            raise argparse.ArgumentTypeError(f"{flag}: give at least one value, comma-separated")
        if not all(parts):
            raise argparse.ArgumentTypeError(f"{flag} {text[:60]!r}: an empty value between commas; give "
                                             "values separated by single commas, e.g. 100,500")
        values = tuple(parse(v) for v in parts)
        if len(values) > MAX_LIST:
            raise argparse.ArgumentTypeError(f"{flag}: at most {MAX_LIST} values, got {len(values)}")
        twice = sorted({str(v) for v in values if values.count(v) > 1})
        if twice:
            raise argparse.ArgumentTypeError(f"{flag}: {', '.join(twice)} given more than once")
        bad = [v for v in values if choices is not None and v not in choices]
        if bad and choices is not None:
            raise argparse.ArgumentTypeError(f"{flag}: unknown {', '.join(map(str, bad))}; choose from "
                                             f"{', '.join(map(str, choices))}")
        return values
    return parse_list


def _scalar(kind: Any, flag: str,
            bounds: Range | None = None) -> tuple[Callable[[str], Any], tuple[Any, ...] | None]:
    """(parser, choices) of a scalar annotation: int, float, str or a Literal of them; numbers
    are checked against the field's range.
    """
    if typing.get_origin(kind) is Literal:
        return str, typing.get_args(kind)
    if kind in (int, float):
        return _number(kind, flag, bounds), None
    return str, None


def _show(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    return "none" if value is None else str(value)


def add_fields(parser: argparse.ArgumentParser | argparse._ArgumentGroup, cls: type,
               defaults: Any = None, skip: tuple[str, ...] = (), prefix: str = "",
               also: tuple[str, Any] | None = None) -> None:
    """Add one option per field of dataclass `cls` (nested dataclasses flattened).

    `defaults` is the instance whose values the help shows (e.g. a preset's config), and
    `also` a (label, instance) whose differing values the help names too (another preset).
    Options not given on the command line are left unset (None) in the parsed namespace.

    Args:
        parser: the parser or argument group the options go to.
        cls: the config dataclass.
        defaults: an instance of `cls` whose values the help shows; None: `cls()`.
        skip: field names (at any nesting level) to leave out.
        prefix: prepended to each option's dest; nested fields get "<field>." (dest
            "model.hidden"), which `given` reads back.
        also: (label, instance of `cls`) whose values, where they differ from `defaults`, the
            help names as "(label: value)".
    """
    defaults = defaults if defaults is not None else cls()
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        kind, default = hints[f.name], getattr(defaults, f.name)
        other = None if also is None else (also[0], getattr(also[1], f.name))
        dest = f"{prefix}{f.name}"
        if isinstance(kind, type) and dataclasses.is_dataclass(kind):
            add_fields(parser, kind, default, skip, f"{dest}.", None if other is None else other)
            continue
        flag, text = flag_of(f), f.metadata.get("help", "")
        if other is not None and other[1] != default:
            text = f"{text} ({other[0]}: {_show(other[1])})"
        if kind is bool:
            parser.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=None,
                                help=f"{text} (default: {_show(default)})")
            continue
        args = typing.get_args(kind)
        optional = isinstance(kind, types.UnionType) and type(None) in args
        if optional:
            kind = next(a for a in args if a is not type(None))
        if typing.get_origin(kind) is tuple:
            parse, choices = _scalar(typing.get_args(kind)[0], flag, f.metadata.get("bounds"))
            parser.add_argument(flag, dest=dest, type=_listed(parse, choices, flag), default=None,
                                metavar="A,B,...",
                                help=f"{text}, comma-separated (default: {_show(default)})")
            continue
        parse, choices = _scalar(kind, flag, f.metadata.get("bounds"))
        parser.add_argument(flag, dest=dest, type=_optional(parse) if optional else parse, default=None,
                            choices=choices, metavar=None if choices else f.name.upper(),
                            help=f"{text} (default: {_show(default)})")


def given(args: argparse.Namespace, cls: type, skip: tuple[str, ...] = (),
          prefix: str = "") -> dict[str, Any]:
    """The fields of `cls` the user set on the command line, nested ones as dicts.

    Args:
        args: the namespace parsed from options made by `add_fields`.
        cls: the same config dataclass.
        skip: the same field names left out.
        prefix: the same dest prefix.

    Returns:
        {field: value} of the options given (not None; an optional field given as "none" is
        None), a nested dataclass's as a dict of its own given fields, absent when none was
        given; ready for `apply`.
    """
    out: dict[str, Any] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        dest = f"{prefix}{f.name}"
        kind = hints[f.name]
        if isinstance(kind, type) and dataclasses.is_dataclass(kind):
            sub = given(args, kind, skip, prefix=f"{dest}.")
            if sub:
                out[f.name] = sub
        elif getattr(args, dest, None) is not None:
            value = getattr(args, dest)
            out[f.name] = None if value is NONE else value
    return out


def apply(base: T, changes: dict[str, Any]) -> T:
    """`base` with `changes` (from `given`) applied; an invalid value is an InputError.

    Args:
        base: a config dataclass instance; it is not changed.
        changes: {field: value}, a dict value for a nested dataclass field applied to it in turn.

    Returns:
        A new instance of base's class (its __post_init__ checks run again).

    Raises:
        InputError: an unknown field, or a value the dataclass refuses.
    """
    values = {}
    for name, value in changes.items():
        if isinstance(value, dict) and dataclasses.is_dataclass(getattr(base, name)):
            value = apply(getattr(base, name), value)
        values[name] = value
    try:
        return dataclasses.replace(base, **values)  # type: ignore[type-var]
    except (TypeError, ValueError) as e:
        raise InputError(str(e)) from None
