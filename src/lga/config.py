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


@dataclass(frozen=True)
class ModelConfig:
    """Gaussian decoder f_phi(o, g) -> (mu, Sigma): an MLP, Appendix C (2 x 256 hidden units)."""

    hidden: int = 256
    layers: int = 2
    covariance: str = "diag"  # "diag" or "full"
    min_std: float = 0.05  # variance floor: the likelihood cannot collapse onto one action

    def __post_init__(self) -> None:
        if self.covariance not in ("diag", "full"):
            raise ValueError(f"covariance={self.covariance!r}: use 'diag' or 'full'")
        if self.min_std <= 0:
            raise ValueError(f"min_std={self.min_std}: must be > 0")


METHODS = ("bc", "oracle", "lga", "hard-em")
PRESETS = ("default", "paper")


@dataclass(frozen=True)
class TrainConfig:
    """How one method is trained. `iterations` are EM steps (epochs for bc and oracle)."""

    method: str = "lga"
    preset: str = "default"
    iterations: int = 10
    steps_per_iteration: int = 200  # M-step length (Adam updates) when `tol` is None
    tol: float | None = None  # paper: repeat M-step epochs until the loss improves by < tol
    max_epochs_per_iteration: int = 20  # cap on a tol-driven M-step
    lr: float = 1e-3
    batch_size: int = 512
    posterior: str = "episode"  # lga: "step" (eq. 7 per step) or "episode" (tied over an episode)
    one_goal_per_agent: bool = True  # lga: posterior over injective agent -> goal maps
    update_prior: bool = False  # lga: M-step for theta; default keeps theta uniform
    seed: int = 0
    threads: int = 2  # torch CPU threads, fixed so the same seed gives the same weights
    device: str = "cpu"
    model: ModelConfig = ModelConfig()

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method={self.method!r}: choose one of {', '.join(METHODS)}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset={self.preset!r}: choose one of {', '.join(PRESETS)}")
        if self.posterior not in ("step", "episode"):
            raise ValueError(f"posterior={self.posterior!r}: use 'step' or 'episode'")
        if self.iterations < 1 or self.batch_size < 1 or self.steps_per_iteration < 1:
            raise ValueError("iterations, steps_per_iteration and batch_size must be at least 1")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        d["model"] = ModelConfig(**d.get("model", {}))
        return cls(**d)


def preset_config(method: str, preset: str = "default", **overrides: Any) -> TrainConfig:
    """The training configuration of a named preset; `paper` is Appendix C verbatim."""
    if preset == "paper":
        # Appendix C: 200 EM steps, per-step mean-field E-step (7), M-step (8) with Adam at
        # 5e-4 repeated until the improvement drops below 1e-4.
        base = dict(iterations=200, tol=1e-4, lr=5e-4, posterior="step",
                    one_goal_per_agent=False, update_prior=False)
    else:
        base = {}
    return TrainConfig(method=method, preset=preset, **{**base, **overrides})
