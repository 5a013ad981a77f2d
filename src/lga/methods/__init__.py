"""One file per learning method, and the registry that names them.

Adding a method: a file here with a class following `lga.methods.base.Method` and a
`from_config(cfg, demos)` constructor, one line in `REGISTRY`, and its name in
`lga.config.MethodName` (a test ties the two lists together).
"""

from __future__ import annotations

from collections.abc import Callable

from lga.config import TrainConfig
from lga.data import Demonstrations
from lga.errors import InputError
from lga.methods.base import Method
from lga.methods.bc import BehaviourCloning
from lga.methods.hard_em import HardEM
from lga.methods.lga import LatentGoalAllocation
from lga.methods.oracle import OracleBC

REGISTRY: dict[str, Callable[[TrainConfig, Demonstrations], Method]] = {
    "bc": BehaviourCloning.from_config,
    "oracle": OracleBC.from_config,
    "lga": LatentGoalAllocation.from_config,
    "hard-em": HardEM.from_config,
}


def make_method(cfg: TrainConfig, demos: Demonstrations) -> Method:
    """The method object named by `cfg.method`; only `oracle` is handed the hidden assignment."""
    if cfg.method not in REGISTRY:
        raise InputError(f"method={cfg.method!r}: choose one of {', '.join(REGISTRY)}")
    return REGISTRY[cfg.method](cfg, demos)
