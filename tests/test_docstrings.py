"""Every public function and method of lga has a Google-style docstring: a summary, an `Args:`
section naming each parameter, and a `Returns:` (generators: `Yields:`) section where it returns
something. Public: a name without a leading underscore, defined in the module that is walked (a
function) or in a public class of it (its own methods, classmethods, staticmethods and
properties; nothing inherited from a library base, no dunders)."""

from __future__ import annotations

import functools
import importlib
import inspect
import pkgutil
import re
from collections.abc import Callable, Iterator
from types import ModuleType
from typing import Any

import pytest

import lga

# The optional extras (pyproject.toml): a module that needs one at import time is skipped, and said.
OPTIONAL = {"jaxmarl": "lga[jaxmarl]", "minari": "lga[minari]", "ray": "lga[ray]", "mpe2": "lga[test]"}
SECTIONS = ("Args", "Arguments", "Returns", "Yields", "Raises", "Examples", "Example", "Note", "Notes",
            "Attributes", "References", "See Also")
NO_RETURN = (None, "None", "NoReturn", "Never", "typing.NoReturn", "typing.Never")  # nothing to document
ENTRY = re.compile(r"^\s*(\*{0,2})([A-Za-z_]\w*)\s*(\([^)]*\))?\s*:")


def modules() -> tuple[list[ModuleType], list[str]]:
    """Every module of the package, imported; and a skip note for each that needs a missing extra."""
    found: list[ModuleType] = [lga]
    skipped: list[str] = []
    for info in pkgutil.walk_packages(lga.__path__, prefix="lga."):
        try:
            found.append(importlib.import_module(info.name))
        except ModuleNotFoundError as e:
            root = (e.name or "").split(".")[0]
            if root not in OPTIONAL:
                raise
            skipped.append(f"{info.name} needs {root} (pip install '{OPTIONAL[root]}')")
    return found, skipped


def sections(doc: str) -> dict[str, list[str]]:
    """A Google-style docstring's sections: name -> the lines below its header, until the next
    line indented no deeper than the header."""
    lines = inspect.cleandoc(doc).splitlines()
    out: dict[str, list[str]] = {}
    i = 0
    while i < len(lines):
        m = re.match(r"^(\s*)([A-Z][A-Za-z ]*):\s*$", lines[i])
        if m is None or m.group(2) not in SECTIONS:
            i += 1
            continue
        indent, body = len(m.group(1)), []
        i += 1
        while i < len(lines) and (not lines[i].strip() or len(lines[i]) - len(lines[i].lstrip()) > indent):
            body.append(lines[i])
            i += 1
        out[m.group(2)] = body
    return out


def arg_names(body: list[str]) -> list[str]:
    """The parameter names an Args section lists: its entries, at the first entry's indentation."""
    entries = [line for line in body if line.strip()]
    if not entries:
        return []
    indent = len(entries[0]) - len(entries[0].lstrip())
    names = []
    for line in entries:
        m = ENTRY.match(line)
        if m and len(line) - len(line.lstrip()) == indent:
            names.append(m.group(2))
    return names


def yields_nothing(annotation: Any) -> bool:
    """A generator annotated Iterator[None] / Generator[None, ...]: a context manager's body,
    which yields nothing to document."""
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))
    return bool(re.match(r"^(\w+\.)*(Iterator|Generator|Iterable)\[None\b", text.replace(" ", "")))


def check(name: str, func: Callable[..., Any], bound: bool, is_property: bool = False) -> list[str]:
    """What the docstring of `func` lacks (empty when it is complete). `bound`: the first parameter
    is self / cls."""
    doc = getattr(func, "__doc__", None)  # its own, not one inspect.getdoc would inherit
    if not doc or not doc.strip():
        return [f"{name}: no docstring"]
    problems = []
    found = sections(doc)
    target = inspect.unwrap(func)
    target = getattr(target, "py_func", target)  # a numba dispatcher's Python function
    params = list(inspect.signature(target).parameters.values())
    if bound and params:
        params = params[1:]
    wanted = [p.name for p in params]
    if wanted:
        if "Args" not in found and "Arguments" not in found:
            problems.append(f"{name}: no Args: section (parameters: {', '.join(wanted)})")
        else:
            listed = arg_names(found.get("Args", found.get("Arguments", [])))
            missing = [w for w in wanted if w not in listed]
            extra = [n for n in listed if n not in wanted]
            if missing:
                problems.append(f"{name}: Args: lacks {', '.join(missing)}")
            if extra:
                problems.append(f"{name}: Args: names {', '.join(extra)}, not parameters")
    if is_property:
        return problems
    returns = inspect.signature(target).return_annotation
    if inspect.isgeneratorfunction(target):
        if not yields_nothing(returns) and "Yields" not in found:
            problems.append(f"{name}: a generator without a Yields: section")
    elif returns not in NO_RETURN and "Returns" not in found:
        shown = returns if isinstance(returns, str) else repr(returns)
        problems.append(f"{name}: returns {shown} without a Returns: section")
    return problems


