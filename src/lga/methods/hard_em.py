"""Hard EM (after Le et al. 2017, coordinated multi-agent imitation learning).

Per time step, the maximum-likelihood one-goal-per-agent assignment under the current decoder
(scipy's linear_sum_assignment), then a fit on the chosen (agent, goal) pairs; alternate. With
fewer goals than agents (K < N) "one goal per agent" becomes "as few agents per goal as
possible": each goal takes at most ceil(N / K) agents, a rectangular assignment (every goal's
column repeated ceil(N / K) times), the hard limit of the exclusivity prior (lga.methods.exclusivity).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from lga.config import TrainConfig
from lga.data.dataset import Demonstrations
from lga.errors import InputError
from lga.methods.base import Assignment, Loss, TrainingData, log_likelihood, uniform_weights
from lga.methods.chain import CHUNK_ELEMENTS, chain_log_joint, chain_viterbi, switch_rate_m_step
from lga.methods.exclusivity import EXCLUSIVITY_CAP, joint_maps, log_prior
from lga.methods.joint_chain import joint_chain_viterbi, joint_log_joint
from lga.methods.sharing import MAX_JOINT_MAPS
from lga.models import GaussianPolicy


def hard_assignment(log_lik: torch.Tensor) -> torch.Tensor:
    """argmax over maps sigma with at most ceil(N / K) agents per goal (injective for K >= N) of
    sum_i log_lik[t, i, sigma(i)], per step  [T, N, K] one-hot.

    Args:
        log_lik: [T, N, K] log pi of every (step, agent, goal).

    Returns:
        [T, N, K] one-hot in log_lik's dtype and device (scipy's linear_sum_assignment, one
        step at a time on the CPU).
    """
    t, n, k = log_lik.shape
    slots = -(-n // k)  # agents a goal may take: 1 for K >= N
    cost = -log_lik.double().cpu().numpy().repeat(slots, axis=2)  # goal j's slots j s .. j s + s - 1
    cols = np.empty((t, n), dtype=np.int64)
    for s in range(t):
        rows, c = linear_sum_assignment(cost[s])
        cols[s, rows] = c // slots
    return torch.nn.functional.one_hot(torch.from_numpy(cols), k).to(log_lik)


class HardEM:
    """Hard EM (Le et al. 2017): each agent-step trained on its most likely goal."""

    loss: Loss = "nll"

    @classmethod
    def from_config(cls, cfg: TrainConfig, demos: Demonstrations) -> HardEM:
        """The registry's constructor.

        Args:
            cfg: not read (hard EM has no settings).
            demos: not read.

        Returns:
            The method.
        """
        return cls()

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        """The hard E-step: each step's most likely one-goal-per-agent map under the decoder
        (uniform weights at iteration 0, when the decoder is untrained).

        Args:
            model: the current decoder.
            data: the unlabelled training data.
            iteration: the 0-based EM iteration.

        Returns:
            [T, N, K] one-hot weights, and as log_evidence the summed log pi of the chosen
            pairs (the complete-data log-likelihood, not the evidence).
        """
        if iteration == 0:
            return Assignment(uniform_weights(data))  # as lga: no argmax of an untrained decoder
        log_lik = log_likelihood(model, data)
        weights = hard_assignment(log_lik)
        return Assignment(weights, float((weights * log_lik).sum()))

    def state_dict(self) -> dict[str, Any]:
        """Nothing: each E-step depends only on the current decoder.

        Returns:
            {}.
        """
        return {}  # each E-step depends only on the current decoder

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Nothing to restore.

        Args:
            state: ignored.
        """
        pass


class HardEMViterbi:
    """Hard EM with a temporal prior: the most probable path of one-goal-per-agent maps per
    episode under the chain's stay-or-jump prior (Viterbi, lga.methods.chain), the matching
    baseline of lga's chain posterior; Le et al. (2017) combine such an HMM with per-frame
    assignment. eps is refitted from the path's own switch count (hard EM). With K < N the
    path is over joint maps under the exclusivity prior at its cap (lga.methods.joint_chain),
    as few agents per goal as the evidence allows; that needs K^N <= MAX_JOINT_MAPS.
    """

    loss: Loss = "nll"

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.eps = cfg.switch_rate

    @classmethod
    def from_config(cls, cfg: TrainConfig, demos: Demonstrations) -> HardEMViterbi:
        """The registry's constructor.

        Args:
            cfg: the training configuration (switch_rate, the starting eps; learn_switch_rate).
            demos: its N and K.

        Returns:
            The method at eps = cfg.switch_rate.

        Raises:
            InputError: K < N with more than MAX_JOINT_MAPS joint maps.
        """
        n, k = demos.n_agents, demos.n_goals
        if k < n and k ** n > MAX_JOINT_MAPS:
            raise InputError(f"--method hard-em-viterbi: K={k} goals for N={n} agents makes {k ** n} joint "
                             f"maps, more than the {MAX_JOINT_MAPS} its Viterbi path enumerates; use "
                             "--method lga or hard-em")
        return cls(cfg)

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        """The hard E-step over paths: each episode's Viterbi path of maps under the current eps
        (uniform weights at iteration 0), then, with learn_switch_rate, eps refitted from the
        path's switches for the next E-step.

        Args:
            model: the current decoder.
            data: the unlabelled training data.
            iteration: the 0-based EM iteration.

        Returns:
            [T, N, K] one-hot weights on data's device; as log_evidence the paths' log joint
            log p(a, path); extras the eps used and the number of switches.
        """
        if iteration == 0:
            return Assignment(uniform_weights(data))  # as lga: no path of an untrained decoder
        t, n, k = data.shape
        m, h = data.n_episodes, data.horizon
        log_lik = log_likelihood(model, data).double().cpu().view(m, h, n, k)  # [M, H, N, K]
        if k >= n:
            paths = chain_viterbi(log_lik, self.eps)  # [M, H, N]
            log_joint = float(chain_log_joint(log_lik, self.eps, paths).sum())
            states = math.perm(k, n)
        else:
            maps = joint_maps(n, k)
            prior = log_prior(EXCLUSIVITY_CAP, maps, k)
            size = max(1, CHUNK_ELEMENTS // (h * len(maps)))  # episodes per chunk
            paths = torch.cat([joint_chain_viterbi(log_lik[a:a + size], self.eps, prior, maps)
                               for a in range(0, m, size)])
            log_joint = float(joint_log_joint(log_lik, self.eps, prior, maps, paths).sum())
            states = len(maps)
        # A ragged episode's padding (log-likelihood 0) never switches on the best path: staying
        # scores log(1 - eps) > log(eps / (P - 1)). So only its real transitions are counted.
        switches = float((paths[:, 1:] != paths[:, :-1]).any(-1).sum())
        used = self.eps
        if self.cfg.learn_switch_rate:
            self.eps = switch_rate_m_step(switches, data.transitions()[0], states)
        weights = torch.nn.functional.one_hot(paths.reshape(t, n), k).to(data.goals)
        return Assignment(weights.to(data.device), log_joint, {"switch_rate": used, "switches": switches})

    def state_dict(self) -> dict[str, Any]:
        """The switch rate the next E-step uses.

        Returns:
            {"eps": float}.
        """
        return {"eps": self.eps}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore the switch rate.

        Args:
            state: {"eps": float} from `state_dict`.
        """
        self.eps = float(state["eps"])
