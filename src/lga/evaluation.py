"""Section 4's evaluation: roll policies out on the same episodes and score them.

Normalised reward = (R - R_random) / (R_expert - R_random), with R_random averaged over several
randomly initialised networks of the policy's shape; the same ratio against a zero-action
policy is reported beside it as a stricter scale.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from lga.config import EnvConfig, ExpertConfig, ModelConfig
from lga.data.dataset import Demonstrations
from lga.env.expert import PDExpert
from lga.env.navenv import NavEnv
from lga.env.rollout import Policy, Trajectories, rollout
from lga.env.scenarios import crowd_radius
from lga.methods.base import Monitor
from lga.models import DecoderSpec, GaussianPolicy

N_RANDOM_NETS = 5


@dataclass
class PolicyScore:
    """A policy's scores over the evaluation episodes."""

    team_reward: float  # mean over episodes of the summed reward of all agents and steps
    success: float  # share of agents within success_radius of their landmark (or shared ring) at the end
    final_distance: float  # mean distance to the assigned landmark at the end
    collisions: float  # colliding agent pairs summed over steps, mean per episode


def episode_scores(tr: Trajectories, success_radius: float, agent_radius: float = 0.0,
                   n_goals: int | None = None) -> dict[str, torch.Tensor]:
    """The scores of each recorded episode (the fields of PolicyScore), each [B].

    An agent succeeds within success_radius of its landmark at the end, or, where n agents
    share that landmark, within success_radius of the ring they fit on side by side (its
    radius `lga.env.scenarios.crowd_radius`: no two agents can both sit on the landmark).

    Args:
        tr: B recorded episodes.
        success_radius: distance to the assigned landmark at the end that counts as success.
        agent_radius: the agents' radius, for shared landmarks.
        n_goals: K, for shared landmarks (None: no landmark is counted as shared).

    Returns:
        {"team_reward", "success" (share of agents), "final_distance" (mean over agents),
        "collisions" (colliding pairs summed over steps)}, each [B] float64.
    """
    reach = torch.full_like(tr.final_distance, success_radius, dtype=torch.float64)
    if n_goals is not None:
        reach = reach + crowd_radius(tr.assignments[:, -1], n_goals, agent_radius).to(reach.device)
    return {"team_reward": tr.rewards.sum(dim=(1, 2)).double(),
            "success": (tr.final_distance.double() < reach).double().mean(1),
            "final_distance": tr.final_distance.double().mean(1),
            "collisions": tr.collisions.sum(dim=(1, 2)).double() / 2}


def score_policy(policy: Policy, env_config: EnvConfig, episodes: int, seed: int,
                 assignment: Any = None, schedule: Any = None) -> PolicyScore:
    """Roll out `episodes` episodes seeded with `seed` in env_config's scenario; `assignment`
    [N] re-tasks every episode, `schedule` [(step, assignment), ...] re-tasks at given steps.

    Args:
        policy: (obs [B, N, D], goal [B, N, 2]) -> action [B, N, 2]; rolled out without noise.
        env_config: the environment.
        episodes: B, all rolled out in one batch.
        seed: the reset seed (the same seed gives every policy the same scenes).
        assignment: [N] goal indices for every episode, or None (the env's own).
        schedule: [(step, assignment), ...], or None.

    Returns:
        The means over episodes of episode_scores.
    """
    env = NavEnv(env_config, batch_size=episodes)
    options = {k: v for k, v in (("assignment", assignment), ("schedule", schedule)) if v is not None}
    tr = rollout(env, policy, seed=seed, options=options)
    scores = episode_scores(tr, env_config.success_radius, env_config.agent_radius, env_config.n_goals)
    return PolicyScore(**{k: float(v.mean()) for k, v in scores.items()})


def random_network(spec: int | DecoderSpec, config: ModelConfig, seed: int) -> GaussianPolicy:
    """An untrained decoder (of an input width, or a spec), initialised from `seed` without
    touching the global RNG.

    Args:
        spec: the decoder's input width (lga's layout) or its DecoderSpec.
        config: its architecture.
        seed: the initialisation seed.

    Returns:
        The decoder with PyTorch's default initialisation.
    """
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return GaussianPolicy(spec, config)


def normalised(value: float, zero: float, one: float) -> float:
    """`value` on the scale where `zero` maps to 0 and `one` to 1.

    Args:
        value: the score to place (a team reward).
        zero: the score that maps to 0 (random networks, or the zero-action policy).
        one: the score that maps to 1 (the expert).

    Returns:
        (value - zero) / (one - zero); inf or nan when one == zero.
    """
    return (value - zero) / (one - zero)


def evaluate(model: GaussianPolicy, env_config: EnvConfig, episodes: int = 100, seed: int = 0,
             assignment: Any = None, expert_config: ExpertConfig | None = None,
             schedule: Any = None) -> dict[str, Any]:
    """Score the model, the expert, random networks and a zero-action policy on the same episodes.

    Args:
        model: a trained decoder for lga's env (vector observations, or its egocentric images).
        env_config: the environment to roll out in.
        episodes: rollouts per policy.
        seed: the rollouts' seed.
        assignment: [N] goal indices that re-task every episode (default: the env's own).
        expert_config: that of the expert that made the training data (its gains; evaluation
            rolls every policy out without action noise).
        schedule: [(step, assignment), ...] re-tasking at given steps.

    Returns:
        Each policy's scores and the model's reward normalised between random-init decoders
        (0) and the expert (1), `normalised_reward`.
    """
    model = model.cpu().eval()
    tasks = {"assignment": assignment, "schedule": schedule}
    ours = score_policy(model.act, env_config, episodes, seed, **tasks)
    expert = score_policy(PDExpert(expert_config), env_config, episodes, seed, **tasks)
    randoms = [score_policy(random_network(model.spec, model.config, 10_000 + j).act,
                            env_config, episodes, seed, **tasks) for j in range(N_RANDOM_NETS)]
    random_reward = float(np.mean([r.team_reward for r in randoms]))
    zero = score_policy(lambda obs, goal: torch.zeros_like(goal), env_config, episodes, seed, **tasks)
    return {
        "policy": asdict(ours), "expert": asdict(expert), "zero_action": asdict(zero),
        "random_init": {"team_reward": random_reward, "networks": N_RANDOM_NETS},
        "normalised_reward": normalised(ours.team_reward, random_reward, expert.team_reward),
        "normalised_vs_zero": normalised(ours.team_reward, zero.team_reward, expert.team_reward),
        "episodes": episodes, "seed": seed, "env": env_config.to_dict(),
    }


SWITCH_RADIUS = 2  # "near a switch": within this many steps of a change of an agent's goal


def near_switch(assignments: np.ndarray, radius: int = SWITCH_RADIUS,
                mask: np.ndarray | None = None) -> np.ndarray:
    """Which (episode, step, agent) lie within `radius` steps of a change of z_i  [M, H, N] bool:
    the `radius` steps before the agent's goal changes and the `radius` steps after.

    Args:
        assignments: [M, H, N] hidden goals z^t.
        radius: steps on each side of a change.
        mask: [M, H] bool, the real steps of ragged episodes (None: all): a change into or
            across padding is no switch, and padded steps are never near one.

    Returns:
        [M, H, N] bool; all False where no agent's goal changes.
    """
    change = assignments[:, 1:] != assignments[:, :-1]  # [M, H-1, N]: z^t != z^{t+1}
    if mask is not None:
        change &= mask[:, 1:, None]
    near = np.zeros(assignments.shape, dtype=bool)
    h = assignments.shape[1]
    for d in range(min(radius, h - 1)):
        near[:, :h - 1 - d] |= change[:, d:]  # steps t - d, the old goal's last steps
        near[:, 1 + d:] |= change[:, :h - 1 - d]  # steps t + 1 + d, the new goal's first steps
    return near if mask is None else near & mask[..., None]


CALIBRATION_BINS = 10


@dataclass
class Reliability:
    """How far lambda's confidence is a probability: per bin of confidence, the share right."""

    ece: float  # expected calibration error: sum over bins of |accuracy - confidence| x share
    confidence: np.ndarray  # [B] mean max-prob confidence of each bin (nan where empty)
    accuracy: np.ndarray  # [B] share of its (step, agent) pairs whose argmax is the label
    count: np.ndarray  # [B] (step, agent) pairs in the bin
    edges: np.ndarray  # [B + 1] the bins' edges on [0, 1]


def reliability(lam: np.ndarray, assignments: np.ndarray, mask: np.ndarray | None = None,
                bins: int = CALIBRATION_BINS) -> Reliability:
    """Calibration of lambda against hidden labels (measurement only): each real (episode, step,
    agent) gives a confidence max_k lambda_ik^t and a hit (argmax == z); the pairs fall into
    `bins` equal-width bins of confidence on [0, 1] (the last one closed), and the expected
    calibration error is sum_b (n_b / n) |hits_b / n_b - mean confidence_b| (Guo et al. 2017).

    Args:
        lam: [M, H, N, K] goal weights.
        assignments: [M, H, N] hidden goals z^t.
        mask: [M, H] bool, the real steps (None: all).
        bins: the number of bins.

    Returns:
        Reliability: the ECE and each bin's confidence, accuracy and count.
    """
    real = np.ones(assignments.shape[:2], dtype=bool) if mask is None else mask
    confidence = lam.max(-1)[real].astype(np.float64).ravel()  # [P]
    hit = (lam.argmax(-1) == assignments)[real].astype(np.float64).ravel()
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.digitize(confidence, edges[1:-1], right=False), 0, bins - 1)  # [P]
    count = np.bincount(which, minlength=bins).astype(np.float64)
    with np.errstate(invalid="ignore"):
        mean_conf = np.bincount(which, confidence, minlength=bins) / count
        accuracy = np.bincount(which, hit, minlength=bins) / count
    filled = count > 0
    ece = float((count[filled] / count.sum() * np.abs(accuracy[filled] - mean_conf[filled])).sum())
    return Reliability(ece, mean_conf, accuracy, count.astype(np.int64), edges)


def assignment_accuracy(lam: np.ndarray, assignments: np.ndarray,
                        mask: np.ndarray | None = None) -> dict[str, float]:
    """Accuracy of the posterior against hidden labels (measurement only).

    lam [M, H, N, K], assignments [M, H, N]. Per step: argmax_k lambda_ik^t == z_i^t. Per episode:
    the argmax of lambda summed over the episode equals the agent's most frequent true goal.
    Near switches (only where z changes within an episode): the per-step accuracy on the steps
    within SWITCH_RADIUS of a change. ECE: `reliability`'s expected calibration error of the
    per-step confidence max_k lambda_ik^t.

    Args:
        lam: [M, H, N, K] goal weights (a posterior, or one-hot).
        assignments: [M, H, N] hidden goals z^t.
        mask: [M, H] bool, the real steps of ragged episodes (`Demonstrations.step_mask()`;
            None: every step is real): padded steps count in none of the accuracies.

    Returns:
        {"acc_step", "acc_episode", "ece"} in [0, 1], and "acc_near_switch" where z changes;
        over the real (episode, step, agent) triples.
    """
    real = np.ones(assignments.shape[:2], dtype=bool) if mask is None else mask  # [M, H]
    correct = lam.argmax(-1) == assignments  # [M, H, N]
    k = lam.shape[-1]
    counts = np.stack([((assignments == j) & real[..., None]).sum(1) for j in range(k)], axis=-1)  # [M, N, K]
    weights = (lam * real[..., None, None]).sum(1)  # [M, N, K]
    out = {"acc_step": float(correct[real].mean()),
           "acc_episode": float((weights.argmax(-1) == counts.argmax(-1)).mean()),
           "ece": reliability(lam, assignments, mask).ece}
    near = near_switch(assignments, mask=mask)
    if near.any():
        out["acc_near_switch"] = float(correct[near].mean())
    return out


def label_monitor(demos: Demonstrations) -> Monitor | None:
    """A training monitor reporting assignment accuracy per iteration, when the data carries
    labels. The labels go to the measurement only; the learner never sees them.

    Args:
        demos: the training data, with or without hidden_assignments.

    Returns:
        (iteration, weights [T, N, K]) -> assignment_accuracy of the weights; None without labels.
    """
    labels = demos.hidden_assignments
    if labels is None:
        return None
    if demos.metadata.get("labels") == "lineup-roles":  # roles, not goal indices: matched first
        from lga.sports.roles import role_monitor

        return role_monitor(demos)
    m, h, n = labels.shape
    mask = demos.step_mask()

    def monitor(iteration: int, weights: torch.Tensor) -> dict[str, float]:
        return assignment_accuracy(weights.view(m, h, n, -1).cpu().numpy(), labels, mask)

    return monitor
