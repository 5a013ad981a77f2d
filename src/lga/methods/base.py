"""What every learning method shares: the unlabelled training data, the decoder's
log-likelihood of every candidate goal, and the method protocol.

A method only says which goal each (step, agent) pair is trained on, as weights over the K
candidate goals (`Assignment`); the trainer (lga.trainer) then fits the shared decoder on those
weighted pairs, the M-step of eq. (8).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import torch

from lga.data.dataset import Demonstrations
from lga.methods.candidates import nearest_goals
from lga.models import GaussianPolicy, Inputs

CHUNK = 65536  # (step, agent, goal) rows per forward pass in an M-step's full objective
# (step, agent, candidate) rows per chunk of a vector decoder's E-step: each chunk's [rows, hidden]
# buffers then stay near the L2 cache, and the results do not depend on it (the rows' GEMMs are
# the same bits; benchmarks/train_speed.py measures the E-step).
SCORE_ROWS = 2048
IMAGE_SCORE_ROWS = 8192  # the same for image decoders, whose conv encoder wants larger batches
IMAGE_ROWS_PER_STEP = 64  # images are encoded once per (step, agent): ~1000 per pass

# Gaussian negative log-likelihood (eq. 8), behaviour cloning's squared error, or the final fit's
# "mean-mse": the mean by squared error and the spread by -log pi given that mean (lga.trainer)
Loss = Literal["nll", "mse", "mean-mse"]


@dataclass
class TrainingData:
    """Unlabelled demonstrations as flat tensors, T = M H steps.

    The decoder's input for a (step, agent, candidate goal) row is built when it is needed
    (`rows`), so memory stays linear in the data instead of holding [T, N, K, D+G].
    """

    obs: torch.Tensor  # [T, N, *obs_shape] float, or uint8 images
    goals: torch.Tensor  # [T, K, G]
    actions: torch.Tensor  # [T, N, A] float, or [T, N] long action indices
    n_episodes: int
    horizon: int
    positions: torch.Tensor | None = None  # [T, N, G]: the origin of the relative goal, if known
    features: torch.Tensor | None = None  # [T, N, F] beside the observation, if any
    mask: torch.Tensor | None = None  # [T] bool: real steps (None: every step is real)
    present: torch.Tensor | None = None  # [T, N] bool: observed agent-steps (None: all of them)
    candidates: torch.Tensor | None = None  # [M, N, C] goals scored per (episode, agent); None: all

    @classmethod
    def from_demonstrations(cls, demos: Demonstrations, device: str | torch.device = "cpu",
                            candidates: int | None = None) -> TrainingData:
        """Build from the unlabelled view: the hidden assignment cannot reach a learner from here.

        `candidates` C < K keeps, per episode and agent, the C goals the agent comes nearest to
        (lga.methods.candidates); None or C >= K scores every goal.

        Args:
            demos: the dataset; only `demos.unlabeled()` is read.
            device: where the tensors go.
            candidates: C goals scored per (episode, agent); None: all K. Ignored (all goals)
                for data without positions.

        Returns:
            The steps flattened to T = M H (the final observation dropped), discrete actions
            as long.
        """
        d = demos.unlabeled()

        def flat(arr: np.ndarray | None) -> torch.Tensor | None:
            if arr is None:
                return None
            return torch.from_numpy(np.ascontiguousarray(arr)).flatten(0, 1).to(device)

        obs, goals, actions = flat(d.step_observations()), flat(d.step_goals()), flat(d.actions)
        assert obs is not None and goals is not None and actions is not None
        if d.discrete:
            actions = actions.long()
        data = cls(obs=obs, goals=goals, actions=actions, n_episodes=d.n_episodes, horizon=d.horizon,
                   positions=flat(d.step_positions()), features=flat(d.step_features()),
                   mask=flat(d.step_mask()), present=flat(d.present))
        # Pruning reads where each agent is, at the agent-steps it was seen; without positions
        # every goal is scored.
        if candidates is not None and candidates < d.n_goals and data.positions is not None:
            data.candidates = nearest_goals(data.positions, data.goals, d.horizon, candidates,
                                            data.observed())
        return data

    @property
    def shape(self) -> tuple[int, int, int]:
        """(T, N, K)."""
        return self.obs.shape[0], self.obs.shape[1], self.goals.shape[1]

    @property
    def in_dim(self) -> int:
        """Width of the decoder's input for vector observations, D (+ F) + G."""
        width = int(np.prod(self.obs.shape[2:])) + self.goals.shape[-1]
        return width + (0 if self.features is None else self.features.shape[-1])

    @property
    def device(self) -> torch.device:
        """Where the data lives (the observations' device)."""
        return self.obs.device

    def goal_input(self, goals: torch.Tensor, positions: torch.Tensor | None) -> torch.Tensor:
        """The goal as the decoder sees it: relative to the agent where positions are known.

        Args:
            goals: [..., G] absolute goals.
            positions: [..., G] the agents' positions, or None.

        Returns:
            [..., G] g - p, or g itself without positions.
        """
        return goals if positions is None else goals - positions

    def rows(self, index: torch.Tensor) -> tuple[Inputs, torch.Tensor]:
        """Decoder inputs and actions of flat (step, agent, goal) row indices [R].

        Args:
            index: [R] long flat indices into [T, N, K] (t N K + i K + k).

        Returns:
            (Inputs of R rows: obs [R, *obs_shape], features [R, F] or None, goal input [R, G];
            actions [R, A] or [R]).
        """
        _, n, k = self.shape
        agent_step = index // k  # [R] t N + i
        t, g = agent_step // n, index % k

        def per_agent_step(x: torch.Tensor) -> torch.Tensor:  # one index_select: cheaper than x[t, i]
            return x.flatten(0, 1).index_select(0, agent_step)

        pos = None if self.positions is None else per_agent_step(self.positions)
        feats = None if self.features is None else per_agent_step(self.features)
        goal = self.goals.flatten(0, 1).index_select(0, t * k + g)
        x = Inputs(per_agent_step(self.obs), feats, self.goal_input(goal, pos))
        return x, per_agent_step(self.actions)


    def observed(self) -> torch.Tensor:
        """The real, observed agent-steps [T, N] bool: not padding (mask) and seen (present)."""
        keep = torch.ones(self.actions.shape[:2], dtype=torch.bool, device=self.device)  # [T, N]
        if self.mask is not None:
            keep &= self.mask[:, None]
        if self.present is not None:
            keep &= self.present
        return keep

    def transitions(self) -> tuple[int, int]:
        """(step transitions t-1 -> t between real steps, transitions into padding): what eps's
        M-step divides by, and the padded tail that ragged episodes carry to H.

        Returns:
            (real, padded): real = sum over episodes of max(length - 1, 0), padded = M (H - 1) -
            real, the transitions into and within the padding (0 without a mask).
        """
        total = self.n_episodes * (self.horizon - 1)
        if self.mask is None:
            return total, 0
        lengths = self.mask.view(self.n_episodes, self.horizon).sum(1)  # [M]
        real = int((lengths - 1).clamp_min(0).sum())
        return real, total - real

    def step_candidates(self, start: int, stop: int) -> torch.Tensor | None:
        """The candidate goals of steps start..stop-1  [stop - start, N, C], or None (all).

        Args:
            start: the first flat step index.
            stop: one past the last.

        Returns:
            [stop - start, N, C] long goal indices (each step gets its episode's), or None when
            every goal is scored.
        """
        if self.candidates is None:
            return None
        episode = torch.arange(start, stop, device=self.device) // self.horizon
        return self.candidates[episode]


