"""One file per learning method, and the registry that names them.

Adding a method: a file here with a class following `lga.methods.base.Method` and a
`from_config(cfg, demos)` constructor, one line in `REGISTRY`, and its name in
`lga.config.MethodName` (a test ties the two lists together).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from lga.config import ORACLES, TrainConfig
from lga.data.dataset import Demonstrations
from lga.errors import InputError
from lga.methods.base import Method, TrainingData
from lga.methods.bc import BehaviourCloning
from lga.methods.hard_em import HardEM, HardEMViterbi
from lga.methods.lga import LatentGoalAllocation
from lga.methods.oracle import OracleBC, OracleLikelihood
from lga.models import GaussianPolicy

REGISTRY: dict[str, Callable[[TrainConfig, Demonstrations], Method]] = {
    "bc": BehaviourCloning.from_config,
    "oracle": OracleBC.from_config,
    "oracle-nll": OracleLikelihood.from_config,
    "lga": LatentGoalAllocation.from_config,
    "hard-em": HardEM.from_config,
    "hard-em-viterbi": HardEMViterbi.from_config,
}


def make_method(cfg: TrainConfig, demos: Demonstrations) -> Method:
    """The method object named by `cfg.method`; only the oracles are handed the hidden assignment.

    Args:
        cfg: the training configuration; cfg.method is a REGISTRY name.
        demos: the dataset (its labels are read by the oracles alone).

    Returns:
        A fresh method object in its starting state.

    Raises:
        InputError: an unknown method name, or an oracle on data without labels.
    """
    if cfg.method not in REGISTRY:
        raise InputError(f"method={cfg.method!r}: choose one of {', '.join(REGISTRY)}")
    return REGISTRY[cfg.method](cfg, demos)


def inferred_assignment(model: GaussianPolicy, cfg: TrainConfig, demos: Demonstrations,
                        method_state: dict[str, Any] | None = None) -> np.ndarray:
    """The goal weights a trained method gives a dataset, in its own way  [M, H, N, K]:
    lga's posterior, hard-em's hard assignment (or Viterbi path), bc's random permutation
    (drawn from its seed), the oracles' hidden labels (the ones that read them). `method_state` is
    what training learned (lga's switch rate, exclusivity and uncommitted shares;
    lga.runs.Run.method_state); without it the configuration's starting values are used.

    Args:
        model: the trained decoder (the data goes to its device).
        cfg: the run's training configuration (method, posterior, candidates, seed).
        demos: the dataset to explain, with the run's N and K.
        method_state: the method's saved state; None or {}: cfg's starting values.

    Returns:
        [M, H, N, K] float weights, each (episode, step, agent) row summing to one (one-hot
        for hard-em, bc and the oracles).

    Raises:
        InputError: an oracle on data without labels.
    """
    if cfg.method in ORACLES and demos.hidden_assignments is None:
        raise InputError(f"--data: {cfg.method}'s assignment is the dataset's hidden labels, and this "
                         "dataset has none; use a generated dataset or a run of another method")
    data = TrainingData.from_demonstrations(demos, next(model.parameters()).device,
                                          cfg.candidate_count(demos.n_goals))
    method = make_method(cfg, demos)
    if method_state:
        method.load_state_dict(method_state)
    weights = method.assign(model, data, iteration=cfg.iterations).weights  # [T, N, K]
    return weights.view(data.n_episodes, data.horizon, *weights.shape[1:]).cpu().numpy()
