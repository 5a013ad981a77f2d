"""lga's navigation env under PettingZoo's module conventions, as mpe2's envs have them:
`parallel_env()`, `env()` (the AEC form, wrapped as PettingZoo's own envs are) and `raw_env()`
(the AEC form unwrapped). Importing this module registers them in PettingZoo's registry as
``lga/Nav-v0``: `pettingzoo.make("parallel", "lga/Nav-v0", goal_in_obs=True)`.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from pettingzoo import AECEnv
from pettingzoo.utils import parallel_to_aec, wrappers

from lga.config import EnvConfig
from lga.env.pettingzoo import NavParallelEnv

ENV_ID = "lga/Nav-v0"


def parallel_env(max_cycles: int | None = None, goal_in_obs: bool = False, render_mode: str | None = None,
                 config: EnvConfig | None = None, **fields: Any) -> NavParallelEnv:
    """The parallel env.

    Args:
        max_cycles: steps per episode (PettingZoo's name for EnvConfig.horizon).
        goal_in_obs: append each agent's own goal relative to it to its observation.
        render_mode: None or "rgb_array".
        config: the environment (default: the paper's task); `fields` override its fields,
            e.g. n_agents=4, scenario="swap".
        **fields: EnvConfig fields.

    Returns:
        A `NavParallelEnv`.
    """
    cfg = replace(config or EnvConfig(), **fields)
    if max_cycles is not None:
        cfg = replace(cfg, horizon=int(max_cycles))
    return NavParallelEnv(cfg, render_mode=render_mode, goal_in_obs=goal_in_obs)


def raw_env(**kwargs: Any) -> AECEnv:
    """The AEC form of `parallel_env(**kwargs)`, unwrapped.

    Args:
        **kwargs: parallel_env's arguments (max_cycles, goal_in_obs, render_mode, config,
            EnvConfig fields).

    Returns:
        An AECEnv.
    """
    return parallel_to_aec(parallel_env(**kwargs))


def env(**kwargs: Any) -> AECEnv:
    """The AEC form, with PettingZoo's usual wrappers (actions clipped to the box, call order
    enforced).

    Args:
        **kwargs: parallel_env's arguments (max_cycles, goal_in_obs, render_mode, config,
            EnvConfig fields).

    Returns:
        An AECEnv.
    """
    return wrappers.OrderEnforcingWrapper(wrappers.ClipOutOfBoundsWrapper(raw_env(**kwargs)))


def register() -> None:
    """Register ``lga/Nav-v0`` (both forms) in PettingZoo's registry, once."""
    from pettingzoo import aec_registry, parallel_registry
    from pettingzoo import register as pz_register

    if ENV_ID not in parallel_registry:
        pz_register("parallel", ENV_ID, entry_point=f"{__name__}:parallel_env")
    if ENV_ID not in aec_registry:
        pz_register("aec", ENV_ID, entry_point=f"{__name__}:env")


register()
