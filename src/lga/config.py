"""Configuration dataclasses: every default of the environment, the expert, the decoder and
training, each field documented where it is declared (the CLI's --help is built from these).

Grid-level settings live with the grid (`lga.experiments.grid.GridConfig`); the named training
presets are `preset_config`.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field, fields
from typing import Any, Literal

MethodName = Literal["bc", "oracle", "oracle-nll", "lga", "hard-em", "hard-em-viterbi"]
PresetName = Literal["default", "paper", "episode", "step", "one-goal"]
Posterior = Literal["step", "episode", "chain"]
Covariance = Literal["diag", "full"]
Device = Literal["cpu", "cuda"]
Scenario = Literal["static", "swap", "moving", "relay", "gather", "handoff", "late"]

METHODS: tuple[MethodName, ...] = ("bc", "oracle", "oracle-nll", "lga", "hard-em", "hard-em-viterbi")
ORACLES: tuple[MethodName, ...] = ("oracle", "oracle-nll")  # the methods that read the hidden labels
PRESETS: tuple[PresetName, ...] = ("default", "paper", "episode", "step", "one-goal")
LGA_ONLY_PRESETS: tuple[PresetName, ...] = ("paper", "episode", "step", "one-goal")  # lga's ablations
SCENARIOS: tuple[Scenario, ...] = ("static", "swap", "moving", "relay", "gather", "handoff", "late")


@dataclass(frozen=True)
class Range:
    """The values a numeric field accepts: low <= value <= high, either end open."""

    low: float
    high: float
    low_open: bool = False
    high_open: bool = False

    def problem(self, value: float) -> str:
        """'' when `value` lies in the range, else what it must be ("must be > 0 and <= 10")."""
        if (value > self.low if self.low_open else value >= self.low) and \
                (value < self.high if self.high_open else value <= self.high):
            return ""
        return (f"must be {'>' if self.low_open else '>='} {self.low:g} and "
                f"{'<' if self.high_open else '<='} {self.high:g}")


def opt(default: Any, help: str, flag: str | None = None, bounds: Range | None = None) -> Any:
    """A dataclass field with its help text, optionally a CLI flag other than its name and the
    range its values must lie in (checked by `check_ranges` and, at parsing, by lga.options).
    """
    return field(default=default, metadata={"help": help, "flag": flag, "bounds": bounds})


def check_ranges(config: Any) -> None:
    """Refuse a field value outside its `opt` range (each element of a tuple field): the one check
    of numeric ranges, run by every config's __post_init__ (and so by lga.options.apply).

    Raises:
        ValueError: naming the field, its value and the range.
    """
    for f in fields(config):
        bounds, value = f.metadata.get("bounds"), getattr(config, f.name)
        for v in (value if isinstance(value, tuple) else (value,)):
            if bounds is not None and v is not None and not isinstance(v, bool):
                problem = bounds.problem(v) if math.isfinite(v) else "must be a finite number"
                if problem:
                    raise ValueError(f"{f.name}={value!r}: {problem}")


SEED_MAX = 2**32 - 1
POSITIVE = Range(0, 1e3, low_open=True)
NON_NEGATIVE = Range(0, 1e3)
SHARE = Range(0, 1, high_open=True)  # a probability or share below one


@dataclass(frozen=True)
class EnvConfig:
    """Goal-conditioned cooperative navigation; physics constants are mpe2 1.1.1 simple_spread_v3."""

    n_agents: int = opt(3, "number of agents N", flag="agents", bounds=Range(2, 50))
    n_goals: int = opt(3, "number of landmarks K (K < N: agents share landmarks)", flag="goals",
                       bounds=Range(1, 64))
    horizon: int = opt(25, "steps per episode H", bounds=Range(1, 1000))
    dt: float = opt(0.1, "physics time step (mpe2)", bounds=Range(0, 1, low_open=True))
    damping: float = opt(0.25, "velocity damping per step (mpe2)", bounds=Range(0, 0.999))
    mass: float = opt(1.0, "agent mass (mpe2)", bounds=POSITIVE)
    sensitivity: float = opt(5.0, "force per unit of action (mpe2 scales the action by 5)",
                             bounds=NON_NEGATIVE)
    agent_radius: float = opt(0.15, "agent radius; contact below twice this distance (mpe2)",
                              bounds=Range(0, 10))
    contact_force: float = opt(100.0, "contact force constant (mpe2)", bounds=Range(0, 1e6))
    contact_margin: float = opt(1e-3, "contact softness (mpe2)", bounds=Range(0, 10, low_open=True))
    arena: float = opt(1.0, "starts and landmarks are uniform in [-arena, arena]^2", bounds=POSITIVE)
    collision_penalty: float = opt(1.0, "reward lost per other agent in contact", bounds=NON_NEGATIVE)
    success_radius: float = opt(0.1, "'reached' means within this distance at the last step", bounds=POSITIVE)
    # Goal dynamics (lga.env.scenarios). Each scenario reads only its own parameters below.
    scenario: Scenario = opt("static", "goal dynamics: static (the paper's), swap, moving, relay, "
                                       "gather, handoff or late (relay: --goals 2N --horizon 50, "
                                       "gather: --agents 6 --goals 2, handoff: --goals N+1 --horizon 50 "
                                       "unless given)")
    swap_rate: float = opt(0.05, "swap: chance per step that two agents, chosen uniformly, "
                                 "exchange landmarks", bounds=Range(0, 1))
    speed_min: float = opt(0.1, "moving: slowest landmark speed (units/s; drawn per landmark)",
                           bounds=NON_NEGATIVE)
    speed_max: float = opt(0.4, "moving: fastest landmark speed (units/s)", bounds=NON_NEGATIVE)
    relay_radius: float = opt(0.1, "relay: an agent this close to its landmark turns to its next one",
                              bounds=POSITIVE)
    relay_bonus: float = opt(5.0, "relay: reward for each arrival at a landmark (so visiting beats "
                                  "hovering near the first one)", bounds=NON_NEGATIVE)
    relay_separation: float = opt(0.3, "relay, handoff: landmarks are drawn at least this far apart, so "
                                       "arriving at one is never arriving at another", bounds=NON_NEGATIVE)
    gather_mix: float = opt(0.5, "gather: share of agents whose landmark is drawn uniformly and "
                                 "independently; the others keep a balanced map (every landmark held "
                                 "by floor(N/K) or ceil(N/K) of them)", bounds=Range(0, 1))
    handoff_rate: float = opt(0.3, "handoff: chance that an arriving agent turns to a landmark another "
                                   "agent holds, where one does (else to one nobody holds)",
                              bounds=Range(0, 1))
    commit_delay: int = opt(6, "late: steps each agent first drifts toward a point of its own before "
                               "it heads to its landmark", bounds=Range(0, 1000))
    drift_radius: float = opt(0.0, "late: that point is uniform within this distance of the agent's "
                                   "start (0: it waits)", bounds=NON_NEGATIVE)

    def __post_init__(self) -> None:
        check_ranges(self)
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario={self.scenario!r}: choose one of {', '.join(SCENARIOS)}")
        if self.speed_min > self.speed_max:
            raise ValueError(f"speed_min={self.speed_min}, speed_max={self.speed_max}: need "
                             "--speed-min <= --speed-max")
        if self.speed_max * self.dt >= 2 * self.arena:
            raise ValueError(f"speed_max={self.speed_max}: a landmark would cross the arena in one "
                             f"step; use --speed-max below {2 * self.arena / self.dt:g}")
        per_agent, rest = divmod(self.n_goals, self.n_agents)
        if self.scenario == "relay" and (per_agent < 2 or rest):
            # Each agent owns its own landmarks, so the assignment is injective at every step.
            raise ValueError(
                f"scenario relay: n_goals={self.n_goals} must be a multiple m >= 2 of "
                f"n_agents={self.n_agents} (each agent visits its own m landmarks in turn); use "
                f"--goals {2 * self.n_agents}")
        if self.scenario == "handoff" and self.n_goals < 2:
            raise ValueError(f"scenario handoff: n_goals={self.n_goals}; an arriving agent turns to "
                             "another landmark, so give --goals 2 or more")
        if self.scenario == "late" and self.commit_delay >= self.horizon:
            raise ValueError(f"scenario late: commit_delay={self.commit_delay} >= horizon="
                             f"{self.horizon}; the agents would never head to their landmarks: give "
                             f"--commit-delay below {self.horizon}")
        # Expected close pairs of K uniform landmarks (Poisson approximation): above 4, fewer
        # than 2 % of draws are separated and placing them by rejection takes too long.
        pairs = self.n_goals * (self.n_goals - 1) / 2
        close = pairs * math.pi * self.relay_separation**2 / (2 * self.arena) ** 2
        if self.scenario in ("relay", "handoff") and close > 4:
            fit = 2 * self.arena * math.sqrt(4 / (pairs * math.pi))
            raise ValueError(f"scenario {self.scenario}: {self.n_goals} landmarks at least "
                             f"relay_separation={self.relay_separation} apart are too hard to draw "
                             f"in the arena; use --relay-separation {math.floor(fit * 100) / 100} or less")

    @property
    def obs_dim(self) -> int:
        """Own velocity (2), own position (2), other agents' relative positions (2 (N-1))."""
        return 4 + 2 * (self.n_agents - 1)

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-able dict (dataset metadata, config.json)."""
        return asdict(self)


@dataclass(frozen=True)
class ExpertConfig:
    """Scripted PD expert with short-range repulsion; gains chosen by a grid search on
    success rate and collisions (docs/decisions/expert.md).
    """

    kp: float = opt(8.0, "expert: gain on the offset to the landmark", bounds=NON_NEGATIVE)
    kd: float = opt(2.0, "expert: gain on the velocity", bounds=NON_NEGATIVE)
    repulse_radius: float = opt(0.7, "expert: other agents closer than this push it away",
                                bounds=NON_NEGATIVE)
    repulse_gain: float = opt(1.5, "expert: strength of that push", bounds=NON_NEGATIVE)
    settle_radius: float = opt(0.2, "expert: avoidance fades out this close to its own landmark",
                               bounds=NON_NEGATIVE)
    contact_range: float = opt(0.4, "expert: neighbours closer than this push the settling point away",
                               bounds=NON_NEGATIVE)
    settle_shift: float = opt(0.09, "expert: how far off its landmark a crowded agent may settle",
                              bounds=NON_NEGATIVE)
    share_spacing: float = opt(0.35, "expert: agents that share a landmark settle on a ring around it, "
                                     "neighbours this far apart (centre to centre)", bounds=NON_NEGATIVE)
    noise: float = opt(0.1, "std of Gaussian noise added to the demonstrated action", bounds=Range(0, 10))

    def __post_init__(self) -> None:
        check_ranges(self)

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-able dict (dataset metadata, config.json)."""
        return asdict(self)


@dataclass(frozen=True)
class ModelConfig:
    """Gaussian decoder f_phi(o, g) -> (mu, Sigma): an MLP, Appendix C (2 x 256 hidden units)."""

    hidden: int = opt(256, "decoder: units per hidden layer", bounds=Range(1, 4096))
    layers: int = opt(2, "decoder: hidden layers", bounds=Range(1, 8))
    covariance: Covariance = opt("diag", "decoder: diagonal or full action covariance")
    min_std: float = opt(0.05, "decoder: floor on the action std, so the likelihood stays bounded",
                         bounds=Range(0, 10, low_open=True))
    censored: bool = opt(True, "decoder: where the data's actions are clipped, an action on a bound "
                               "scores the probability of reaching it, not a density, and the mean "
                               "action is clipped (the paper preset: off)")

    def __post_init__(self) -> None:
        check_ranges(self)
        if self.covariance not in ("diag", "full"):
            raise ValueError(f"covariance={self.covariance!r}: use 'diag' or 'full'")


def default_threads() -> int:
    """Torch CPU threads when none are given: OMP_NUM_THREADS if set, else 1 (the decoder's ops
    are small, and on a shared machine more threads measured slower: docs/decisions/threads.md).
    """
    text = os.environ.get("OMP_NUM_THREADS", "")
    return int(text) if text.isdigit() and int(text) >= 1 else 1


