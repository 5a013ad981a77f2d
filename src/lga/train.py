"""The trainer shared by every method: data pipeline, M-step fitting, the EM loop, runs on disk.

Each method (src/lga/methods/) only says which goal each (step, agent) pair is trained on,
as weights over the K candidate goals: fixed one-hot for `bc` and `oracle`, the posterior
lambda for `lga` (its E-step), a hard assignment for `hard-em`. The trainer then fits the
shared Gaussian decoder on those weighted pairs (the M-step, eq. (8)).
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from tqdm import tqdm

from lga.config import TrainConfig
from lga.data import Demonstrations, checksum
from lga.env import all_goal_inputs
from lga.errors import InputError
from lga.io import atomic_write
from lga.models import GaussianPolicy

MIN_WEIGHT = 1e-3  # (step, agent, goal) rows lighter than this are left out of an M-step
CHUNK = 65536  # rows per forward pass when scoring the whole dataset


@dataclass
class TrainingData:
    """Unlabelled demonstrations as tensors, with the policy input for every candidate goal."""

    inputs: torch.Tensor  # [T, N, K, D+2], T = M H steps
    actions: torch.Tensor  # [T, N, 2]
    n_episodes: int
    horizon: int

    @classmethod
    def from_demonstrations(cls, demos: Demonstrations, device: str | torch.device = "cpu") -> TrainingData:
        """Build from the unlabelled view: the hidden assignment cannot reach a learner from here."""
        d = demos.unlabeled()
        obs = torch.from_numpy(d.observations).flatten(0, 1)  # [T, N, D]
        goals = torch.from_numpy(d.goals).flatten(0, 1)  # [T, K, 2]
        return cls(inputs=all_goal_inputs(obs, goals).to(device),
                   actions=torch.from_numpy(d.actions).flatten(0, 1).to(device),
                   n_episodes=d.n_episodes, horizon=d.horizon)

    @property
    def shape(self) -> tuple[int, int, int]:
        t, n, k, _ = self.inputs.shape
        return t, n, k


@torch.no_grad()
def log_likelihood(model: GaussianPolicy, data: TrainingData) -> torch.Tensor:
    """log N(a_i^t; mu_ik^t, Sigma_ik^t) for every step, agent and candidate goal  [T, N, K]."""
    t, n, k = data.shape
    x = data.inputs.flatten(0, 2)
    a = data.actions[:, :, None, :].expand(t, n, k, 2).flatten(0, 2)
    out = torch.cat([model.log_prob(x[s:s + CHUNK], a[s:s + CHUNK]) for s in range(0, len(x), CHUNK)])
    return out.view(t, n, k)


@dataclass
class Assignment:
    """What a method trains on this iteration: weights over goals and, for EM, the evidence."""

    weights: torch.Tensor  # [T, N, K], rows sum to one
    log_evidence: float = math.nan  # the E-step's log p(a | o, G), or an ELBO where approximate


class Method(Protocol):
    name: str
    loss: str  # "nll" (Gaussian, eq. (8)) or "mse" (behaviour cloning)

    def assign(self, model: GaussianPolicy, data: TrainingData, iteration: int) -> Assignment: ...

    def state_dict(self) -> dict[str, Any]: ...  # what a checkpoint must keep to resume exactly

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


def uniform_weights(data: TrainingData) -> torch.Tensor:
    t, n, k = data.shape
    return torch.full((t, n, k), 1.0 / k, device=data.inputs.device)


def _loss(model: GaussianPolicy, kind: str, x: torch.Tensor, a: torch.Tensor,
          w: torch.Tensor) -> torch.Tensor:
    if kind == "nll":
        per_row = -model.log_prob(x, a)
    else:
        per_row = ((model.mean_action(x) - a) ** 2).sum(-1)
    return (w * per_row).sum() / w.sum()


def m_step(model: GaussianPolicy, opt: torch.optim.Optimizer, weights: torch.Tensor, data: TrainingData,
           kind: str, cfg: TrainConfig, generator: torch.Generator) -> tuple[float, int]:
    """Fit the decoder to weighted (step, agent, goal) rows; returns (objective, Adam updates).

    M-step, eq. (8): minimise sum_{t,i,k} lambda_ik^t (-log N(a_i^t; mu_ik^t, Sigma_ik^t)).
    By default an M-step is a fixed number of minibatch updates, so a cell costs the same at
    any dataset size; with `cfg.tol` set (the paper), whole epochs repeat until the full
    objective improves by less than tol.
    """
    t, n, k = data.shape
    w = weights.flatten()
    keep = torch.nonzero(w > MIN_WEIGHT).squeeze(1)
    x = data.inputs.flatten(0, 2)[keep]
    a = data.actions[:, :, None, :].expand(t, n, k, 2).flatten(0, 2)[keep]
    w = w[keep]

    def objective() -> float:
        with torch.no_grad():
            parts = [(_loss(model, kind, x[s:s + CHUNK], a[s:s + CHUNK], w[s:s + CHUNK])
                      * w[s:s + CHUNK].sum()) for s in range(0, len(x), CHUNK)]
            return float(torch.stack(parts).sum() / w.sum())

    def update(b: torch.Tensor) -> torch.Tensor:
        loss = _loss(model, kind, x[b], a[b], w[b])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.detach()

    def batches() -> Iterator[torch.Tensor]:
        """Minibatch indices, epoch after epoch, each epoch a fresh permutation."""
        while True:
            order = torch.randperm(len(x), generator=generator).to(x.device)
            for s in range(0, len(x), cfg.batch_size):
                yield order[s:s + cfg.batch_size]

    if cfg.tol is None:
        # The objective reported is the mean minibatch loss of this M-step: a full pass over
        # the data would cost as much as the E-step itself.
        stream = batches()
        losses = torch.stack([update(next(stream)) for _ in range(cfg.steps_per_iteration)])
        return float(losses.mean()), cfg.steps_per_iteration
    previous, ran = objective(), 0
    per_epoch = -(-len(x) // cfg.batch_size)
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


def make_method(cfg: TrainConfig, demos: Demonstrations) -> Method:
    """The method object; only `oracle` is handed the hidden assignment."""
    from lga.methods.bc import BehaviourCloning
    from lga.methods.hard_em import HardEM
    from lga.methods.lga import LatentGoalAllocation
    from lga.methods.oracle import OracleBC

    if cfg.method == "oracle":
        if demos.hidden_assignments is None:
            raise InputError("--method oracle: the dataset has no assignments to read; "
                             "use a generated dataset or another method")
        return OracleBC(demos.hidden_assignments)
    if cfg.method == "bc":
        return BehaviourCloning(seed=cfg.seed)
    if cfg.method == "hard-em":
        return HardEM()
    return LatentGoalAllocation(cfg)


# Called after each iteration with (iteration, weights [T, N, K]); returns extra metrics.
Monitor = Callable[[int, torch.Tensor], dict[str, float]]


@dataclass
class TrainResult:
    model: GaussianPolicy
    metrics: list[dict[str, float]]


def resolve_device(device: str) -> torch.device:
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: CUDA is not available on this machine; use --device cpu")
    if device not in ("cpu", "cuda"):
        raise InputError(f"--device {device}: use cpu or cuda")
    return torch.device(device)


def train(demos: Demonstrations, cfg: TrainConfig, run_dir: str | Path | None = None,
          resume: bool = False, monitor: Monitor | None = None, progress: bool = False,
          stop_after: int | None = None) -> TrainResult:
    """Train `cfg.method` on demos; with run_dir, checkpoint every iteration and write metrics.

    `stop_after` ends the loop after that many iterations, as an interruption would (for tests).
    """
    torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)
    method = make_method(cfg, demos)
    data = TrainingData.from_demonstrations(demos, device)
    torch.manual_seed(cfg.seed)
    model = GaussianPolicy(data.inputs.shape[-1], cfg.model).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    generator = torch.Generator().manual_seed(cfg.seed)
    metrics: list[dict[str, float]] = []
    start = 0
    run = Path(run_dir) if run_dir is not None else None
    if run is not None:
        if resume:
            state = load_checkpoint(run / "checkpoint.pt")
            info = read_run_info(run)
            if TrainConfig.from_dict(info["train"]) != cfg:
                raise InputError(f"--resume {run}: the run was started with another configuration")
            if info["data"]["sha256"] != checksum(demos.unlabeled().arrays()):
                raise InputError(f"--resume {run}: --data differs from the dataset the run started on")
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            generator.set_state(state["generator"])
            method.load_state_dict(state["method"])
            metrics = list(state["metrics"])
            start = int(state["iteration"])
        else:
            write_config(run, cfg, demos)
    t0 = time.perf_counter() - (metrics[-1]["seconds"] if metrics else 0.0)
    bar = tqdm(range(start, cfg.iterations), desc=cfg.method, unit="it", disable=not progress,
               initial=start, total=cfg.iterations)
    for it in bar:
        # E-step (or the fixed assignment of bc / oracle), then M-step.
        assignment = method.assign(model, data, it)
        objective, steps = m_step(model, opt, assignment.weights, data, method.loss, cfg, generator)
        row = {"iteration": it + 1, "log_evidence": assignment.log_evidence, "objective": objective,
               "m_steps": steps, "seconds": round(time.perf_counter() - t0, 3)}
        if monitor is not None:
            row.update(monitor(it, assignment.weights))
        metrics.append(row)
        bar.set_postfix({k: f"{v:.4g}" for k, v in row.items() if k in
                         ("log_evidence", "objective", "acc_step", "acc_episode")})
        if run is not None:
            save_checkpoint(run / "checkpoint.pt", {
                "iteration": it + 1, "model": model.state_dict(), "optimizer": opt.state_dict(),
                "generator": generator.get_state(), "method": method.state_dict(),
                "metrics": metrics})
            write_metrics(run / "metrics.csv", metrics)
        if stop_after is not None and it + 1 >= stop_after:
            break
    if run is not None and (stop_after is None or len(metrics) >= cfg.iterations):
        save_checkpoint(run / "model.pt", {"model": model.state_dict(), "in_dim": model.in_dim})
    return TrainResult(model=model, metrics=metrics)


def write_config(run: Path, cfg: TrainConfig, demos: Demonstrations) -> None:
    run.mkdir(parents=True, exist_ok=True)
    info = {"train": cfg.to_dict(),
            "data": {"episodes": demos.n_episodes, "n_agents": demos.n_agents, "n_goals": demos.n_goals,
                     "horizon": demos.horizon, "sha256": checksum(demos.unlabeled().arrays()),
                     "env": demos.metadata.get("env", {})},
            "torch_threads": cfg.threads, "versions": {"torch": torch.__version__, "numpy": np.__version__}}
    with atomic_write(run / "config.json", "w") as f:
        json.dump(info, f, indent=2, sort_keys=True)


def write_metrics(path: Path, metrics: list[dict[str, float]]) -> None:
    keys: list[str] = []
    for row in metrics:
        keys += [k for k in row if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(metrics)
    with atomic_write(path, "w") as f:
        f.write(buf.getvalue())


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    with atomic_write(path) as f:
        torch.save(state, f)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Load a checkpoint with weights_only=True; a missing or corrupt file is an InputError."""
    if not path.is_file():
        raise InputError(f"{path}: checkpoint not found; train the run first (lga train --out ...)")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for a damaged file
        raise InputError(f"{path}: corrupt checkpoint ({type(e).__name__}); retrain the run") from None


