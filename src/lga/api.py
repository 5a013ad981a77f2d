"""The library's entry points: load a run, train, evaluate and infer, each taking a path or an
object where a user would pass either, and refusing a bad argument with the CLI's InputError.
"""

from __future__ import annotations

import typing
from pathlib import Path
from typing import Any

import numpy as np

from lga.checkpoints import check_finite
from lga.config import EnvConfig, ExpertConfig, MethodName, Posterior, TrainConfig, preset_config
from lga.data.dataset import Demonstrations
from lga.errors import InputError
from lga.models import GaussianPolicy
from lga.options import apply
from lga.runs import Run, check_data_fits, check_decoder_fits, load_run

RunLike = str | Path | Run
DataLike = str | Path | Demonstrations


def load(run: RunLike) -> Run:
    """A finished run folder: its config, trained model (`run.model.act(obs, goal)`), method
    state and the environment its data came from (`run.env`, None for data from elsewhere).
    """
    if isinstance(run, Run):
        return run
    if not isinstance(run, str | Path):
        raise InputError(f"run: expected a run folder or a Run, got {type(run).__name__}")
    return load_run(run)


def _data(data: DataLike, field: str = "data") -> Demonstrations:
    if isinstance(data, Demonstrations):
        return data
    if not isinstance(data, str | Path):
        raise InputError(f"{field}: expected a dataset file or Demonstrations, got {type(data).__name__}")
    return Demonstrations.load(data, field=field)


def train(data: DataLike, config: MethodName | TrainConfig = "lga", *, out: str | Path | None = None,
          resume: bool = False, progress: bool = False, tensorboard: bool = False, **options: Any) -> Any:
    """Train a method on demonstrations.

    Args:
        data: the demonstrations, or their file.
        config: a method name (its default preset) or a whole TrainConfig.
        out: a run folder to checkpoint into and write model.pt (None: nothing is written).
        resume: continue the interrupted run in `out`.
        progress: show a progress bar.
        tensorboard: also log every EM step's metrics to OUT/tensorboard (lga.monitoring; needs
            `out` and the tensorboard extra).
        **options: TrainConfig fields on top of `config` (e.g. seed=1, preset="paper").

    Returns:
        lga.trainer.TrainResult: the trained `model` and one `metrics` row per EM step.
    """
    from lga.evaluation import label_monitor
    from lga.trainer import train as run_training

    demos = _data(data)
    if isinstance(config, TrainConfig):
        cfg = apply(config, options)
    elif config in typing.get_args(MethodName):
        preset = options.pop("preset", "default")
        cfg = apply(preset_config(config, preset), options)
    else:
        raise InputError(f"config: {config!r} is neither a method ({', '.join(typing.get_args(MethodName))}) "
                         "nor a TrainConfig")
    log = None
    if tensorboard:
        from lga.monitoring import TensorBoardLog

        if out is None:
            raise InputError("tensorboard: the event files go into the run folder; give out=")
        log = TensorBoardLog(out)
    try:
        return run_training(demos, cfg, run_dir=out, resume=resume, progress=progress,
                            monitor=label_monitor(demos), log=log,
                            data_path=data if isinstance(data, str | Path) else None)
    finally:
        if log is not None:
            log.close()


def evaluate(policy: RunLike | GaussianPolicy, env: EnvConfig | None = None, *, episodes: int = 100,
             seed: int = 0, assignment: list[int] | None = None,
             schedule: list[tuple[int, list[int]]] | None = None,
             expert: ExpertConfig | None = None) -> dict[str, Any]:
    """Section 4's protocol: the policy, the expert, random networks and a zero action on the same
    episodes, and the normalised reward.

    Args:
        policy: a run folder, a Run, or a trained decoder.
        env: the environment to roll out in; None: the run's own (a bare decoder: the paper's task).
        episodes: rollouts per policy.
        seed: the rollouts' seed.
        assignment: goal index per agent for every episode (re-tasking).
        schedule: [(step, assignment), ...] re-tasking at given steps.
        expert: the expert to compare with; None: the run's own.

    Returns:
        lga.evaluation.evaluate's report.
    """
    from lga.evaluation import evaluate as run_evaluation
    from lga.runs import run_env

    if isinstance(policy, GaussianPolicy):
        check_finite(policy, "policy")
        model, env_config, expert_config = policy, env or EnvConfig(), expert
    else:
        run = load(policy)
        run_env_config, run_expert = run_env(run, builtin=env is not None)
        model, env_config, expert_config = run.model, env or run_env_config, expert or run_expert
    obs_dim = int(np.prod(model.spec.obs_shape)) if model.spec.render is None else env_config.obs_dim
    if len(model.spec.obs_shape) == 1 and obs_dim != env_config.obs_dim:
        raise InputError(f"env: the policy reads observations of width {obs_dim} but this env's have "
                         f"{env_config.obs_dim} (N={env_config.n_agents}); use the run's own env")
    return run_evaluation(model, env_config, episodes=episodes, seed=seed, assignment=assignment,
                          expert_config=expert_config, schedule=schedule)


def infer(run: RunLike, data: DataLike, posterior: Posterior | None = None) -> np.ndarray:
    """The goal weights a trained run gives each (episode, step, agent) of a dataset: lga's
    posterior lambda (or the method's own assignment), from the unlabelled data.

    Args:
        run: a finished run folder, or a Run.
        data: the demonstrations to explain (the run's N and K), or their file.
        posterior: for lga runs, another posterior than the run's ("chain", "episode", "step").

    Returns:
        lambda [M, H, N, K], rows summing to one; its argmax over K is the inferred goal.
    """
    from lga.methods import inferred_assignment

    loaded, demos = load(run), _data(data)
    cfg = loaded.config
    if posterior is not None:
        if cfg.method != "lga":
            raise InputError(f"posterior: only lga has a posterior; this run is {cfg.method}")
        cfg = apply(cfg, {"posterior": posterior})
    check_data_fits(loaded.info, demos, field="data")
    check_decoder_fits(loaded.model.spec, demos, field="data")
    return inferred_assignment(loaded.scorer, cfg, demos, loaded.method_state)


