"""The trainer every method shares: the EM loop around the M-step (eq. 8, lga.m_step).

A method (lga.methods) says which goal each (step, agent) pair is trained on, as weights over
the K candidate goals; lga.m_step fits the shared Gaussian decoder on those weighted pairs and
`train` alternates the two, checkpointing into a run folder (lga.runs) when given one.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lga.checkpoints import load_checkpoint, save_checkpoint, save_model
from lga.config import Device, TrainConfig
from lga.data.dataset import Demonstrations
from lga.data.format import checksum
from lga.errors import InputError
from lga.io import sweep_temp
from lga.lock import hold
from lga.m_step import fixed_updates, flat_adam, m_step
from lga.methods import make_method
from lga.methods.base import Assignment, Loss, Method, Monitor, TrainingData
from lga.models import DecoderSpec, GaussianPolicy
from lga.progress import ProgressBar
from lga.runs import CHECKPOINT, METRICS, MODEL, read_run_info, start_run, write_metrics

MetricsLog = Callable[[list[dict[str, float]]], None]  # every metrics row so far, after each write


@dataclass
class TrainResult:
    """The trained decoder and what training recorded."""

    model: GaussianPolicy  # the acting policy
    metrics: list[dict[str, float]]
    restart: int = 0  # which EM restart training went on from (TrainConfig.restarts)
    restart_evidence: list[float] = field(default_factory=list)  # each restart's log evidence
    # EM's last decoder where the final fit refitted the acting policy on goal pursuit (lambda is
    # scored under it); None where `model` is that decoder
    em_decoder: GaussianPolicy | None = None

    @property
    def scorer(self) -> GaussianPolicy:
        """The decoder lambda is inferred under: EM's last one."""
        return self.model if self.em_decoder is None else self.em_decoder


def resolve_device(device: Device) -> torch.device:
    """The torch device a run trains on.

    Args:
        device: "cpu" or "cuda".

    Returns:
        torch.device(device).

    Raises:
        InputError: "cuda" without CUDA, or another name.
    """
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda: CUDA is not available on this machine; use --device cpu")
    if device not in ("cpu", "cuda"):
        raise InputError(f"--device {device}: use cpu or cuda")
    return torch.device(device)


def config_difference(a: TrainConfig, b: TrainConfig) -> str:
    """The first field (dotted for the decoder's) in which two configurations differ, or ''.

    Args:
        a: the configuration the run was started with ("there").
        b: the one given now.

    Returns:
        "field (value there, value now)", in field order, or "" when they are equal.
    """
    da, db = a.to_dict(), b.to_dict()
    for key in da:
        if key == "model":
            for sub in da["model"]:
                if da["model"][sub] != db["model"][sub]:
                    return f"model.{sub} ({da['model'][sub]!r} there, {db['model'][sub]!r} now)"
        elif da[key] != db[key]:
            return f"{key} ({da[key]!r} there, {db[key]!r} now)"
    return ""


def most_em_steps(cfg: TrainConfig, data: TrainingData) -> int | None:
    """max_iterations read as a budget of M-step work: where m_step_balance lengthens M-steps
    past steps_per_iteration, EM stops after the same max_iterations x steps_per_iteration Adam
    updates, but not before `iterations` EM steps (many agents: the share of assignments that
    changes between E-steps levels off near settle_tol, ~0.3 % at N = 50, so the cap is what ends EM).

    Args:
        cfg: iterations, max_iterations, steps_per_iteration, and fixed_updates' fields.
        data: the training data (fixed_updates).

    Returns:
        The most EM steps (None: no cap, `iterations` exactly).
    """
    if cfg.max_iterations is None:
        return None
    updates = fixed_updates(cfg, data)
    if cfg.tol is not None or updates <= cfg.steps_per_iteration:
        return cfg.max_iterations
    return max(cfg.iterations, math.ceil(cfg.max_iterations * cfg.steps_per_iteration / updates))


def settled(cfg: TrainConfig, iteration: int, changed: float) -> bool:
    """Whether training ends after `iteration` (0-based): at least `iterations` done and, with
    `max_iterations`, the share of assignments that changed in the last E-step at most settle_tol
    (a fixed assignment, bc's or oracle's, changes nothing: it ends at `iterations`, or at the
    third iteration, the first with two E-steps to compare).

    Args:
        cfg: iterations, max_iterations and settle_tol.
        iteration: the iteration just done, 0-based.
        changed: the share of (step, agent) argmax goals that changed in its E-step (NaN when
            there is nothing to compare yet).

    Returns:
        True when training stops here.
    """
    if iteration + 1 < cfg.iterations:
        return False
    if cfg.max_iterations is None or iteration + 1 >= cfg.max_iterations:
        return True
    return changed <= cfg.settle_tol  # False for NaN: no two E-steps compared yet