def function_like(obj: Any) -> bool:
    """A Python function, possibly decorated (functools.wraps) or compiled by numba (py_func)."""
    return inspect.isfunction(inspect.unwrap(obj)) or inspect.isfunction(getattr(obj, "py_func", None))


def public_functions(module: ModuleType) -> Iterator[tuple[str, Callable[..., Any], bool, bool]]:
    """(qualified name, function, bound, is a property) for each public function of `module`."""
    for name, obj in sorted(vars(module).items()):
        if name.startswith("_") or getattr(obj, "__module__", None) != module.__name__:
            continue
        if getattr(obj, "__name__", name) != name:  # an alias (models.Policy): checked under its own name
            continue
        if function_like(obj):
            yield f"{module.__name__}.{name}", obj, False, False
        elif inspect.isclass(obj):
            for attr, member in sorted(vars(obj).items()):
                if attr.startswith("_"):
                    continue
                where = f"{module.__name__}.{obj.__qualname__}.{attr}"
                if isinstance(member, staticmethod):
                    yield where, member.__func__, False, False
                elif isinstance(member, classmethod):
                    yield where, member.__func__, True, False
                elif isinstance(member, property):
                    if member.fget is not None:
                        yield where, member.fget, True, True
                elif isinstance(member, functools.cached_property):
                    yield where, member.func, True, True
                elif function_like(member):
                    yield where, member, True, False


def test_every_public_function_has_args_and_returns() -> None:
    found, skipped = modules()
    problems: list[str] = []
    count = 0
    for module in found:
        for name, func, bound, is_property in public_functions(module):
            count += 1
            problems += check(name, func, bound, is_property)
    assert count > 100, f"only {count} public functions found: the walk misses modules"
    assert not problems, f"{len(problems)} of {count} public functions lack docstring parts:\n" + \
        "\n".join(problems)
    if skipped:
        pytest.skip("checked every other module; " + "; ".join(skipped))


def test_the_checker_sees_what_is_missing() -> None:
    def good(obs: int, *args: int, scale: float = 1.0, **fields: int) -> int:
        """Sum.

        Args:
            obs: [B] observations.
            *args: more.
            scale: a factor.
            **fields: named extras.

        Returns:
            The sum.
        """
        return obs

    def bad(obs: int, scale: float) -> int:
        """Sum.

        Args:
            obs: [B] observations.
            other: not a parameter.
        """
        return obs

    def gen(n: int) -> Iterator[int]:
        """Count.

        Args:
            n: how many.
        """
        yield n

    assert check("good", good, False) == []
    assert check("bad", bad, False) == ["bad: Args: lacks scale", "bad: Args: names other, not parameters",
                                        "bad: returns int without a Returns: section"]
    assert check("gen", gen, False) == ["gen: a generator without a Yields: section"]
    assert check("none", lambda: None, False) == ["none: no docstring"]


def test_the_walk_sees_own_members_only() -> None:
    module = ModuleType("fake")

    class Base(dict):
        def inherited(self) -> None:
            """Not Fake's own."""

    class Fake(Base):
        def __init__(self) -> None:
            super().__init__()

        def method(self, x: int) -> None:
            pass

        @property
        def size(self) -> int:
            return 0

        @classmethod
        def make(cls) -> Fake:
            return cls()

        @staticmethod
        def helper(y: int) -> int:
            return y

        def _private(self) -> None:
            pass

    def public(z: int) -> None:
        pass

    for obj in (Fake, public):
        obj.__module__, obj.__qualname__ = "fake", obj.__name__
    module.Fake, module.public, module.Alias, module._hidden = Fake, public, Fake, public  # type: ignore
    names = [name for name, *_ in public_functions(module)]
    assert names == ["fake.Fake.helper", "fake.Fake.make", "fake.Fake.method", "fake.Fake.size",
                     "fake.public"]
    problems = [p for name, f, bound, prop in public_functions(module) for p in check(name, f, bound, prop)]
    assert "fake.Fake.size: no docstring" in problems and len(problems) == 5
