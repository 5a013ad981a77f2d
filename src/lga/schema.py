"""A small validator for the JSON lga reads back (dataset metadata, config.json, cell records):
bounded parsing, then the type of every known field, so a hand-edited or hostile file is one
`InputError` naming the field instead of a crash deep inside.

A schema is a Python type (`int`, `float`, `str`, `bool`; `float` takes integers, neither takes
booleans; `float` values must be finite unless `NAN_OK`), `Any`, a tuple of alternatives
(`(int, None)`), a one-element list (`[int]`: a list of those), or a dict of field -> schema
(unknown fields are allowed; a `"*"` entry types every value of a mapping).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from typing import Any, Literal

from lga.errors import InputError

MAX_DEPTH = 32  # nesting of lists and objects
NAN_OK = "float-or-nan"  # a float field that may hold NaN (e.g. accuracy of unlabelled data)


def parse_json(text: str | bytes, where: str, fix: str, nan_ok: bool = False) -> Any:
    """json.loads with Infinity (and, unless `nan_ok`, NaN) refused and nesting bounded; every
    failure is an InputError. NaN is taken where Python's json wrote it for a missing number.

    Args:
        text: the JSON document (bytes are decoded as json.loads does: UTF-8/16/32).
        where: what the text is, for the message ("config.json").
        fix: what the user should do, appended to the message.
        nan_ok: accept NaN (as math.nan); Infinity and -Infinity are refused either way.

    Returns:
        The parsed value, nested at most MAX_DEPTH lists / objects deep.

    Raises:
        InputError: invalid JSON, a refused constant, or nesting deeper than MAX_DEPTH.
    """
    def constant(name: str) -> Any:
        if nan_ok and name == "NaN":
            return math.nan
        raise ValueError(f"{name} is not a JSON number")
    try:
        value = json.loads(text, parse_constant=constant)
    except RecursionError:
        raise InputError(f"{where}: nested too deeply; {fix}") from None
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(f"{where}: not valid JSON ({_short(e)}); {fix}") from None
    check_depth(value, where, fix)
    return value


def _short(e: Exception) -> str:
    return " ".join(str(e).split())[:120]


def check_depth(value: Any, where: str, fix: str) -> None:
    """Refuse a parsed JSON value nested more than MAX_DEPTH lists / objects deep (checked
    without recursion, so any depth is safe to check).

    Args:
        value: a parsed JSON value.
        where: what the value is, for the message.
        fix: what the user should do, appended to the message.

    Raises:
        InputError: nested deeper than MAX_DEPTH.
    """
    stack = [(value, 0)]
    while stack:
        v, d = stack.pop()
        if d > MAX_DEPTH:
            raise InputError(f"{where}: nested deeper than {MAX_DEPTH} levels; {fix}")
        if isinstance(v, dict):
            stack.extend((x, d + 1) for x in v.values())
        elif isinstance(v, list):
            stack.extend((x, d + 1) for x in v)


def _name(schema: Any) -> str:
    if isinstance(schema, tuple):
        return " or ".join(_name(s) for s in schema)
    if isinstance(schema, list):
        return "a list"
    if isinstance(schema, dict):
        return "an object"
    if schema is None:
        return "null"
    if schema == NAN_OK:
        return "a number"
    return {int: "an integer", float: "a finite number", str: "a string", bool: "true or false"}.get(
        schema, str(schema))


def _fits(value: Any, schema: Any) -> bool:
    if schema is Any:
        return True
    if schema is None:
        return value is None
    if isinstance(schema, tuple):
        return any(_fits(value, s) for s in schema)
    if isinstance(schema, list):
        return isinstance(value, list)
    if isinstance(schema, dict):
        return isinstance(value, dict)
    if schema is bool:
        return isinstance(value, bool)
    if schema is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if schema in (float, NAN_OK):
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        return ok and (schema == NAN_OK or math.isfinite(value))
    if schema is str:
        return isinstance(value, str)
    raise TypeError(f"unknown schema {schema!r}")


def validate(value: Any, schema: Any, where: str, fix: str) -> None:
    """Raise an InputError naming the first field of `value` that does not fit `schema`.

    Args:
        value: a parsed JSON value.
        schema: its schema (the module docstring's forms: a type, Any, a tuple of
            alternatives, [item schema] or {field: schema, "*": every other value's}).
        where: the value's name in the message; fields extend it ("config.json.train.lr",
            "...seeds[2]").
        fix: what the user should do, appended to the message.

    Raises:
        InputError: the first value (depth first) that does not fit; fields the schema does
            not name are not checked.
        TypeError: `schema` is not one of the forms (a bug, not input).
    """
    if not _fits(value, schema):
        raise InputError(f"{where}: expected {_name(schema)}, got {_show(value)}; {fix}")
    if isinstance(schema, tuple):
        schema = next(s for s in schema if _fits(value, s))
    if isinstance(schema, list):
        for i, item in enumerate(value):
            validate(item, schema[0], f"{where}[{i}]", fix)
    elif isinstance(schema, dict):
        for key, item in value.items():
            sub = schema.get(key, schema.get("*", Any))
            validate(item, sub, f"{where}.{key}", fix)


def _show(value: Any) -> str:
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, list):
        return "a list"
    text = json.dumps(value) if not isinstance(value, float) or math.isfinite(value) else str(value)
    return text if len(text) <= 40 else text[:37] + "..."


def require(value: dict[str, Any], keys: tuple[str, ...], where: str, fix: str) -> None:
    """Refuse an object that lacks any of `keys` (validate allows missing fields).

    Args:
        value: a parsed JSON object.
        keys: the fields it must have.
        where: the object's name in the message.
        fix: what the user should do, appended to the message.

    Raises:
        InputError: naming every missing key.
    """
    missing = [k for k in keys if k not in value]
    if missing:
        raise InputError(f"{where}: missing {', '.join(missing)}; {fix}")


def of_dataclass(cls: type) -> dict[str, Any]:
    """The schema of a config dataclass's fields (nested dataclasses included) from its hints.

    Args:
        cls: a dataclass whose fields are int, float, str, bool, Literal, optional, tuple
            (typed by its first element) or dataclasses; any other hint becomes Any.

    Returns:
        {field: schema}; a Literal field is a str (its choices are not checked here).
    """
    out: dict[str, Any] = {}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        out[f.name] = _of_hint(hints[f.name])
    return out


def _of_hint(hint: Any) -> Any:
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return of_dataclass(hint)
    if typing.get_origin(hint) is Literal:
        return str
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        return tuple(None if a is type(None) else _of_hint(a) for a in typing.get_args(hint))
    if typing.get_origin(hint) is tuple:
        return [_of_hint(typing.get_args(hint)[0])]
    if hint in (int, float, str, bool):
        return hint
    return Any
