"""Modules that are also their own main function, so `from lga import train` gives a callable
while `lga.train.m_step` (and `import lga.train`) keep working.
"""

from __future__ import annotations

import sys
import types
from typing import Any


class CallableModule(types.ModuleType):
    """A module called as the function of its own name (looked up at call time, so patching
    the function patches the call).
    """

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return getattr(self, self.__name__.rsplit(".", 1)[-1])(*args, **kwargs)


def callable_module(name: str) -> None:
    """Make the module `name` (e.g. "lga.train") callable as its function of the same name.

    Args:
        name: a module already in sys.modules (a module calls it on its own __name__); its class
            becomes CallableModule.
    """
    sys.modules[name].__class__ = CallableModule