@torch.no_grad()
def log_likelihood(model: GaussianPolicy, data: TrainingData) -> torch.Tensor:
    """log pi(a_i^t | o_i^t, g_k^t) for every step, agent and goal  [T, N, K]; zero at padded
    steps and at agent-steps not observed (`present`), so they add nothing to an episode's
    evidence: the posterior there follows its prior.

    Streams over chunks of steps with the decoder's split first layer (no [.., N, K, E+G]
    input is built). With `data.candidates`, only those goals are scored; every other goal of
    an agent-step gets the lowest candidate's value there (lga.methods.candidates says why).

    Args:
        model: the decoder.
        data: the unlabelled training data.

    Returns:
        [T, N, K] log pi in nats (float32 for images, else the observations' dtype), on
        data's device, without gradients.
    """
    t, n, k = data.shape
    c = k if data.candidates is None else data.candidates.shape[-1]
    if model.encoder is None:
        steps = max(1, SCORE_ROWS // (n * c))
    else:
        steps = max(1, IMAGE_SCORE_ROWS // (n * IMAGE_ROWS_PER_STEP))
    out = torch.empty(t, n, k, dtype=torch.float32 if data.obs.dtype == torch.uint8 else data.obs.dtype,
                      device=data.device)
    for s in range(0, t, steps):
        e = min(s + steps, t)
        cand = data.step_candidates(s, e)  # [c, N, C] or None
        feats = None if data.features is None else data.features[s:e]
        pos = None if data.positions is None else data.positions[s:e]
        scores = model.score_goals(data.obs[s:e], feats, data.goals[s:e], pos, data.actions[s:e], cand)
        if cand is None:
            out[s:e] = scores
        else:
            out[s:e] = scores.amin(-1, keepdim=True)  # the floor of the goals left out
            out[s:e].scatter_(-1, cand, scores)
    if data.mask is not None:
        out = out * data.mask[:, None, None]
    if data.present is not None:
        out = out * data.present[:, :, None]
    return out


def uniform_log_prior(k: int, device: str | torch.device = "cpu") -> torch.Tensor:
    """log theta of the uniform prior over K goal indices  [K].

    Args:
        k: K.
        device: where the tensor goes.

    Returns:
        [K] float32, every entry -log K.
    """
    return torch.full((k,), -math.log(k), device=device)


def uniform_weights(data: TrainingData) -> torch.Tensor:
    """Every candidate goal weighted equally  [T, N, K] (all K, or the C candidates of each
    (episode, agent) with data.candidates).

    Args:
        data: the training data (its shape and candidates).

    Returns:
        [T, N, K] float32: 1/K everywhere, or 1/C on each agent-step's candidates and 0 elsewhere.
    """
    t, n, k = data.shape
    if data.candidates is None:
        return torch.full((t, n, k), 1.0 / k, device=data.device)
    c = data.candidates.shape[-1]
    weights = torch.zeros(data.n_episodes, n, k, device=data.device)
    weights.scatter_(-1, data.candidates, 1.0 / c)
    return weights.repeat_interleave(data.horizon, dim=0)


@dataclass
class Assignment:
    """What a method trains on this iteration: weights over goals and, for EM, the evidence."""

    weights: torch.Tensor  # [T, N, K], rows sum to one
    log_evidence: float = math.nan  # the E-step's log p(a | o, G), or an ELBO where approximate
    extras: dict[str, float] = field(default_factory=dict)  # e.g. the switch rate used, for metrics
    # [T, N] q(c = committed), each agent-step's posterior of pursuing a goal, where the method
    # has a commitment chain (lga's); the final fit trains the acting policy on those rows
    committed: torch.Tensor | None = None


class Method(Protocol):
    """A learning method: which goal each (step, agent) is trained on, and with which loss."""

    loss: Loss

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment:
        """The weights the next M-step trains on (the E-step, or a fixed assignment).

        Args:
            model: the current decoder.
            data: the unlabelled training data.
            iteration: the 0-based EM iteration (a method may treat 0, the untrained decoder,
                apart).

        Returns:
            Weights [T, N, K] with rows summing to one, and the evidence where there is one.
        """
        ...

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint must keep to resume exactly.

        Returns:
            Tensors and plain values (loaded with weights_only=True).
        """
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what `state_dict` returned.

        Args:
            state: a state_dict of the same method and configuration.
        """
        ...


# Called after each iteration with (iteration, weights [T, N, K]); returns extra metrics.
Monitor = Callable[[int, torch.Tensor], dict[str, float]]
