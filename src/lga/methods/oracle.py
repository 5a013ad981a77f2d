"""The oracles: the decoder fitted on the hidden true assignment, the upper references.

They are the only methods that read the evaluation-only labels; their names say so.
`oracle` is behaviour cloning on the labels (the mean action's squared error, the paper's BC
loss); `oracle-nll` fits them by lga's own M-step loss, eq. (8)'s likelihood, so that lga minus
it is what lga's inferred labels cost, the loss set aside (docs/decisions/oracle-loss.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from lga.config import TrainConfig
from lga.data.dataset import Demonstrations
from lga.errors import InputError
from lga.methods.base import Assignment, Loss, TrainingData
from lga.models import GaussianPolicy


class OracleBC:
    """The upper reference: behaviour cloning on the hidden labels (read by the oracles alone)."""

    loss: Loss = "mse"

    def __init__(self, hidden_assignments: np.ndarray) -> None:
        self.labels = torch.from_numpy(hidden_assignments).flatten(0, 1)  # [T, N]

    @classmethod
    def from_config(cls, cfg: TrainConfig, demos: Demonstrations) -> OracleBC:
        """The registry's constructor: the one that reads the dataset's hidden labels.

        Args:
            cfg: its method name (for the error).
            demos: the dataset, with hidden_assignments [M, H, N].

        Returns:
            The method holding the labels as [T, N].

        Raises:
            InputError: the dataset has no labels.
        """
        if demos.hidden_assignments is None:
            raise InputError(f"--method {cfg.method}: the dataset has no assignments to read; "
                             "use a generated dataset or another method")
        return cls(demos.hidden_assignments)

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        """The true goals z^t as one-hot weights.

        Args:
            model: not read.
            data: the unlabelled training data (its shape and device).
            iteration: not read.

        Returns:
            [T, N, K] one-hot float32 weights on data's device, no evidence.
        """
        _, _, k = data.shape
        return Assignment(torch.nn.functional.one_hot(self.labels, k).float().to(data.device))

    def state_dict(self) -> dict[str, Any]:
        """Nothing: the labels come with the dataset, which a resume checks is the same.

        Returns:
            {}.
        """
        return {}  # the labels come with the dataset, which a resume checks is the same

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Nothing to restore.

        Args:
            state: ignored.
        """
        pass


class OracleLikelihood(OracleBC):
    """The oracle fitted by eq. (8)'s likelihood, lga's M-step loss, instead of squared error."""

    loss: Loss = "nll"