# K up to which the E-step scores every goal exactly; beyond, TrainConfig.candidates per agent.
SCORE_ALL_GOALS_UP_TO = 8
# EM restarts by default on data this small (50 demonstrations of 3 agents over 25 steps: 3 750).
SMALL_DATA_AGENT_STEPS = 5_000
SMALL_DATA_RESTARTS = 6


@dataclass(frozen=True)
class TrainConfig:
    """How one method is trained. `iterations` are EM steps for lga and hard-em, and rounds of
    the same fixed-length M-step for bc and oracle.
    """

    method: MethodName = opt("lga", "learning method")
    preset: PresetName = opt("default", "named defaults: default, or paper (Appendix C verbatim)")
    iterations: int = opt(10, "EM steps (M-step rounds for bc and oracle); the least, with max_iterations",
                          bounds=Range(1, 100_000))
    max_iterations: int | None = opt(None, "go on past `iterations` while more than settle_tol of the "
                                           "(step, agent) assignments still change, up to this many",
                                     bounds=Range(1, 100_000))
    settle_tol: float = opt(0.002, "share of (step, agent) argmax goals changing between E-steps "
                                   "below which the assignment counts as settled", bounds=SHARE)
    steps_per_iteration: int = opt(200, "Adam updates per M-step (when tol is unset)",
                                   bounds=Range(1, 1_000_000))
    step_epochs: float | None = opt(None, "cap those updates at this many passes over the (step, agent) "
                                          "pairs: on little data a decoder fitted longer memorises each "
                                          "observation's action and stops telling goals apart",
                                    bounds=Range(0, 1e6, low_open=True))
    final_fit: bool = opt(False, "after EM stops, the acting policy: one more E-step, then an M-step "
                                 "with the mean by squared error; with lga's commitment chain "
                                 "iterations x steps_per_iteration Adam updates (what bc and oracle "
                                 "get) on the committed rows, else a top-up of the run's updates to "
                                 "that (step_epochs guards EM, not the final decoder)")
    tol: float | None = opt(None, "paper: repeat M-step epochs until the loss improves by less",
                            bounds=POSITIVE)
    max_epochs_per_iteration: int = opt(20, "cap on a tol-driven M-step, in epochs", bounds=Range(1, 10_000))
    lr: float = opt(1e-3, "Adam learning rate", bounds=Range(0, 10, low_open=True))
    batch_size: int = opt(512, "rows per Adam update", bounds=Range(1, 2**20))
    posterior: Posterior = opt("chain", "lga: E-step per step (eq. 7), tied over each episode, or a "
                                          "chain over steps with switch rate eps")
    one_goal_per_agent: bool = opt(False, "lga: a hard one goal per agent (posteriors over injective "
                                          "maps, K >= N); off, the chain learns how exclusive goals are "
                                          "(exclusivity) and per step / episode each agent is free")
    exclusivity: float = opt(30.0, "lga chain: beta to start from, the prior's cost in nats of each pair "
                                   "of agents on one goal at the first step and at a switch (30, the "
                                   "cap: one goal per agent where K >= N; 0: goals shared freely)",
                             bounds=Range(0, 30))
    learn_exclusivity: bool = opt(True, "lga chain: beta's M-step, matching the prior's expected shared "
                                        "pairs to the posterior's; else beta stays fixed")
    candidates: int | None = opt(4, f"goals scored per (episode, agent) where K > {SCORE_ALL_GOALS_UP_TO}: "
                                    "the C an agent comes nearest to (no labels read); unset: all K",
                                 bounds=Range(1, 64))
    m_step_balance: float | None = opt(None, "EM: each M-step makes at least this share of the E-step's "
                                             "scored (step, agent, goal) rows in updates of batch_size, "
                                             "so many agents' long E-steps get M-steps to match",
                                       bounds=Range(0, 1e3, low_open=True))
    outlier_rate: float = opt(0.05, "lga: the E-step scores each action as the decoder's with this "
                                    "share of off-model actions (uniform over the actions' range), so "
                                    "one badly predicted step cannot make the posterior jump; 0: the "
                                    "decoder alone (the paper preset)", bounds=SHARE)
    uncommitted: bool = opt(True, "lga: agents may pursue no goal yet: a share per step of the episode, "
                                  "learned, of actions scored by the decoder with the agent's own "
                                  "position as its goal (waiting, drifting before it commits); the "
                                  "decoder is fitted to lambda as ever (eq. 8)")
    uncommitted_rate: float = opt(0.01, "lga: that share at every step, to start from", bounds=SHARE)
    commitment: bool = opt(True, "lga chain: agents that wait or drift before they head for a goal: "
                                 "the uncommitted phase comes once per agent, before it commits for "
                                 "good, and is scored by hindsight goals (the agent's own later "
                                 "positions; lga.methods.commitment), beside the per-step share; where "
                                 "the chain runs with uncommitted agents on vector observations with "
                                 "positions, else the per-step share alone")
    switch_rate: float = opt(0.05, "lga chain / hard-em-viterbi: switch rate eps per step to start from",
                             bounds=SHARE)
    learn_switch_rate: bool = opt(True, "lga chain / hard-em-viterbi: eps's M-step from the expected "
                                        "(or Viterbi) switch count; else eps stays fixed")
    switch_prior: float = opt(1000.0, "lga chain: eps's Beta prior in pseudo-transitions without a "
                                      "switch, so eps = expected switches / (transitions + this): "
                                      "switches the data does not support are not invented (0: maximum "
                                      "likelihood)", bounds=Range(0, 1e9))
    restarts: int | None = opt(None, "EM: initialisations tried, each for restart_iterations EM steps; "
                                     "training goes on from the one of highest log evidence (labels are "
                                     f"never read); unset: {SMALL_DATA_RESTARTS} where the data has at most "
                                     f"{SMALL_DATA_AGENT_STEPS} agent-steps (where they cost seconds and "
                                     "EM's start decides most), else 1", bounds=Range(1, 1000))
    restart_iterations: int = opt(5, "EM: steps each restart runs before the choice", bounds=Range(1, 10_000))
    seed: int = opt(0, "seed of initialisation and minibatch order", bounds=Range(0, SEED_MAX))
    threads: int = opt(1, "torch CPU threads (results are bit-identical only at equal threads)",
                       bounds=Range(1, 256))
    device: Device = opt("cpu", "where the decoder trains")
    model: ModelConfig = opt(ModelConfig(), "the decoder")

    def __post_init__(self) -> None:
        check_ranges(self)
        for name, allowed in (("method", METHODS), ("preset", PRESETS), ("device", ("cpu", "cuda")),
                              ("posterior", ("step", "episode", "chain"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name}={getattr(self, name)!r}: choose one of {', '.join(allowed)}")
        if self.max_iterations is not None and self.max_iterations < self.iterations:
            raise ValueError(f"max_iterations={self.max_iterations} < iterations={self.iterations}: "
                             "give a cap of at least iterations, or none")

    def restart_count(self, agent_steps: int) -> int:
        """EM initialisations for data of T N agent-steps: `restarts`, or where it is unset
        SMALL_DATA_RESTARTS on at most SMALL_DATA_AGENT_STEPS of them (docs/decisions/restarts.md), else 1.
        """
        if self.restarts is not None:
            return self.restarts
        return SMALL_DATA_RESTARTS if agent_steps <= SMALL_DATA_AGENT_STEPS else 1

    def candidate_count(self, n_goals: int) -> int | None:
        """How many goals the E-step scores per (episode, agent) on data with K goals: `candidates`,
        or None (every goal, exactly) when it is unset or K <= SCORE_ALL_GOALS_UP_TO.
        """
        return None if self.candidates is None or n_goals <= SCORE_ALL_GOALS_UP_TO else self.candidates

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-able dict (config.json's "train")."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """The configuration `to_dict` wrote; an unknown field is a TypeError, an invalid value a
        ValueError.
        """
        d = dict(d)
        d["model"] = ModelConfig(**d.get("model", {}))
        return cls(**d)


def scenario_defaults(scenario: Scenario, n_agents: int = EnvConfig.n_agents) -> dict[str, Any]:
    """The EnvConfig values a scenario recommends where the user gives none: relay needs K = 2N
    landmarks (two per agent) and 50 steps to visit them more than once; handoff N + 1 landmarks
    (one free beside those the agents hold) and 50 steps; gather 6 agents on 2 landmarks; the
    other scenarios keep the paper's K = N and H = 25.
    """
    if scenario == "relay":
        return {"n_goals": 2 * n_agents, "horizon": 50}
    if scenario == "handoff":
        return {"n_goals": n_agents + 1, "horizon": 50}
    if scenario == "gather":
        return {"n_agents": 6, "n_goals": 2}
    return {}


def scenario_config(scenario: Scenario = "static", **fields: Any) -> EnvConfig:
    """The EnvConfig of `scenario`: its recommended defaults, then `fields` on top
    (`scenario_config()` is `EnvConfig()`, the paper's static task); invalid is a ValueError.
    """
    defaults = scenario_defaults(scenario, fields.get("n_agents", EnvConfig.n_agents))
    return EnvConfig(scenario=scenario, **{**defaults, **fields})


EM_METHODS: tuple[MethodName, ...] = ("lga", "hard-em", "hard-em-viterbi")

# What the default preset adds for the methods that infer the assignment (docs/decisions/em.md):
# M-steps capped at 7 passes over the data (little data: a decoder fitted longer memorises each
# observation's action and stops telling goals apart), EM that goes on past 10 steps while more
# than 0.2 % of the assignment still changes, up to 30 (switching goals settle slowly), M-steps
# at least an eighth of the E-step's rows (many agents), and once EM stops a final fit that
# trains the acting policy on goal pursuit with the updates bc and oracle get.
EM_DEFAULTS: dict[str, Any] = dict(step_epochs=7.0, max_iterations=30, final_fit=True, m_step_balance=0.125)


# The one-goal-per-agent chain of the previous default: a hard constraint instead of the learned
# exclusivity, eps by maximum likelihood, a fixed off-model share and the decoder fitted to lambda.
ONE_GOAL: dict[str, Any] = dict(one_goal_per_agent=True, switch_prior=0.0, uncommitted=False,
                                commitment=False)


def preset_config(method: MethodName, preset: PresetName = "default", **overrides: Any) -> TrainConfig:
    """The training configuration of a named preset, `overrides` (TrainConfig fields) on top.

    default: the TrainConfig defaults (lga's chain over joint maps with learned exclusivity,
    switch rate and off-model share) plus EM_DEFAULTS for the EM methods; one-goal: the previous
    default (the chain over one-goal-per-agent maps, ONE_GOAL); episode / step: that one's
    ablations, lga's one-goal-per-agent posterior tied over the episode or per step; paper:
    Appendix C verbatim (200 EM steps, the per-step mean-field E-step (7), M-step (8) with Adam
    at 5e-4 repeated until the improvement drops below 1e-4, a Gaussian that is not censored at
    clipped actions). An invalid value is a ValueError.
    """
    if preset == "paper":
        base: dict[str, Any] = dict(iterations=200, tol=1e-4, lr=5e-4, posterior="step",
                                    one_goal_per_agent=False, outlier_rate=0.0, uncommitted=False,
                                    commitment=False, model=ModelConfig(censored=False))
    else:
        base = dict(EM_DEFAULTS) if method in EM_METHODS else {}
        if preset in ("episode", "step", "one-goal"):
            base.update(ONE_GOAL)
        if preset in ("episode", "step"):
            base["posterior"] = preset
    return TrainConfig(method=method, preset=preset, **{**base, **overrides})
