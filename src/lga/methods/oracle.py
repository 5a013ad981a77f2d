"""Oracle: behaviour cloning on the hidden true assignment, the upper reference.

It is the one method that reads the evaluation-only labels; its name says so.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from lga.models import GaussianPolicy
from lga.train import Assignment, TrainingData


class OracleBC:
    name = "oracle"
    loss = "mse"

    def __init__(self, hidden_assignments: np.ndarray) -> None:
        self.labels = torch.from_numpy(hidden_assignments).flatten(0, 1)  # [T, N]

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        _, _, k = data.shape
        return Assignment(torch.nn.functional.one_hot(self.labels, k).float().to(data.inputs.device))

    def state_dict(self) -> dict[str, Any]:
        return {}  # nothing beyond the seed, which rebuilds it

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass
