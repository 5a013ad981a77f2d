"""The chain past the enumeration limit where agents may share goals: one chain per agent,
coupled by the exclusivity prior in mean field.

Where K^N joint maps are too many to enumerate (lga.methods.sharing) and the one-goal-per-agent
routes do not apply (K < N, or a beta below its cap), each agent gets its own stay-or-jump chain
over the K goals (switch rate eps per agent and step), and the exclusivity prior's coupling is
replaced by its mean field, as eq. (6) does for the per-step posterior: agent i's first goal and
its jump targets at step t are drawn from

    q_i^t(k) ∝ exp(-beta sum_{j != i} lambda_jk^t),

the expected cost of the pairs it would form with the other agents' current marginals. A few
sweeps update every agent at once from the others' marginals of the previous sweep (the first
from beta = 0, the independent chains). This is an approximation: joint switches (two agents
exchanging goals at one step) become two independent switches, and the log evidence is the
sum of the agents' chains', not the joint chain's.
"""

from __future__ import annotations

import torch

from lga.methods.joint_chain import JointChainPosterior, joint_chain_posterior

MEAN_FIELD_SWEEPS = 3  # sweeps after the independent start


def agent_chains_posterior(log_lik: torch.Tensor, eps: float, beta: float,
                           sweeps: int = MEAN_FIELD_SWEEPS) -> JointChainPosterior:
    """Per-agent chains with the exclusivity prior's mean field (see the module docstring).

    Args:
        log_lik: [M, H, N, K] float64 emission log-likelihoods.
        eps: the per-agent switch rate per step, in [0, 1).
        beta: the exclusivity prior's strength (0: independent chains, no sweeps needed).
        sweeps: mean-field sweeps after the independent start.

    Returns:
        JointChainPosterior with lambda [M, H, N, K]; log evidence, switches (summed over the
        agents) and start_pairs (E[C(z_1)] from the marginals, sum_k sum_{i<j} lambda_ik
        lambda_jk) per episode; jump_pairs zero (no joint jumps).
    """
    m, h, n, k = log_lik.shape
    per_agent = log_lik.permute(0, 2, 1, 3).reshape(m * n, h, 1, k)  # [M N, H, 1, K]
    goals = torch.arange(k)[:, None]  # [K, 1]: one agent's states
    alone = torch.zeros(k, dtype=torch.float64)
    log_pi = torch.full((k,), -torch.log(torch.tensor(float(k), dtype=torch.float64)).item(),
                        dtype=torch.float64)
    post = joint_chain_posterior(per_agent, eps, log_pi, goals, alone)
    for _ in range(sweeps if beta > 0 else 0):
        lam = post.lam.view(m, n, h, k).permute(0, 2, 1, 3)  # [M, H, N, K]
        others = lam.sum(2, keepdim=True) - lam  # sum_{j != i} lambda_jk  [M, H, N, K]
        prior = torch.log_softmax(-beta * others, -1)  # q_i^t  [M, H, N, K]
        post = joint_chain_posterior(per_agent, eps, prior.permute(0, 2, 1, 3).reshape(m * n, h, k),
                                     goals, alone)
    lam = post.lam.view(m, n, h, k).permute(0, 2, 1, 3).contiguous()  # [M, H, N, K]
    first = lam[:, 0]  # [M, N, K]
    together = first.sum(1)  # [M, K]
    start_pairs = ((together ** 2 - (first ** 2).sum(1)) / 2).sum(-1)  # sum_k sum_{i<j}
    zeros = torch.zeros(m, dtype=torch.float64)
    return JointChainPosterior(lam, post.log_evidence.view(m, n).sum(1), post.switches.view(m, n).sum(1),
                               start_pairs, zeros)
