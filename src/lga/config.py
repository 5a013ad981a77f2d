"""Configuration dataclasses: every default of the environment, the expert, the decoder and
training, each field documented where it is declared (the CLI's --help is built from these).

Grid-level settings live with the grid (`lga.experiments.grid.GridConfig`); the named training
presets are `preset_config`.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

MethodName = Literal["bc", "oracle", "lga", "hard-em", "hard-em-viterbi"]
PresetName = Literal["default", "paper", "episode", "step"]
Posterior = Literal["step", "episode", "chain"]
Covariance = Literal["diag", "full"]
Device = Literal["cpu", "cuda"]
Scenario = Literal["static", "swap", "moving", "relay"]

METHODS: tuple[MethodName, ...] = ("bc", "oracle", "lga", "hard-em", "hard-em-viterbi")
PRESETS: tuple[PresetName, ...] = ("default", "paper", "episode", "step")
LGA_ONLY_PRESETS: tuple[PresetName, ...] = ("paper", "episode", "step")  # lga's posterior ablations
SCENARIOS: tuple[Scenario, ...] = ("static", "swap", "moving", "relay")


def opt(default: Any, help: str, flag: str | None = None) -> Any:
    """A dataclass field with its help text (and, optionally, a CLI flag other than its name).

    Args:
        default: the field's default (immutable: a frozen dataclass instance or tuple at most).
        help: the --help text of its option (lga.options).
        flag: the option's name without "--" and with underscores (e.g. "agents"); None: the
            field's name.

    Returns:
        A dataclasses.field with metadata {"help", "flag"}.
    """
    return field(default=default, metadata={"help": help, "flag": flag})


@dataclass(frozen=True)
class EnvConfig:
    """Goal-conditioned cooperative navigation; physics constants are mpe2 1.1.1 simple_spread_v3."""

    n_agents: int = opt(3, "number of agents N", flag="agents")
    n_goals: int = opt(3, "number of landmarks K (K >= N)", flag="goals")
    horizon: int = opt(25, "steps per episode H")
    dt: float = opt(0.1, "physics time step (mpe2)")
    damping: float = opt(0.25, "velocity damping per step (mpe2)")
    mass: float = opt(1.0, "agent mass (mpe2)")
    sensitivity: float = opt(5.0, "force per unit of action (mpe2 scales the action by 5)")
    agent_radius: float = opt(0.15, "agent radius; contact below twice this distance (mpe2)")
    contact_force: float = opt(100.0, "contact force constant (mpe2)")
    contact_margin: float = opt(1e-3, "contact softness (mpe2)")
    arena: float = opt(1.0, "starts and landmarks are uniform in [-arena, arena]^2")
    collision_penalty: float = opt(1.0, "reward lost per other agent in contact")
    success_radius: float = opt(0.1, "'reached' means within this distance at the last step")
    # Goal dynamics (lga.env.scenarios). Each scenario reads only its own parameters below.
    scenario: Scenario = opt("static", "goal dynamics: static (the paper's), swap, moving or relay "
                                       "(relay: --goals 2N and --horizon 50 unless given)")
    swap_rate: float = opt(0.05, "swap: chance per step that two agents, chosen uniformly, "
                                 "exchange landmarks")
    speed_min: float = opt(0.1, "moving: slowest landmark speed (units/s; drawn per landmark)")
    speed_max: float = opt(0.4, "moving: fastest landmark speed (units/s)")
    relay_radius: float = opt(0.1, "relay: an agent this close to its landmark turns to its next one")
    relay_bonus: float = opt(5.0, "relay: reward for each arrival at a landmark (so visiting beats "
                                  "hovering near the first one)")
    relay_separation: float = opt(0.3, "relay: landmarks are drawn at least this far apart, so "
                                       "arriving at one is never arriving at another")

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
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario={self.scenario!r}: choose one of {', '.join(SCENARIOS)}")
        if not 0 <= self.swap_rate <= 1:
            raise ValueError(f"swap_rate={self.swap_rate}: a probability per step, use a value in [0, 1]")
        if not 0 <= self.speed_min <= self.speed_max:
            raise ValueError(f"speed_min={self.speed_min}, speed_max={self.speed_max}: need "
                             "0 <= --speed-min <= --speed-max")
        if self.speed_max * self.dt >= 2 * self.arena:
            raise ValueError(f"speed_max={self.speed_max}: a landmark would cross the arena in one "
                             f"step; use --speed-max below {2 * self.arena / self.dt:g}")
        if not self.relay_radius > 0:
            raise ValueError(f"relay_radius={self.relay_radius}: must be > 0")
        if self.relay_separation < 0:
            raise ValueError(f"relay_separation={self.relay_separation}: must be >= 0")
        per_agent, rest = divmod(self.n_goals, self.n_agents)
        if self.scenario == "relay" and (per_agent < 2 or rest):
            # Each agent owns its own landmarks, so the assignment is injective at every step.
            raise ValueError(
                f"scenario relay: n_goals={self.n_goals} must be a multiple m >= 2 of "
                f"n_agents={self.n_agents} (each agent visits its own m landmarks in turn); use "
                f"--goals {2 * self.n_agents}")
        # Expected close pairs of K uniform landmarks (Poisson approximation): above 4, fewer
        # than 2 % of draws are separated and placing them by rejection takes too long.
        pairs = self.n_goals * (self.n_goals - 1) / 2
        close = pairs * math.pi * self.relay_separation**2 / (2 * self.arena) ** 2
        if self.scenario == "relay" and close > 4:
            fit = 2 * self.arena * math.sqrt(4 / (pairs * math.pi))
            raise ValueError(f"scenario relay: {self.n_goals} landmarks at least "
                             f"relay_separation={self.relay_separation} apart are too hard to draw "
                             f"in the arena; use --relay-separation {math.floor(fit * 100) / 100} or less")

    @property
    def obs_dim(self) -> int:
        """Own velocity (2), own position (2), other agents' relative positions (2 (N-1))."""
        return 4 + 2 * (self.n_agents - 1)

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-able dict (dataset metadata, config.json).

        Returns:
            {field: value}, nested dataclasses as dicts.
        """
        return asdict(self)


@dataclass(frozen=True)
class ExpertConfig:
    """Scripted PD expert with short-range repulsion; gains chosen by a grid search on
    success rate and collisions (see DESIGN.md).
    """

    kp: float = opt(8.0, "expert: gain on the offset to the landmark")
    kd: float = opt(2.0, "expert: gain on the velocity")
    repulse_radius: float = opt(0.7, "expert: other agents closer than this push it away")
    repulse_gain: float = opt(1.5, "expert: strength of that push")
    settle_radius: float = opt(0.2, "expert: avoidance fades out this close to its own landmark")
    contact_range: float = opt(0.4, "expert: neighbours closer than this push the settling point away")
    settle_shift: float = opt(0.09, "expert: how far off its landmark a crowded agent may settle")
    noise: float = opt(0.1, "std of Gaussian noise added to the demonstrated action")

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-able dict (dataset metadata, config.json).

        Returns:
            {field: value}, nested dataclasses as dicts.
        """
        return asdict(self)