def check_trainable(demos: Demonstrations) -> None:
    """Refuse data no method can train on: positions whose dimension is not the goals', or
    images the conv encoder cannot read (K < N, agents sharing goals, is the methods' to judge).

    Args:
        demos: the training data.

    Raises:
        InputError: positions of another dimension than the goals, images under 4 x 4, or
            observations neither [D] nor [C, H, W].
    """
    if demos.positions is not None and demos.positions.shape[-1] != demos.goal_dim:
        raise InputError(f"--data: positions of dimension {demos.positions.shape[-1]} for goals of "
                         f"{demos.goal_dim}; the relative goal input needs the same")
    shape = demos.obs_shape
    if len(shape) == 3 and (shape[1] < 4 or shape[2] < 4):
        raise InputError(f"--data: images {shape} ([C, H, W]) must be at least 4 x 4 for the conv encoder")
    if len(shape) not in (1, 3):
        raise InputError(f"--data: observations of shape {shape}: the decoder reads vectors [D] or "
                         "images [C, H, W]")


def make_decoder(demos: Demonstrations, cfg: TrainConfig) -> GaussianPolicy:
    """The decoder the dataset needs (lga.models.DecoderSpec), built with cfg's seed.

    Args:
        demos: the training data (its spec).
        cfg: the decoder's architecture (cfg.model) and seed; torch's global RNG is seeded with it.

    Returns:
        The freshly initialised decoder, on the CPU.
    """
    torch.manual_seed(cfg.seed)
    return GaussianPolicy(DecoderSpec.from_demonstrations(demos), cfg.model)


def _restore(run: Path, state: dict[str, Any], model: GaussianPolicy, opt: torch.optim.Optimizer,
             generator: torch.Generator, method: Method, cfg: TrainConfig) -> None:
    """Load a checkpoint's states into the fresh objects; one that does not fit is an InputError."""
    fresh = method.state_dict()
    try:
        for key, value in fresh.items():  # the method's state must have the shapes it would have
            saved = state["method"][key]
            if isinstance(value, torch.Tensor) and not (isinstance(saved, torch.Tensor) and
                                                        saved.shape == value.shape and
                                                        saved.dtype == value.dtype):
                raise ValueError(f"method state {key}")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        generator.set_state(state["generator"])
        method.load_state_dict(state["method"])
    except (RuntimeError, KeyError, TypeError, ValueError, IndexError) as e:
        raise InputError(f"--resume {run}: checkpoint.pt does not fit the run's configuration "
                         f"({type(e).__name__}); start the run again with --force") from None
    cap = cfg.max_iterations or cfg.iterations
    if not 0 <= state["iteration"] <= cap or len(state["metrics"]) != state["iteration"]:
        raise InputError(f"--resume {run}: checkpoint.pt is at iteration {state['iteration']} of "
                         f"{cap} with {len(state['metrics'])} metric rows; start the run again "
                         "with --force")


def train(demos: Demonstrations, cfg: TrainConfig, run_dir: str | Path | None = None,
          resume: bool = False, monitor: Monitor | None = None, progress: bool = False,
          stop_after: int | None = None, method: Method | None = None,
          data_path: str | Path | None = None, log: MetricsLog | None = None) -> TrainResult:
    """Train `cfg.method` (or the given `method` object) on demos, with the decoder the data
    needs (lga.models.DecoderSpec: vectors or images, continuous or discrete actions).

    Args:
        demos: the demonstrations; only their unlabelled view reaches a learner (the oracle
            baseline excepted, which reads the hidden labels by name).
        cfg: the training configuration (`lga.config.preset_config(method)` for the presets).
        run_dir: a run folder: hold its lock, checkpoint every iteration and write metrics
            there (lga.runs), and model.pt at the end.
        resume: continue from run_dir's checkpoint to exactly the result of an uninterrupted
            run (a folder with no checkpoint yet starts afresh).
        monitor: called after each iteration with (iteration, weights); returns extra metrics.
        progress: show a progress bar.
        stop_after: end the loop after that many iterations, as an interruption would (tests).
        method: a method object to use instead of cfg.method's.
        data_path: the dataset's file, recorded in run_dir's config.json (so `lga train --resume`
            finds it).
        log: called with every metrics row so far each time run_dir's metrics.csv is written
            (e.g. lga.monitoring.TensorBoardLog).

    Returns:
        The trained decoder and one metrics row per iteration (with cfg.restarts > 1, also the
        restart training went on from and each restart's log evidence).
    """
    torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device)
    check_trainable(demos)
    if method is None:
        method = make_method(cfg, demos)
    run = Path(run_dir) if run_dir is not None else None
    with hold(run, f"training {cfg.method}") if run is not None else contextlib.nullcontext():
        return _train(demos, cfg, device, method, run, resume, monitor, progress, stop_after, data_path, log)


def restart_seed(seed: int, restart: int) -> int:
    """The seed of restart `restart` of a run seeded `seed`: restart 0 is the run's own seed (so
    restarts = 1 is the plain run), the others are drawn from SeedSequence([seed, restart]) so they
    never coincide with another run's plain seed in a seed sweep.

    Args:
        seed: the run's seed.
        restart: the restart index, 0-based.

    Returns:
        `seed` for restart 0, else a 32-bit seed.
    """
    if restart == 0:
        return seed
    return int(np.random.SeedSequence([seed, restart]).generate_state(1, np.uint32)[0])


@dataclass
class _Start:
    """One initialisation's training state: what a checkpoint holds, and the last E-step's argmax."""

    model: GaussianPolicy
    opt: torch.optim.Optimizer
    generator: torch.Generator
    method: Method
    metrics: list[dict[str, float]]
    previous: torch.Tensor | None = None  # [T, N] argmax goals of the last E-step
    em_decoder: GaussianPolicy | None = None  # EM's last decoder, kept by a final fit on goal pursuit


def _fresh_start(demos: Demonstrations, cfg: TrainConfig, device: torch.device, method: Method) -> _Start:
    model = make_decoder(demos, cfg).to(device)
    return _Start(model, flat_adam(model, cfg.lr), torch.Generator().manual_seed(cfg.seed), method, [])


def _iteration(s: _Start, assignment: Assignment, data: TrainingData, cfg: TrainConfig, it: int,
               restart: int, t0: float, monitor: Monitor | None,
               loss: Loss | None = None, fit_weights: torch.Tensor | None = None) -> dict[str, float]:
    """The M-step on an E-step's assignment (with the method's loss, or `loss`; on its weights,
    or `fit_weights`), and the iteration's metrics row (appended to s), read off the assignment.
    """
    kind = loss or s.method.loss
    weights = assignment.weights if fit_weights is None else fit_weights
    objective, steps = m_step(s.model, s.opt, weights, data, kind, cfg, s.generator)
    argmax = assignment.weights.argmax(-1).cpu()  # [T, N]
    changed = math.nan if s.previous is None or it < 2 else float((argmax != s.previous).float().mean())
    s.previous = argmax
    row = {"iteration": it + 1, "log_evidence": assignment.log_evidence, "objective": objective,
           "m_steps": steps, **assignment.extras, "changed": changed,
           **({"restart": restart} if (cfg.restarts or 1) > 1 else {}),
           "seconds": round(time.perf_counter() - t0, 3)}
    if monitor is not None:
        row.update(monitor(it, assignment.weights))
    s.metrics.append(row)
    return row


def _choose_start(first: _Start, demos: Demonstrations, cfg: TrainConfig, device: torch.device,
                  data: TrainingData, t0: float, monitor: Monitor | None
                  ) -> tuple[_Start, Assignment | None, int, list[float]]:
    """EM restarts: each of cfg.restarts initialisations (seeds `restart_seed`; restart 0 is
    `first`, the run's own fresh start) runs up to restart_iterations EM steps, then one E-step
    scores it by its log evidence log p(a | o, G); the best goes on (its scoring E-step is the
    next iteration's). Labels are never read. A method whose E-step reports no evidence (a fixed
    assignment) keeps the first start.

    Returns the chosen start, its pending assignment (None once settled), its index and every
    restart's log evidence.
    """
    pristine = copy.deepcopy(first.method)  # each later restart's method starts from this
    warmup = min(cfg.restart_iterations, cfg.max_iterations or cfg.iterations)
    best: tuple[_Start, Assignment | None, int] | None = None
    evidence: list[float] = []
    for r in range(cfg.restarts or 1):
        s = first if r == 0 else \
            _fresh_start(demos, replace(cfg, seed=restart_seed(cfg.seed, r)), device, copy.deepcopy(pristine))
        for it in range(warmup):
            row = _iteration(s, s.method.assign(s.model, data, it), data, cfg, it, r, t0, monitor)
            if settled(cfg, it, row["changed"]):
                break
        pending = None if settled(cfg, len(s.metrics) - 1, s.metrics[-1]["changed"]) else \
            s.method.assign(s.model, data, len(s.metrics))
        score = pending.log_evidence if pending is not None else s.metrics[-1]["log_evidence"]
        evidence.append(score)
        if math.isnan(score):  # nothing to compare restarts by
            return s, pending, r, evidence
        if best is None or score > evidence[best[2]]:
            best = (s, pending, r)
    assert best is not None
    return best[0], best[1], best[2], evidence


