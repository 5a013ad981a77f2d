"""Configuration dataclasses: the one place where every default lives."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class EnvConfig:
    """Goal-conditioned cooperative navigation; physics constants are mpe2 1.1.1 simple_spread_v3."""

    n_agents: int = 3
    n_goals: int = 3
    horizon: int = 25
    dt: float = 0.1
    damping: float = 0.25
    mass: float = 1.0
    sensitivity: float = 5.0  # mpe2 scales the physical action by 5 (agent.accel is None)
    agent_radius: float = 0.15
    contact_force: float = 100.0
    contact_margin: float = 1e-3
    arena: float = 1.0  # starts are uniform in [-arena, arena]^2
    collision_penalty: float = 1.0  # reward lost per other agent in contact
    success_radius: float = 0.1  # "reached" means within this distance at the last step

    def __post_init__(self) -> None:
        if self.n_agents < 2:
            raise ValueError(f"n_agents={self.n_agents}: need at least 2 agents (use --agents 2 or more)")
        if self.n_goals < 1:
            raise ValueError(f"n_goals={self.n_goals}: need at least 1 goal (use --goals 1 or more)")
        if self.n_goals < self.n_agents:
            raise ValueError(
                f"n_goals={self.n_goals} < n_agents={self.n_agents}: each agent needs its own "
                "landmark (one-goal-per-agent assignment); use --goals >= --agents"
            )
        if self.horizon < 1:
            raise ValueError(f"horizon={self.horizon}: must be at least 1")

    @property
    def obs_dim(self) -> int:
        """Own velocity (2), own position (2), other agents' relative positions (2 (N-1))."""
        return 4 + 2 * (self.n_agents - 1)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class ExpertConfig:
    """Scripted PD expert with short-range repulsion; gains chosen by a grid search on
    success rate and collisions (see DESIGN.md)."""

    kp: float = 8.0
    kd: float = 2.0
    repulse_radius: float = 0.7
    repulse_gain: float = 1.5
    settle_radius: float = 0.2  # avoidance fades out this close to the agent's own landmark
    contact_range: float = 0.4  # neighbours closer than this push the settling point away
    settle_shift: float = 0.09  # how far off its landmark a crowded agent may settle
    noise: float = 0.1  # std of Gaussian noise added to the demonstrated action

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)
