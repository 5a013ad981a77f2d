"""lga: multi-agent goal-conditioned imitation learning with Latent Goal Allocation.

The library's entry points, imported on first use (so `import lga` stays light)::

    import lga
    demos = lga.generate_demonstrations(500, seed=0)
    result = lga.train(demos, "lga", out="runs/lga")
    run = lga.load("runs/lga")                     # run.config, run.model, run.env
    report = lga.evaluate(run)                     # Section 4's protocol in the run's env
    lam = lga.infer(run, demos)                    # lambda [M, H, N, K]
    policy = lga.Policy.load(run)                  # policy(observations, infos) -> actions (PettingZoo)
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# name -> the module that defines it
_ENTRY_POINTS = {
    "load": "lga.api", "train": "lga.api", "evaluate": "lga.api", "infer": "lga.api",
    "Policy": "lga.policy", "export_policy": "lga.policy",
    "Demonstrations": "lga.data.dataset", "record": "lga.data.record",
    "generate_demonstrations": "lga.data.generate",
    "TrainConfig": "lga.config", "EnvConfig": "lga.config", "ExpertConfig": "lga.config",
    "preset_config": "lga.config", "InputError": "lga.errors",
}
__all__ = ["Demonstrations", "EnvConfig", "ExpertConfig", "InputError", "Policy", "TrainConfig",
           "__version__", "evaluate", "export_policy", "generate_demonstrations", "infer", "load",
           "preset_config", "record", "train"]

if TYPE_CHECKING:
    from lga.api import evaluate, infer, load, train
    from lga.config import EnvConfig, ExpertConfig, TrainConfig, preset_config
    from lga.data.dataset import Demonstrations
    from lga.data.generate import generate_demonstrations
    from lga.data.record import record
    from lga.errors import InputError
    from lga.policy import Policy, export_policy


def __getattr__(name: str) -> Any:
    if name in _ENTRY_POINTS:
        return getattr(importlib.import_module(_ENTRY_POINTS[name]), name)
    raise AttributeError(f"module 'lga' has no attribute {name!r}")