def _final_fit(s: _Start, data: TrainingData, cfg: TrainConfig, restart: int, t0: float,
               monitor: Monitor | None, bar: Any = None) -> None:
    """After EM stops, the acting policy: one more E-step under the final decoder, then an M-step
    whose mean is fitted by squared error, as bc's and the oracle's are, and its std by the
    likelihood given that mean ("mean-mse"): a mean fitted by the likelihood weighs each row by
    the decoder's own 1 / std^2, which acts worse on little data and where the rows no goal
    explains well are the ones to act on (docs/decisions/em-schedule.md, oracle-loss.md).

    With lga's commitment chain it runs at every data size, iterations x steps_per_iteration
    updates (bc's and the oracle's budget) on lambda times q(c = committed): the acting policy is
    fitted to goal pursuit, not to the waiting or drifting of agents that have not committed
    yet, which EM's M-steps (eq. 8 on lambda alone) fit so that the E-step explains them.
    Without it, it tops the run's updates up to that budget where capped M-steps on little data
    left the decoder short, and does nothing where they did not. Nothing happens when M-steps
    run to a tolerance (the paper). It starts from the last checkpoint's state, so a resume
    redoes it to the same bits; its row is not checkpointed.
    """
    budget = cfg.iterations * cfg.steps_per_iteration
    # lga's commitment chain tells goal pursuit from waiting (Assignment.committed); asked before
    # the E-step, whose prior M-steps would otherwise move a run that gets no final fit
    pursuit = getattr(s.method, "committing", False)
    updates = budget if pursuit else budget - sum(int(r["m_steps"]) for r in s.metrics)
    if cfg.tol is not None or updates <= 0:
        return
    it = len(s.metrics)
    if bar is not None:
        bar.set_description(f"{cfg.method} final fit ({updates} updates)")
    fit = replace(cfg, steps_per_iteration=updates, step_epochs=None)
    loss: Loss = "mean-mse" if s.method.loss == "nll" else s.method.loss
    assignment = s.method.assign(s.model, data, it)
    weights = assignment.weights  # [T, N, K]
    if assignment.committed is not None:
        weights = weights * assignment.committed[..., None]
        # lambda on new data stays EM's: the refitted decoder's std, given a squared-error mean,
        # tells goals apart less well (lga infer on relay and handoff)
        s.em_decoder = copy.deepcopy(s.model).eval()
    _iteration(s, assignment, data, fit, it, restart, t0, monitor, loss, weights)
    s.metrics[-1]["final_fit"] = 1  # marks the row in metrics.csv (and `lga train`'s report)