@dataclass(frozen=True)
class ModelConfig:
    """Gaussian decoder f_phi(o, g) -> (mu, Sigma): an MLP, Appendix C (2 x 256 hidden units)."""

    hidden: int = opt(256, "decoder: units per hidden layer")
    layers: int = opt(2, "decoder: hidden layers")
    covariance: Covariance = opt("diag", "decoder: diagonal or full action covariance")
    min_std: float = opt(0.05, "decoder: floor on the action std, so the likelihood stays bounded")

    def __post_init__(self) -> None:
        if self.covariance not in ("diag", "full"):
            raise ValueError(f"covariance={self.covariance!r}: use 'diag' or 'full'")
        if self.min_std <= 0:
            raise ValueError(f"min_std={self.min_std}: must be > 0")
        if self.hidden < 1 or self.layers < 1:
            raise ValueError(f"hidden={self.hidden}, layers={self.layers}: both must be at least 1")


def default_threads() -> int:
    """Torch CPU threads when none are given: OMP_NUM_THREADS if set, else 1.

    One thread by measurement: the decoder's ops are small, and on a shared 2-core machine two
    threads made a 500-demonstration run 7.2x slower (201.9 s against 27.9 s, issue 10).

    Returns:
        OMP_NUM_THREADS when it is a positive integer, else 1.
    """
    text = os.environ.get("OMP_NUM_THREADS", "")
    return int(text) if text.isdigit() and int(text) >= 1 else 1


