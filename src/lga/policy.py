"""A trained run as a policy for any PettingZoo `ParallelEnv` loop, and its export for deployment
where lga is not installed.

`Policy.load(run)` (or `lga.Policy.load`) gives `policy(observations, infos) -> actions`, dicts
by agent as PettingZoo's parallel API has them: each agent's action is the decoder's
deterministic one (the Gaussian's mean, or the most likely discrete action) for its own
observation and the goal it is given. Which goal an agent pursues is the operator's choice,
never inferred here: by default it is `infos[agent]["goal"]` (lga's `nav_v0` hands each agent
its landmark there); for another env pass `goal=` a reader `(agent, observation, info) -> [G]`
(e.g. `lga.data.spread.assigned_landmarks` for mpe2's spread). Where the decoder reads the goal
relative to the agent, the agent's position comes from `position=` (default: observation[2:4],
the own position in lga's and mpe2's layouts).

`export_policy(run, path)` writes the same computation as a `torch.export` program (.pt2), which
`torch.export.load(path).module()(obs, goal, position)` runs with torch alone: obs [B, N, ...]
as the env gives them, goal and position [B, N, G] absolute, float32 -> actions [B, N, A]
(float32) or [B, N] (int64 indices). TorchScript, the older format, is deprecated in the torch
this project pins; `torch.export` is its successor.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from lga import __version__
from lga.errors import InputError
from lga.io import atomic_write
from lga.models import GaussianPolicy, Inputs

Reader = Callable[[str, Any, dict[str, Any]], Any]  # (agent, its observation, its info) -> array
EXPORT_META = "lga.json"  # the export's description, stored inside the .pt2 file


def info_goal(agent: str, observation: Any, info: dict[str, Any]) -> Any:
    """The goal lga's envs hand each agent: infos[agent]["goal"].

    Args:
        agent: the agent's name.
        observation: not read.
        info: the agent's info dict.

    Returns:
        [G] the agent's goal.

    Raises:
        InputError: the info has no "goal" (pass Policy(goal=...) for such an env).
    """
    try:
        return info["goal"]
    except (KeyError, TypeError):
        raise InputError(f"infos[{agent!r}] has no 'goal'; this env does not hand out goals, so tell the "
                         "policy each agent's: Policy.load(run, goal=lambda agent, obs, info: ...)") from None


def own_position(agent: str, observation: Any, info: dict[str, Any]) -> Any:
    """The agent's own position in lga's and mpe2's observation layouts: observation[2:4].

    Args:
        agent: not read.
        observation: the agent's observation (own velocity, own position, ...).
        info: not read.

    Returns:
        [2] the position.
    """
    return np.asarray(observation)[2:4]


class DeployedPolicy(nn.Module):
    """The deterministic policy on raw tensors, the computation `Policy` and the export share:
    (obs [B, N, ...], goal [B, N, G], position [B, N, G]) -> actions [B, N, A] or [B, N].

    An egocentric-image decoder (lga generate --obs image) renders its images from lga's vector
    observation, as in evaluation; any other reads the observation as it is.
    """

    def __init__(self, model: GaussianPolicy) -> None:
        super().__init__()
        self.model = model
        self.spec = model.spec
        if self.spec.feature_dim and self.spec.render is None:
            raise InputError("policy: this decoder reads features beside its observations, which a "
                             "PettingZoo observation does not carry apart; use lga.models directly")

    def forward(self, obs: torch.Tensor, goal: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        p = next(self.model.parameters())
        goal, position = goal.to(p.dtype), position.to(p.dtype)
        if self.spec.render is not None:
            return self.model.act(obs, goal)
        if not self.spec.image:
            obs = obs.to(p.dtype)
        return self.model.mean_action(Inputs(obs, None, goal - position if self.spec.relative_goal else goal))


class Policy:
    """A trained decoder as a PettingZoo parallel policy: `policy(observations, infos) -> actions`.

    Args:
        model: the trained decoder (a run's `run.model`).
        goal: reads an agent's goal, `(agent, observation, info) -> [G]` absolute; default
            `infos[agent]["goal"]`.
        position: reads an agent's position (for a decoder of relative goals); default
            observation[2:4].
    """

    def __init__(self, model: GaussianPolicy, goal: Reader = info_goal,
                 position: Reader = own_position) -> None:
        from lga.checkpoints import check_finite

        check_finite(model, "policy")
        self.deployed = DeployedPolicy(model.eval())
        self.goal, self.position = goal, position

    @classmethod
    def load(cls, run: str | Path | Any, goal: Reader = info_goal, position: Reader = own_position) -> Policy:
        """The policy of a finished run folder (or a loaded lga.Run).

        Args:
            run: the run folder, or a Run.
            goal: as for Policy.
            position: as for Policy.

        Returns:
            The policy.
        """
        from lga.api import load

        return cls(load(run).model, goal=goal, position=position)

    @property
    def spec(self) -> Any:
        """The decoder's DecoderSpec (what it reads and writes)."""
        return self.deployed.spec

    @torch.no_grad()
    def actions(self, obs: Any, goal: Any, position: Any) -> np.ndarray:
        """Batched actions: obs [B, N, ...], goal and position [B, N, G] -> [B, N, A] float32 or
        [B, N] int64.

        Args:
            obs: the observations (arrays or tensors).
            goal: each agent's absolute goal.
            position: each agent's position (not read for a decoder of absolute goals).

        Returns:
            The decoder's deterministic actions, unclipped (lga's env clips them to [-1, 1]).
        """
        def tensor(x: Any) -> torch.Tensor:
            t = torch.as_tensor(np.asarray(x))
            return t if t.dtype == torch.uint8 else t.float()
        out = self.deployed(tensor(obs), tensor(goal), tensor(position))
        return out.numpy().astype(np.int64 if self.spec.discrete else np.float32)

    def __call__(self, observations: dict[str, Any], infos: dict[str, Any]) -> dict[str, Any]:
        agents = list(observations)
        infos = infos or {}
        obs = np.stack([np.asarray(observations[a]) for a in agents])[None]  # [1, N, ...]
        goal = np.stack([np.asarray(self.goal(a, observations[a], infos.get(a, {})), dtype=np.float32)
                         for a in agents])[None]  # [1, N, G]
        position = np.stack([np.asarray(self.position(a, observations[a], infos.get(a, {})), dtype=np.float32)
                             for a in agents])[None] if self.spec.relative_goal else np.zeros_like(goal)
        if goal.shape[-1] != self.spec.goal_dim:
            raise InputError(f"goal: the readers give goals of {goal.shape[-1]} dimensions; the decoder "
                             f"reads {self.spec.goal_dim}")
        acts = self.actions(obs, goal, position)[0]
        if self.spec.discrete:
            return {a: int(u) for a, u in zip(agents, acts, strict=True)}
        return {a: u for a, u in zip(agents, acts, strict=True)}


def export_policy(run: str | Path | Any, path: str | Path, agents: int | None = None) -> Path:
    """Write a run's deterministic policy as a `torch.export` program that needs torch alone.

    The program takes (obs [B, N, ...], goal [B, N, G], position [B, N, G]) float32 (uint8 for
    image observations) for any batch B, and returns DeployedPolicy's actions. The run's spec
    and the input layout are stored in the file as "lga.json" (torch.export.load(path,
    extra_files={"lga.json": ""})).

    Args:
        run: a finished run folder, or a Run.
        path: the file to write (.pt2), atomically.
        agents: N of the inputs (default: the run's N); the program's N is fixed.

    Returns:
        The path written.

    Raises:
        InputError: a decoder that reads features beside its observations.
    """
    from lga.api import load

    loaded = load(run)
    n = agents or int(loaded.info["data"]["n_agents"])
    model = copy.deepcopy(loaded.model).eval().requires_grad_(False)  # a program of inference alone
    deployed = DeployedPolicy(model)
    spec = deployed.spec
    obs_shape = tuple(spec.obs_shape) if spec.render is None else (4 + 2 * (n - 1),)
    obs_dtype = torch.uint8 if spec.image and spec.render is None else torch.float32
    example = (torch.zeros((2, n, *obs_shape), dtype=obs_dtype), torch.zeros(2, n, spec.goal_dim),
               torch.zeros(2, n, spec.goal_dim))
    batch = torch.export.Dim("batch", min=1, max=2**20)
    with torch.no_grad():
        program = torch.export.export(deployed, example, dynamic_shapes=({0: batch}, {0: batch}, {0: batch}))
    meta = {"lga": __version__, "inputs": {"obs": [None, n, *obs_shape], "goal": [None, n, spec.goal_dim],
                                           "position": [None, n, spec.goal_dim]},
            "obs_dtype": str(obs_dtype).removeprefix("torch."), "decoder": spec.to_dict(),
            "actions": "int64 indices [B, N]" if spec.discrete else f"float32 [B, N, {spec.action_dim}]"}
    path = Path(path)
    with atomic_write(path) as f:
        torch.export.save(program, f, extra_files={EXPORT_META: json.dumps(meta, sort_keys=True)})
    return path
