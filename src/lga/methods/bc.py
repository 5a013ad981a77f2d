"""Behaviour cloning, the paper's baseline (Section 4).

Each agent's goal index comes from a uniformly random permutation, drawn once per episode
and kept fixed (with K < N a uniformly random balanced map, lga.env.navenv.random_assignment);
the decoder's mean is fitted by mean squared error.
"""

from __future__ import annotations

from typing import Any

import torch

from lga.config import TrainConfig
from lga.data.dataset import Demonstrations
from lga.env.navenv import random_assignment
from lga.methods.base import Assignment, Loss, TrainingData
from lga.models import GaussianPolicy


class BehaviourCloning:
    """The paper's baseline: each episode's goals given to its agents in a random fixed order."""

    loss: Loss = "mse"

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.weights: torch.Tensor | None = None  # [T, N, K], drawn on first use

    @classmethod
    def from_config(cls, cfg: TrainConfig, demos: Demonstrations) -> BehaviourCloning:
        """The registry's constructor.

        Args:
            cfg: the training configuration; its seed draws the permutations.
            demos: not read.

        Returns:
            The method, no weights drawn yet.
        """
        return cls(seed=cfg.seed)

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        """One-hot weights of a uniformly random injective (K < N: balanced) map per episode, the
        same at every step and iteration (drawn from the seed on first use).

        Args:
            model: not read.
            data: the unlabelled training data (its shape and device).
            iteration: not read.

        Returns:
            [T, N, K] one-hot float32 weights, no evidence.
        """
        if self.weights is None:
            _, n, k = data.shape
            gen = torch.Generator().manual_seed(self.seed)
            z = random_assignment(data.n_episodes, n, k, gen)  # [M, N]
            z = z.repeat_interleave(data.horizon, dim=0)  # [T, N]
            self.weights = torch.nn.functional.one_hot(z, k).float().to(data.device)
        return Assignment(self.weights)

    def state_dict(self) -> dict[str, Any]:
        """Nothing: the labels are redrawn from the seed, identically.

        Returns:
            {}.
        """
        return {}  # the labels are redrawn from the seed, identically

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Nothing to restore.

        Args:
            state: ignored.
        """
        pass