@dataclass
class Run:
    """A trained run loaded from disk."""

    model: GaussianPolicy
    config: TrainConfig
    info: dict[str, Any]  # config.json: training config, the data it saw, versions


def read_run_info(run_dir: str | Path) -> dict[str, Any]:
    """RUN/config.json, checked to hold a valid training configuration."""
    run = Path(run_dir)
    cfg_path = run / "config.json"
    if not cfg_path.is_file():
        raise InputError(f"RUN {run}: no config.json; train it first with `lga train --out {run}`")
    try:
        info = json.loads(cfg_path.read_text())
        TrainConfig.from_dict(info["train"])
        info["data"]["n_agents"], info["data"]["n_goals"]  # noqa: B018 - presence check
    except TypeError as e:  # a field this version's TrainConfig does not have, or lacks
        raise InputError(f"RUN {run}: config.json was written by another lga version ({e}); "
                         "retrain the run with this version") from None
    except (json.JSONDecodeError, KeyError, ValueError) as e:
        raise InputError(f"RUN {run}: config.json is damaged ({type(e).__name__}); retrain the run") from None
    return info


def load_run(run_dir: str | Path) -> Run:
    """Load RUN/config.json and RUN/model.pt; a missing or damaged run is an InputError."""
    run = Path(run_dir)
    info = read_run_info(run)
    cfg = TrainConfig.from_dict(info["train"])
    state = load_checkpoint(run / "model.pt")
    model = GaussianPolicy(int(state["in_dim"]), cfg.model)
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, KeyError) as e:
        raise InputError(f"RUN {run}: model.pt does not fit config.json ({type(e).__name__}); "
                         "retrain the run") from None
    return Run(model=model.eval(), config=cfg, info=info)


def check_data_fits(info: dict[str, Any], demos: Demonstrations, field: str = "--data") -> None:
    """Refuse a dataset whose agents or goals differ from the data the run (config.json) saw."""
    seen = info["data"]
    for key, actual in (("n_agents", demos.n_agents), ("n_goals", demos.n_goals)):
        if seen[key] != actual:
            raise InputError(f"{field}: the dataset has {key}={actual} but the run was trained with "
                             f"{seen[key]}; use data of the same shape or train a new run")
