"""The M-step every method shares, eq. (8): fit the one decoder to (step, agent, goal) rows
weighted by the method's assignment, with Adam over one flat parameter buffer.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import torch

from lga.config import TrainConfig
from lga.methods.base import CHUNK, Loss, TrainingData
from lga.models import GaussianPolicy, Inputs

MIN_WEIGHT = 1e-3  # (step, agent, goal) rows lighter than this are left out of an M-step


def _loss(model: GaussianPolicy, kind: Loss, x: Inputs, a: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted mean loss of rows: -log pi(a | o, g) (eq. 8), behaviour cloning's squared error
    of the mean action, or "mean-mse", the two split (GaussianPolicy.mean_then_spread_loss);
    cross-entropy, -log pi, for discrete actions whatever the kind.
    """
    if kind == "nll" or model.spec.discrete:
        per_row = -model.log_prob(x, a)
    elif kind == "mean-mse":
        per_row = model.mean_then_spread_loss(x, a)
    else:
        per_row = ((model.mean_action(x) - a) ** 2).sum(-1)
    return (w * per_row).sum() / w.sum()


def fixed_updates(cfg: TrainConfig, data: TrainingData) -> int:
    """Adam updates of a fixed-length M-step: steps_per_iteration, or with m_step_balance at least
    that share of the E-step's T N C scored rows in batches (many agents: an E-step then costs
    far more than a 200-update M-step, and EM needs fewer of them when each M-step goes further);
    capped at step_epochs passes of batch_size over the T N (step, agent) pairs (at least one).

    Args:
        cfg: steps_per_iteration, m_step_balance (None: none), step_epochs (None: no cap) and
            batch_size.
        data: the training data (T, N, and the goals scored per agent-step).

    Returns:
        max(1, min(max(steps_per_iteration, ceil(m_step_balance T N C / batch_size)),
        ceil(step_epochs T N / batch_size))).
    """
    t, n, k = data.shape
    updates = cfg.steps_per_iteration
    if cfg.m_step_balance is not None:
        scored = t * n * (k if data.candidates is None else data.candidates.shape[-1])
        updates = max(updates, math.ceil(cfg.m_step_balance * scored / cfg.batch_size))
    if cfg.step_epochs is None:
        return updates
    return max(1, min(updates, math.ceil(cfg.step_epochs * t * n / cfg.batch_size)))


def flat_adam(model: torch.nn.Module, lr: float) -> torch.optim.Adam:
    """Adam over one flat buffer that holds every parameter of `model` (each becomes a view into
    it), and their gradients likewise: Adam's arithmetic is elementwise, so this is the same
    bits as Adam over the separate tensors, in one set of kernels per update instead of one per
    tensor (an M-step's 200 updates are small). Gradients must be zeroed in place.

    Args:
        model: the module; its parameters' storage is replaced by views into the buffer (their
            state_dict is unchanged), and their .grad set to views of one zeroed buffer.
        lr: Adam's learning rate.

    Returns:
        Adam over the single flat parameter.
    """
    params = list(model.parameters())
    flat = torch.nn.Parameter(torch.cat([p.detach().reshape(-1) for p in params]))
    grad = torch.zeros_like(flat)
    start = 0
    for p in params:
        size = p.numel()
        p.data = flat.data[start:start + size].view_as(p)
        p.grad = grad[start:start + size].view_as(p)
        start += size
    flat.grad = grad
    return torch.optim.Adam([flat], lr=lr)


def m_step(model: GaussianPolicy, opt: torch.optim.Optimizer, weights: torch.Tensor, data: TrainingData,
           kind: Loss, cfg: TrainConfig, generator: torch.Generator) -> tuple[float, int]:
    """Fit the decoder to weighted (step, agent, goal) rows; returns (objective, Adam updates).

    M-step, eq. (8): minimise sum_{t,i,k} lambda_ik^t (-log N(a_i^t; mu_ik^t, Sigma_ik^t)).
    By default an M-step is a fixed number of minibatch updates, so a cell costs the same at
    any dataset size; with `cfg.tol` set (the paper), whole epochs repeat until the full
    objective improves by less than tol.

    Args:
        model: the decoder, trained in place.
        opt: its optimiser (flat_adam: gradients are zeroed in place).
        weights: [T, N, K] goal weights of the rows; padded steps, agent-steps not observed
            (data.present) and rows below MIN_WEIGHT are left out.
        data: the training data.
        kind: "nll" (eq. 8), "mse" (behaviour cloning) or "mean-mse" (the mean by squared error,
            the spread by the likelihood; lga.trainer's final fit); -log pi for discrete actions.
        cfg: batch_size, and steps_per_iteration / step_epochs (fixed length) or tol and
            max_epochs_per_iteration.
        generator: the CPU generator of the minibatch order.

    Returns:
        (objective, updates): the mean minibatch loss of the M-step's updates (fixed length),
        or the full weighted objective after the last epoch (tol); and the Adam updates made.
    """
    if data.mask is not None:  # padded steps are no rows
        weights = weights * data.mask[:, None, None]
    if data.present is not None:  # nor are agent-steps nobody observed
        weights = weights * data.present[:, :, None]
    w = weights.flatten()  # [T N K]
    keep = torch.nonzero(w > MIN_WEIGHT).squeeze(1)  # [R] flat (step, agent, goal) rows
    w = w[keep]

    def objective() -> float:
        with torch.no_grad():
            parts = []
            for s in range(0, len(keep), CHUNK):
                x, a = data.rows(keep[s:s + CHUNK])
                parts.append(_loss(model, kind, x, a, w[s:s + CHUNK]) * w[s:s + CHUNK].sum())
            return float(torch.stack(parts).sum() / w.sum())

    def update(b: torch.Tensor) -> torch.Tensor:
        x, a = data.rows(keep[b])
        loss = _loss(model, kind, x, a, w[b])
        opt.zero_grad(set_to_none=False)  # in place: flat_adam's gradients are views
        loss.backward()
        opt.step()
        return loss.detach()

    def batches() -> Iterator[torch.Tensor]:
        """Minibatch indices, epoch after epoch, each epoch a fresh permutation."""
        while True:
            order = torch.randperm(len(keep), generator=generator).to(keep.device)
            for s in range(0, len(keep), cfg.batch_size):
                yield order[s:s + cfg.batch_size]

    if cfg.tol is None:
        # The objective reported is the mean minibatch loss of this M-step: a full pass over
        # the data would cost as much as the E-step itself.
        stream = batches()
        updates = fixed_updates(cfg, data)
        losses = torch.stack([update(next(stream)) for _ in range(updates)])
        return float(losses.mean()), updates
    previous, ran = objective(), 0
    per_epoch = -(-len(keep) // cfg.batch_size)
    for _ in range(cfg.max_epochs_per_iteration):
        stream = batches()
        for _ in range(per_epoch):
            update(next(stream))
        ran += per_epoch
        current = objective()
        if previous - current < cfg.tol:
            return current, ran
        previous = current
    return previous, ran