@dataclass(frozen=True)
class TrainConfig:
    """How one method is trained. `iterations` are EM steps for lga and hard-em, and rounds of
    the same fixed-length M-step for bc and oracle.
    """

    method: MethodName = opt("lga", "learning method")
    preset: PresetName = opt("default", "named defaults: default, or paper (Appendix C verbatim)")
    iterations: int = opt(10, "EM steps (M-step rounds for bc and oracle); the least, with max_iterations")
    max_iterations: int | None = opt(None, "go on past `iterations` while more than settle_tol of the "
                                           "(step, agent) assignments still change, up to this many")
    settle_tol: float = opt(0.002, "share of (step, agent) argmax goals changing between E-steps "
                                   "below which the assignment counts as settled")
    steps_per_iteration: int = opt(200, "Adam updates per M-step (when tol is unset)")
    step_epochs: float | None = opt(None, "cap those updates at this many passes over the (step, agent) "
                                          "pairs: on little data a decoder fitted longer memorises each "
                                          "observation's action and stops telling goals apart")
    final_fit: bool = opt(False, "after EM stops, one more E-step and an M-step that tops the run's "
                                 "Adam updates up to iterations x steps_per_iteration, what bc and "
                                 "oracle get (step_epochs guards EM, not the final decoder)")
    tol: float | None = opt(None, "paper: repeat M-step epochs until the loss improves by less")
    max_epochs_per_iteration: int = opt(20, "cap on a tol-driven M-step, in epochs")
    lr: float = opt(1e-3, "Adam learning rate")
    batch_size: int = opt(512, "rows per Adam update")
    posterior: Posterior = opt("chain", "lga: E-step per step (eq. 7), tied over each episode, or a "
                                          "chain over steps with switch rate eps (needs one goal per agent)")
    one_goal_per_agent: bool = opt(True, "lga: posterior over injective agent -> goal maps")
    update_prior: bool = opt(False, "lga: M-step for the goal prior theta (else it stays uniform)")
    candidates: int | None = opt(4, "goals scored per (episode, agent) where K > prune_above: the C an "
                                    "agent comes nearest to (no labels read); unset: all K")
    prune_above: int = opt(8, "score every goal (exact) while K is at most this (runs from before "
                              "this field: 0, pruning whenever candidates < K)")
    m_step_balance: float | None = opt(None, "EM: each M-step makes at least this share of the E-step's "
                                             "scored (step, agent, goal) rows in updates of batch_size, "
                                             "so many agents' long E-steps get M-steps to match")
    outlier_rate: float = opt(0.05, "lga: the E-step scores each action as the decoder's with this "
                                    "share of off-model actions (uniform over the actions' range), so "
                                    "one badly predicted step cannot make the posterior jump; 0: the "
                                    "decoder alone (the paper preset)")
    rescore_every: int = opt(1, "lga chain: an episode whose posterior has settled (the same argmax as "
                                "when last scored, every real step's max lambda >= 0.999) is re-scored "
                                "only every this many E-steps, keeping its argmax until then; 1: always")
    switch_rate: float = opt(0.05, "lga chain / hard-em-viterbi: switch rate eps per step to start from")
    learn_switch_rate: bool = opt(True, "lga chain / hard-em-viterbi: eps's M-step from the expected "
                                        "(or Viterbi) switch count; else eps stays fixed")
    restarts: int = opt(1, "EM: initialisations tried, each for restart_iterations EM steps; training "
                           "goes on from the one of highest log evidence (labels are never read)")
    restart_iterations: int = opt(5, "EM: steps each restart runs before the choice")
    seed: int = opt(0, "seed of initialisation and minibatch order")
    threads: int = opt(1, "torch CPU threads (results are bit-identical only at equal threads)")
    device: Device = opt("cpu", "where the decoder trains")
    model: ModelConfig = opt(ModelConfig(), "the decoder")

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method={self.method!r}: choose one of {', '.join(METHODS)}")
        if self.preset not in PRESETS:
            raise ValueError(f"preset={self.preset!r}: choose one of {', '.join(PRESETS)}")
        if self.posterior not in ("step", "episode", "chain"):
            raise ValueError(f"posterior={self.posterior!r}: use 'step', 'episode' or 'chain'")
        if self.posterior == "chain" and not self.one_goal_per_agent:
            raise ValueError("posterior='chain' is a chain over one-goal-per-agent maps; drop "
                             "--no-one-goal-per-agent or use --posterior step")
        if self.posterior == "chain" and self.update_prior:
            raise ValueError("posterior='chain' has its own prior over maps; drop --update-prior")
        if not 0 <= self.outlier_rate < 1:
            raise ValueError(f"outlier_rate={self.outlier_rate}: a share of actions, use [0, 1)")
        if not 0 <= self.switch_rate < 1:
            raise ValueError(f"switch_rate={self.switch_rate}: a probability per step, use [0, 1)")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device={self.device!r}: use cpu or cuda")
        for name in ("iterations", "steps_per_iteration", "batch_size", "max_epochs_per_iteration",
                     "threads", "restarts", "restart_iterations", "rescore_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)}: must be at least 1")
        if self.max_iterations is not None and self.max_iterations < self.iterations:
            raise ValueError(f"max_iterations={self.max_iterations} < iterations={self.iterations}: "
                             "give a cap of at least iterations, or none")
        if self.candidates is not None and self.candidates < 1:
            raise ValueError(f"candidates={self.candidates}: must be at least 1 (or unset for all goals)")
        if self.prune_above < 0:
            raise ValueError(f"prune_above={self.prune_above}: must be >= 0")
        if self.m_step_balance is not None and not self.m_step_balance > 0:
            raise ValueError(f"m_step_balance={self.m_step_balance}: must be > 0 (or unset)")
        if self.step_epochs is not None and not self.step_epochs > 0:
            raise ValueError(f"step_epochs={self.step_epochs}: must be > 0 (or unset for no cap)")
        if not 0 <= self.settle_tol < 1:
            raise ValueError(f"settle_tol={self.settle_tol}: a share, use [0, 1)")
        if not self.lr > 0:
            raise ValueError(f"lr={self.lr}: must be > 0")
        if self.tol is not None and not self.tol > 0:
            raise ValueError(f"tol={self.tol}: must be > 0 (or unset for fixed-length M-steps)")
        if self.seed < 0:
            raise ValueError(f"seed={self.seed}: must be >= 0")

    def candidate_count(self, n_goals: int) -> int | None:
        """How many goals the E-step scores per (episode, agent) on data with K goals.

        Args:
            n_goals: K.

        Returns:
            `candidates`, or None (every goal: exact) when it is unset or K <= prune_above.
        """
        return None if self.candidates is None or n_goals <= self.prune_above else self.candidates

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-able dict (dataset metadata, config.json).

        Returns:
            {field: value}, nested dataclasses as dicts.
        """
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """The configuration `to_dict` wrote (config.json's "train").

        Args:
            d: TrainConfig fields, "model" a dict of ModelConfig fields (absent: the default).

        Returns:
            The TrainConfig; an unknown field is a TypeError, an invalid value a ValueError.
        """
        d = dict(d)
        d["model"] = ModelConfig(**d.get("model", {}))
        return cls(**d)


def scenario_defaults(scenario: Scenario, n_agents: int = EnvConfig.n_agents) -> dict[str, Any]:
    """The EnvConfig values a scenario recommends where the user gives none (`lga generate
    --scenario relay` uses them): relay needs K = 2N landmarks (two per agent) and 50 steps to
    visit them more than once; the other scenarios keep the paper's K = N and H = 25.

    Args:
        scenario: the goal dynamics.
        n_agents: N, for relay's K = 2N.

    Returns:
        {"n_goals": 2N, "horizon": 50} for relay, {} for the others.
    """
    if scenario == "relay":
        return {"n_goals": 2 * n_agents, "horizon": 50}
    return {}


def scenario_config(scenario: Scenario = "static", **fields: Any) -> EnvConfig:
    """The EnvConfig of `scenario`: its recommended defaults, then `fields` on top.

    `scenario_config()` is `EnvConfig()`, the paper's static task.

    Args:
        scenario: the goal dynamics.
        **fields: other EnvConfig fields; they win over the scenario's defaults.

    Returns:
        The EnvConfig (its checks apply: an invalid combination is a ValueError).
    """
    defaults = scenario_defaults(scenario, fields.get("n_agents", EnvConfig.n_agents))
    return EnvConfig(scenario=scenario, **{**defaults, **fields})


EM_METHODS: tuple[MethodName, ...] = ("lga", "hard-em", "hard-em-viterbi")

# What the default preset adds for the methods that infer the assignment (DESIGN.md, ablation):
# M-steps capped at 7 passes over the data (little data: a decoder fitted longer memorises each
# observation's action and stops telling goals apart), and EM that goes on past 10 steps while
# more than 0.2 % of the assignment still changes, up to 30 (switching goals settle slowly);
# once EM stops, a final fit gives the decoder the updates bc and oracle get (on 20
# demonstrations the capped M-steps add up to an eighth of them).
EM_DEFAULTS: dict[str, Any] = dict(step_epochs=7.0, max_iterations=30, final_fit=True, m_step_balance=0.125)


def preset_config(method: MethodName, preset: PresetName = "default", **overrides: Any) -> TrainConfig:
    """The training configuration of a named preset; `paper` is Appendix C verbatim.

    default: the TrainConfig defaults (lga's chain posterior with a learned switch rate), plus
    EM_DEFAULTS for the EM methods. episode / step: the same with lga's posterior tied over the
    episode or per step (the ablations of the chain).

    Args:
        method: the method.
        preset: "default", "paper", "episode" or "step".
        **overrides: TrainConfig fields on top of the preset's.

    Returns:
        The TrainConfig (its checks apply: an invalid value is a ValueError).
    """
    base: dict[str, Any] = {}
    if preset == "paper":
        # Appendix C: 200 EM steps, per-step mean-field E-step (7), M-step (8) with Adam at
        # 5e-4 repeated until the improvement drops below 1e-4.
        base = dict(iterations=200, tol=1e-4, lr=5e-4, posterior="step",
                    one_goal_per_agent=False, update_prior=False, outlier_rate=0.0)
    else:
        base = dict(EM_DEFAULTS) if method in EM_METHODS else {}
        if preset in ("episode", "step"):
            base["posterior"] = preset
    return TrainConfig(method=method, preset=preset, **{**base, **overrides})
