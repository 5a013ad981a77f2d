"""lga: multi-agent goal-conditioned imitation learning with Latent Goal Allocation.

The library surface, imported on first use (so `import lga` stays light)::

    from lga import Demonstrations, train, evaluate, infer, record
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# name -> the module that defines it
_SURFACE = {
    "Demonstrations": "lga.data.dataset", "train": "lga.train", "evaluate": "lga.evaluate",
    "infer": "lga.api", "record": "lga.data.record", "generate_demonstrations": "lga.data.generate",
    "TrainConfig": "lga.config", "EnvConfig": "lga.config", "preset_config": "lga.config",
    "load_run": "lga.runs", "InputError": "lga.errors",
}
# lga.train and lga.evaluate are modules that call as their own function
# (lga.surface), so `from lga import train` and `lga.train.m_step` both work.
_CALLABLE_MODULES = ("train", "evaluate")
__all__ = ["Demonstrations", "EnvConfig", "InputError", "TrainConfig", "__version__", "evaluate",
           "generate_demonstrations", "infer", "load_run", "preset_config", "record", "train"]

if TYPE_CHECKING:
    from lga.api import infer
    from lga.config import EnvConfig, TrainConfig, preset_config
    from lga.data.dataset import Demonstrations
    from lga.data.generate import generate_demonstrations
    from lga.data.record import record
    from lga.errors import InputError
    from lga.evaluate import evaluate
    from lga.runs import load_run
    from lga.train import train


def __getattr__(name: str) -> Any:
    if name in _CALLABLE_MODULES:
        return importlib.import_module(f"lga.{name}")
    if name in _SURFACE:
        return getattr(importlib.import_module(_SURFACE[name]), name)
    raise AttributeError(f"module 'lga' has no attribute {name!r}")