def _train(demos: Demonstrations, cfg: TrainConfig, device: torch.device, method: Method,
           run: Path | None, resume: bool, monitor: Monitor | None, progress: bool,
           stop_after: int | None, data_path: str | Path | None = None,
           log: MetricsLog | None = None) -> TrainResult:
    data = TrainingData.from_demonstrations(demos, device, cfg.candidate_count(demos.n_goals))
    user_cfg, cfg = cfg, replace(cfg, max_iterations=most_em_steps(cfg, data),  # as written; as run
                                 restarts=cfg.restart_count(data.shape[0] * data.shape[1]))
    s = _fresh_start(demos, cfg, device, method)
    restart, evidence = 0, []
    pending: Assignment | None = None  # the next iteration's E-step, when the restarts made it
    start, resumed_at = 0, -1
    if run is not None:
        sweep_temp(run)  # what killed writers left here; we hold the folder's lock
        if resume and (run / CHECKPOINT).is_file():
            info = read_run_info(run)
            diff = config_difference(TrainConfig.from_dict(info["train"]), user_cfg)
            if diff:
                raise InputError(f"--resume {run}: the run was started with another {diff}; "
                                 "resume with the same settings or start a new run")
            if info["data"]["sha256"] != checksum(demos.unlabeled().arrays()):
                raise InputError(f"--resume {run}: --data differs from the dataset the run started on")
            state = load_checkpoint(run / CHECKPOINT)
            _restore(run, state, s.model, s.opt, s.generator, s.method, cfg)
            argmax = state.get("argmax")
            if argmax is not None and tuple(argmax.shape) != data.shape[:2]:
                raise InputError(f"--resume {run}: checkpoint.pt's argmax has shape {tuple(argmax.shape)}, "
                                 f"not the data's {data.shape[:2]}; start the run again with --force")
            s.metrics = list(state["metrics"])
            start = resumed_at = int(state["iteration"])
            s.previous = state.get("argmax")
            restart, evidence = int(state.get("restart", 0)), list(state.get("restart_evidence", []))
        else:
            start_run(run, user_cfg, demos, data_path)
    t0 = time.perf_counter() - (s.metrics[-1]["seconds"] if s.metrics else 0.0)
    if (cfg.restarts or 1) > 1 and start == 0:
        # No checkpoint is written until the choice is made: a run killed before it starts over.
        s, pending, restart, evidence = _choose_start(s, demos, cfg, device, data, t0, monitor)
        start = len(s.metrics)
    cap = cfg.max_iterations or cfg.iterations
    if s.metrics and settled(cfg, len(s.metrics) - 1, s.metrics[-1]["changed"]):
        start = cap  # killed after its last checkpoint, before model.pt: nothing left to train
    # EM runs until the goals settle (max_iterations: at most): the bar counts to the fewest EM steps
    # and grows one step at a time past them, so it never promises a length it does not know.
    least = cfg.iterations if cfg.max_iterations is not None else cap
    bar = ProgressBar(desc=f"{cfg.method} EM", unit="step", disable=not progress, initial=start,
                      total=max(least, start + 1 if start < cap else start))
    for it in range(start, cap):
        # E-step (or the fixed assignment of bc / oracle), then M-step.
        if pending is not None:
            assignment, pending = pending, None
        elif resumed_at == it:  # the first use of a checkpoint's method state tells if it fits
            try:
                assignment = s.method.assign(s.model, data, it)
            except (RuntimeError, ValueError, IndexError) as e:
                raise InputError(f"--resume {run}: checkpoint.pt's method state does not fit the run "
                                 f"({type(e).__name__}); start the run again with --force") from None
        else:
            assignment = s.method.assign(s.model, data, it)
        row = _iteration(s, assignment, data, cfg, it, restart, t0, monitor)
        bar.set_postfix({k: f"{v:.4g}" for k, v in row.items() if k in
                         ("log_evidence", "objective", "acc_step", "acc_episode") and math.isfinite(v)})
        bar.update(1)
        if bar.n >= bar.total and it + 1 < cap and not settled(cfg, it, row["changed"]):
            bar.total = bar.n + 1
            bar.refresh()
        if run is not None:
            save_checkpoint(run / CHECKPOINT, {
                "iteration": it + 1, "model": s.model.state_dict(), "optimizer": s.opt.state_dict(),
                "generator": s.generator.get_state(), "method": s.method.state_dict(),
                "metrics": s.metrics, "argmax": s.previous, "restart": restart,
                "restart_evidence": evidence})
            write_metrics(run / METRICS, s.metrics)
            if log is not None:
                log(s.metrics)
        if settled(cfg, it, row["changed"]) or (stop_after is not None and it + 1 >= stop_after):
            break
    metrics = s.metrics
    done = bool(metrics) and (len(metrics) >= cap or settled(cfg, len(metrics) - 1, metrics[-1]["changed"]))
    if done and cfg.final_fit:
        _final_fit(s, data, cfg, restart, t0, monitor, bar)
    bar.close()
    if run is not None and (done or resumed_at == len(metrics)):
        # (a resume with nothing left to train: a kill may have left metrics a row behind)
        write_metrics(run / METRICS, metrics)
        if log is not None:
            log(metrics)
    if run is not None and done:
        save_model(run / MODEL, s.model, s.method.state_dict(), s.em_decoder)
    return TrainResult(model=s.model, metrics=metrics, restart=restart, restart_evidence=evidence,
                       em_decoder=s.em_decoder)
