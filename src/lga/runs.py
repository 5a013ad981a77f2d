"""Run folders on disk: what a training run writes and how every CLI verb reads it back.

A run folder holds `config.json` (the training configuration, the dataset it saw with its
SHA-256 and environment, versions), `metrics.csv` (one row per iteration), `checkpoint.pt`
(model, optimiser, RNG and method state; a resume is exact) and, once finished, `model.pt`.
Every file is written atomically and loaded with `weights_only=True`. `lga train` and the
cells of `lga reproduce` write the same format.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lga import __version__
from lga.config import EnvConfig, ExpertConfig, TrainConfig
from lga.data import Demonstrations, checksum
from lga.errors import InputError
from lga.io import atomic_write
from lga.models import GaussianPolicy

CONFIG, METRICS, CHECKPOINT, MODEL = "config.json", "metrics.csv", "checkpoint.pt", "model.pt"


def data_info(demos: Demonstrations) -> dict[str, Any]:
    """What a run records of its dataset: shape, the unlabelled checksum and where it came from."""
    return {"episodes": demos.n_episodes, "n_agents": demos.n_agents, "n_goals": demos.n_goals,
            "horizon": demos.horizon, "sha256": checksum(demos.unlabeled().arrays()),
            "env": demos.metadata.get("env", {}), "expert": demos.metadata.get("expert", {})}


def start_run(run: Path, cfg: TrainConfig, demos: Demonstrations) -> None:
    """Make `run` a fresh run folder: the artefacts of any earlier run there go first, then the
    new config.json, so no verb can read an old model under a new configuration."""
    run.mkdir(parents=True, exist_ok=True)
    for name in (MODEL, CHECKPOINT, METRICS, CONFIG):
        (run / name).unlink(missing_ok=True)
    info = {"train": cfg.to_dict(), "data": data_info(demos), "torch_threads": cfg.threads,
            "versions": {"lga": __version__, "torch": torch.__version__, "numpy": np.__version__}}
    with atomic_write(run / CONFIG, "w") as f:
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
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for a damaged file
        raise InputError(f"{path}: corrupt checkpoint ({type(e).__name__}); retrain the run") from None
    if not isinstance(state, dict):
        raise InputError(f"{path}: not an lga checkpoint; retrain the run")
    return state


def save_model(run: Path, model: GaussianPolicy, method_state: dict[str, Any] | None = None) -> None:
    """RUN/model.pt: the decoder, and the method's learned state (e.g. lga's switch rate), so
    inference on new data uses what training learned."""
    save_checkpoint(run / MODEL, {"model": model.state_dict(), "in_dim": model.in_dim,
                                  "method": method_state or {}})


@dataclass
class Run:
    """A trained run loaded from disk."""

    path: Path
    model: GaussianPolicy
    config: TrainConfig
    info: dict[str, Any]  # config.json: training config, the data it saw, versions
    method_state: dict[str, Any] = field(default_factory=dict)  # e.g. lga's learned switch rate


def read_run_info(run_dir: str | Path) -> dict[str, Any]:
    """RUN/config.json, checked to hold a valid training configuration."""
    run = Path(run_dir)
    cfg_path = run / CONFIG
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


def is_finished(run_dir: str | Path) -> bool:
    return (Path(run_dir) / MODEL).is_file()


def load_run(run_dir: str | Path) -> Run:
    """Load RUN/config.json and RUN/model.pt; a missing or damaged run is an InputError."""
    run = Path(run_dir)
    info = read_run_info(run)
    cfg = TrainConfig.from_dict(info["train"])
    if not is_finished(run) and (run / CHECKPOINT).is_file():
        raise InputError(f"RUN {run}: training has not finished (no model.pt); continue it with "
                         f"`lga train --out {run} --resume`")
    state = load_checkpoint(run / MODEL)
    try:
        model = GaussianPolicy(int(state["in_dim"]), cfg.model)
        model.load_state_dict(state["model"])
    except (RuntimeError, KeyError, TypeError, ValueError) as e:
        raise InputError(f"RUN {run}: model.pt does not fit config.json ({type(e).__name__}); "
                         "retrain the run") from None
    method_state = state.get("method", {})
    if not isinstance(method_state, dict):
        raise InputError(f"RUN {run}: model.pt holds no valid method state; retrain the run")
    return Run(path=run, model=model.eval(), config=cfg, info=info, method_state=method_state)


def check_data_fits(info: dict[str, Any], demos: Demonstrations, field: str = "--data") -> None:
    """Refuse a dataset whose agents or goals differ from the data the run (config.json) saw."""
    seen = info["data"]
    for key, actual in (("n_agents", demos.n_agents), ("n_goals", demos.n_goals)):
        if seen[key] != actual:
            raise InputError(f"{field}: the dataset has {key}={actual} but the run was trained with "
                             f"{seen[key]}; use data of the same shape or train a new run")


def _known(cls: type, values: dict[str, Any]) -> dict[str, Any]:
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in values.items() if k in names}


def run_env(run: Run, builtin: bool = False, what: str = "evaluate") -> tuple[EnvConfig, ExpertConfig]:
    """The environment (and expert) a run's data came from, rebuilt from its config.json.

    A run trained on data from elsewhere (e.g. `Demonstrations.from_arrays`) has no built-in
    environment to be scored in; with `builtin` the built-in one is used with the run's N and K.
    """
    data = run.info["data"]
    env, expert = data.get("env") or {}, data.get("expert") or {}
    if not env:
        if not builtin:
            raise InputError(f"{what} {run.path}: the run's data did not come from lga's environment "
                             "(no env in its metadata); pass --builtin-env to use the built-in "
                             "navigation env with the run's N and K")
        env = {"n_agents": data["n_agents"], "n_goals": data["n_goals"]}
    try:
        return EnvConfig(**_known(EnvConfig, env)), ExpertConfig(**_known(ExpertConfig, expert))
    except (TypeError, ValueError) as e:
        raise InputError(f"RUN {run.path}: config.json holds an invalid environment ({e}); "
                         "retrain the run") from None
