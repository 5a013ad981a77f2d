"""Run folders on disk: what a training run writes, the state a folder is in, and how every
CLI verb reads it back.

A run folder holds `config.json` (the training configuration, the dataset it saw with its
SHA-256 and environment, versions), `metrics.csv` (one row per iteration), `checkpoint.pt`
(model, optimiser, RNG and method state; a resume is exact) and, once finished, `model.pt`.
Every file is written atomically; checkpoints are loaded with `weights_only=True` after their
zip directory is checked, and every file read back is validated, so a damaged or hand-edited
one is an InputError naming it. `lga train` and the cells of `lga reproduce` write the same
format, each holding the folder's lock (lga.lock) for the run's life.

A folder is in one of four states (`run_state`), read the same way by every verb:
empty (no checkpoint and no model: nothing to lose), running (another process holds its
lock), interrupted (a checkpoint but no model: `--resume` continues it) and finished (model.pt).
"""

from __future__ import annotations

import csv
import io
import json
import zipfile
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lga import __version__
from lga.checkpoints import RETRAIN, check_finite, load_model_state
from lga.config import EnvConfig, ExpertConfig, ModelConfig, TrainConfig
from lga.data.dataset import Demonstrations
from lga.data.format import checksum
from lga.data.reader import gib
from lga.errors import InputError
from lga.io import atomic_write, temp_files
from lga.lock import LOCK, InUse, hold, in_use_message, is_locked
from lga.models import DecoderSpec, GaussianPolicy
from lga.schema import of_dataclass, parse_json, require, validate

CONFIG, METRICS, CHECKPOINT, MODEL = "config.json", "metrics.csv", "checkpoint.pt", "model.pt"


TENSORBOARD = "tensorboard"  # lga.monitoring's event files (lga train --tensorboard)
RUN_FILES = (CONFIG, METRICS, CHECKPOINT, MODEL, LOCK, TENSORBOARD)


EMPTY, RUNNING, INTERRUPTED, FINISHED = "empty", "running", "interrupted", "finished"


MAX_CONFIG_BYTES = 1024**2




CONFIG_SCHEMA: dict[str, Any] = {
    "train": of_dataclass(TrainConfig),
    "data": {"episodes": int, "n_agents": int, "n_goals": int, "horizon": int, "sha256": str, "path": str,
             "env": of_dataclass(EnvConfig), "expert": {**of_dataclass(ExpertConfig), "name": str}},
    "torch_threads": int, "versions": {"*": str},
}


def run_state(run: str | Path) -> str:
    """empty, running, interrupted or finished (see the module's docstring); creates nothing.

    Args:
        run: the run folder (it need not exist: then "empty").

    Returns:
        One of EMPTY, RUNNING, INTERRUPTED, FINISHED; RUNNING wins over the files (another
        process holds the lock exclusively).
    """
    run = Path(run)
    if is_locked(run):
        return RUNNING
    if (run / MODEL).is_file():
        return FINISHED
    if (run / CHECKPOINT).is_file():
        return INTERRUPTED
    return EMPTY


def check_run_folder(run: Path, field: str = "--out") -> None:
    """`run` may become a run folder: not a file, and not a folder of other things.

    Args:
        run: the intended run folder.
        field: the option named in the message.

    Raises:
        InputError: `run` is a file, or a folder without config.json that holds files other
            than a run's and our temporary files.
    """
    if run.exists() and not run.is_dir():
        raise InputError(f"{field} {run}: is a file; give a folder for the run")
    if run.is_dir() and not (run / CONFIG).exists():
        ours = set(RUN_FILES) | {p.name for p in temp_files(run)}
        other = sorted(p.name for p in run.iterdir() if p.name not in ours)
        if other:
            raise InputError(f"{field} {run}: not a run folder (it holds {', '.join(other[:3])}"
                             f"{', ...' if len(other) > 3 else ''}); give a new or empty folder")


def plan_run(run: Path, resume: bool, force: bool, field: str = "--out") -> bool:
    """Whether `lga train` on `run` resumes (True) or starts afresh (False), from the folder's
    state and the flags; a refusal names the fix. Run before and again under the lock.

    Args:
        run: the run folder.
        resume: --resume was given.
        force: --force was given (replace whatever is there; it wins over resume).
        field: the option named in the message.

    Returns:
        True to resume an interrupted or finished run; False for an empty folder or with force.

    Raises:
        InUse: another process is training there.
        InputError: not a run folder, or a finished / interrupted run without --force / --resume.
    """
    check_run_folder(run, field)
    state = run_state(run)
    if state == RUNNING:
        raise InUse(in_use_message(run))
    if state == EMPTY or force:
        return False  # nothing to lose (a run killed before its first checkpoint), or replaced
    if resume:
        return True
    if state == FINISHED:
        raise InputError(f"{field} {run}: a finished run is there; pass --force to replace it")
    raise InputError(f"{field} {run}: an interrupted run is there; pass --resume to continue it "
                     "or --force to replace it")


def remove_tensorboard(run: Path) -> None:
    """Remove an earlier run's TensorBoard event files (RUN/tensorboard/*tfevents*) and the folder
    once empty; a link there is removed itself, never followed.

    Args:
        run: the run folder.
    """
    folder = run / TENSORBOARD
    if folder.is_symlink():
        folder.unlink()
        return
    if not folder.is_dir():
        return
    for p in folder.iterdir():
        if "tfevents" in p.name and (p.is_symlink() or p.is_file()):
            p.unlink()
    if not any(folder.iterdir()):
        folder.rmdir()


def data_info(demos: Demonstrations) -> dict[str, Any]:
    """What a run records of its dataset: shape, the unlabelled checksum and where it came from.

    Args:
        demos: the training data.

    Returns:
        config.json's "data": episodes, n_agents, n_goals, horizon, sha256 of the unlabelled
        arrays, and the metadata's env and expert ({} when absent: data from elsewhere) and
        source (where it names one, e.g. "kloppy").
    """
    return {"episodes": demos.n_episodes, "n_agents": demos.n_agents, "n_goals": demos.n_goals,
            "horizon": demos.horizon, "sha256": checksum(demos.unlabeled().arrays()),
            "env": demos.metadata.get("env", {}), "expert": demos.metadata.get("expert", {}),
            **({"source": demos.metadata["source"]} if isinstance(demos.metadata.get("source"), str) else {})}


def start_run(run: Path, cfg: TrainConfig, demos: Demonstrations,
              data_path: str | Path | None = None) -> None:
    """Make `run` a fresh run folder: the artefacts of any earlier run there go first (the model
    first, so every moment in between is a consistent state), then the new config.json, so no
    verb can read an old model under a new configuration. Call it holding the run's lock.

    Args:
        run: the run folder (created if missing).
        cfg: the training configuration, written with its thread count.
        demos: the training data (data_info).
        data_path: its file, recorded as data.path (absolute) for `lga train --resume`.
    """
    run.mkdir(parents=True, exist_ok=True)
    for name in (MODEL, CHECKPOINT, METRICS, CONFIG):
        (run / name).unlink(missing_ok=True)
    remove_tensorboard(run)
    data = data_info(demos)
    if data_path is not None:
        data["path"] = str(Path(data_path).absolute())
    info = {"train": cfg.to_dict(), "data": data, "torch_threads": cfg.threads,
            "versions": {"lga": __version__, "torch": torch.__version__, "numpy": np.__version__}}
    with atomic_write(run / CONFIG, "w") as f:
        json.dump(info, f, indent=2, sort_keys=True)


def write_metrics(path: Path, metrics: list[dict[str, float]]) -> None:
    """Write metrics rows as CSV, atomically.

    Args:
        path: the file (RUN/metrics.csv).
        metrics: one dict per iteration; the columns are every key in order of first
            appearance, empty where a row lacks one.
    """
    keys: list[str] = []
    for row in metrics:
        keys += [k for k in row if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(metrics)
    with atomic_write(path, "w") as f:
        f.write(buf.getvalue())


def read_metrics(run: Path) -> list[dict[str, float]]:
    """RUN/metrics.csv as numbers; a damaged file is an InputError.

    Args:
        run: the run folder.

    Returns:
        One dict per row, values as floats; empty cells left out.

    Raises:
        InputError: unreadable or not numeric (a missing file included).
    """
    path = run / METRICS
    try:
        text = path.read_text()
        rows = [{k: float(v) for k, v in row.items() if v != ""}  # a metric some rows lack
                for row in csv.DictReader(io.StringIO(text))]
    except (OSError, UnicodeDecodeError, ValueError, TypeError, csv.Error) as e:
        raise InputError(f"{path}: damaged metrics ({type(e).__name__}); continue the run with "
                         "--resume (it rewrites them) or retrain it") from None
    return rows


@dataclass
class Run:
    """A trained run loaded from disk."""

    path: Path
    model: GaussianPolicy  # the acting policy
    config: TrainConfig
    info: dict[str, Any]  # config.json: training config, the data it saw, versions
    method_state: dict[str, Any] = field(default_factory=dict)  # e.g. lga's learned switch rate
    em_decoder: GaussianPolicy | None = None  # EM's last one, kept where the final fit refitted it

    @property
    def scorer(self) -> GaussianPolicy:
        """The decoder lambda is inferred under: EM's last one."""
        return self.model if self.em_decoder is None else self.em_decoder

    @property
    def env(self) -> EnvConfig | None:
        """The environment the run's data came from; None for data from elsewhere."""
        env = self.info["data"].get("env") or {}
        return EnvConfig(**_known(EnvConfig, env)) if env else None

    @property
    def expert(self) -> ExpertConfig:
        """The expert that made the run's data (its gains; the default where none is recorded)."""
        return ExpertConfig(**_known(ExpertConfig, self.info["data"].get("expert") or {}))


def check_run_path(run: Path) -> None:
    """Refuse, before any lock is taken in it, a RUN that is a file (a dataset given for a run
    folder, most often).

    Args:
        run: the path given as RUN.

    Raises:
        InputError: naming what it is and what is needed.
    """
    if not run.exists() or run.is_dir():
        return  # a missing or foreign folder: read_run_info names what it lacks
    if zipfile.is_zipfile(run):
        raise InputError(f"RUN {run}: is a dataset file, not a run folder; train a run on it first "
                         f"(`lga train --method lga --data {run} --out RUN`) and give RUN")
    raise InputError(f"RUN {run}: is a file, not a run folder; give the folder `lga train --out` wrote")


def read_run_info(run_dir: str | Path) -> dict[str, Any]:
    """RUN/config.json, checked field by field to hold a valid training configuration.

    Args:
        run_dir: the run folder.

    Returns:
        The parsed config.json.

    Raises:
        InputError: no config.json, too large, invalid JSON or types, fields of another lga
            version, an invalid configuration or environment, or N, K that do not fit.
    """
    run = Path(run_dir)
    path = run / CONFIG
    if run.exists() and not run.is_dir():
        raise InputError(f"RUN {run}: is a file; give the run's folder")
    if not path.is_file():
        raise InputError(f"RUN {run}: no config.json; train it first with `lga train --out {run}`")
    fix = RETRAIN
    where = f"RUN {run}: config.json"
    with open(path, "rb") as f:
        text = f.read(MAX_CONFIG_BYTES + 1)
    if len(text) > MAX_CONFIG_BYTES:
        raise InputError(f"{where}: larger than {gib(MAX_CONFIG_BYTES)}; {fix}")
    info = parse_json(text, where, fix)
    validate(info, CONFIG_SCHEMA, where, fix)
    require(info, ("train", "data"), where, fix)
    require(info["data"], ("n_agents", "n_goals", "sha256"), f"{where}: data", fix)
    train = info["train"]
    missing = [f.name for f in fields(TrainConfig) if f.name not in train] + \
        [f"model.{f.name}" for f in fields(ModelConfig) if f.name not in train.get("model", {})]
    unknown = sorted(set(train) - {f.name for f in fields(TrainConfig)}) + \
        [f"model.{k}" for k in sorted(set(train.get("model", {})) - {f.name for f in fields(ModelConfig)})]
    if missing or unknown:
        raise InputError(f"{where}: written by another lga version ("
                         + "; ".join(x for x in (f"missing {', '.join(missing)}" if missing else "",
                                                 f"unknown {', '.join(unknown)}" if unknown else "") if x)
                         + "); retrain the run with this version")
    try:
        TrainConfig.from_dict(train)
    except (TypeError, ValueError) as e:
        raise InputError(f"{where}: invalid training configuration ({e}); {fix}") from None
    n, k = info["data"]["n_agents"], info["data"]["n_goals"]
    if n < 2 or k < 1:
        raise InputError(f"{where}: data.n_agents={n}, data.n_goals={k}: need N >= 2 and K >= 1; {fix}")
    env = info["data"].get("env") or {}
    try:
        EnvConfig(**_known(EnvConfig, env))
    except (TypeError, ValueError) as e:
        raise InputError(f"{where}: data.env is not a valid environment ({e}); {fix}") from None
    if env and (env.get("n_agents", n), env.get("n_goals", k)) != (n, k):
        raise InputError(f"{where}: data.env has N={env.get('n_agents')}, K={env.get('n_goals')} but "
                         f"data says N={n}, K={k}; {fix}")
    return info


def is_finished(run_dir: str | Path) -> bool:
    """Whether the run has its model.pt (it may still be locked by a trainer).

    Args:
        run_dir: the run folder.

    Returns:
        True when RUN/model.pt is a file.
    """
    return (Path(run_dir) / MODEL).is_file()


def load_run(run_dir: str | Path) -> Run:
    """Load RUN/config.json and RUN/model.pt of a finished run, holding the run's lock shared so
    no trainer replaces them meanwhile; a missing, running or damaged run is an InputError.

    Args:
        run_dir: the run folder.

    Returns:
        The run: its decoder (in eval mode, on the CPU), config, config.json and method state.

    Raises:
        InUse: a trainer holds the folder.
        InputError: not finished, damaged, or a model that does not fit config.json.
    """
    run = Path(run_dir)
    check_run_path(run)
    with hold(run, "reading", shared=True):
        info = read_run_info(run)
        cfg = TrainConfig.from_dict(info["train"])
        if not is_finished(run):
            if (run / CHECKPOINT).is_file():
                raise InputError(f"RUN {run}: training has not finished (no model.pt); continue it "
                                 f"with `lga train --out {run} --resume`")
            raise InputError(f"RUN {run}: no model.pt; the run was stopped before its first "
                             f"iteration, start it again with `lga train --out {run}`")
        state = load_model_state(run / MODEL)
    n = info["data"]["n_agents"]
    want = 4 + 2 * (n - 1) + 2  # older model.pt: lga's observation layout and a 2-D goal
    spec = DecoderSpec.lga_layout(state["in_dim"])
    if isinstance(state.get("decoder"), dict):
        try:
            spec = DecoderSpec.from_dict(state["decoder"])
        except (TypeError, ValueError, KeyError):
            raise InputError(f"RUN {run}: model.pt's decoder description is damaged; {RETRAIN}") from None
        want = state["in_dim"]
    if state["in_dim"] != want:
        raise InputError(f"RUN {run}: model.pt takes inputs of width {state['in_dim']} but config.json "
                         f"says N={n} agents (width {want}); {RETRAIN}")
    decoders = {}  # the acting policy, and EM's last decoder where the final fit kept it
    for key in [k for k in ("model", "em_decoder") if k in state]:
        try:
            decoders[key] = GaussianPolicy(spec, cfg.model)
            decoders[key].load_state_dict(state[key])
        except (RuntimeError, KeyError, TypeError, ValueError) as e:
            raise InputError(f"RUN {run}: model.pt does not fit config.json ({type(e).__name__}); "
                             f"{RETRAIN}") from None
    model = decoders["model"]
    if model.in_dim != state["in_dim"]:
        raise InputError(f"RUN {run}: model.pt takes inputs of width {state['in_dim']} but its decoder "
                         f"reads {model.in_dim}; {RETRAIN}")
    for decoder in decoders.values():
        check_finite(decoder, f"RUN {run}: model.pt")
    method_state = state.get("method", {})
    if not isinstance(method_state, dict):
        raise InputError(f"RUN {run}: model.pt holds no valid method state; {RETRAIN}")
    return Run(path=run, model=model.eval(), config=cfg, info=info, method_state=method_state,
               em_decoder=decoders["em_decoder"].eval() if "em_decoder" in decoders else None)


def check_data_fits(info: dict[str, Any], demos: Demonstrations, field: str = "--data") -> None:
    """Refuse a dataset whose agents or goals differ from the data the run (config.json) saw.

    Args:
        info: the run's config.json (read_run_info).
        demos: the dataset to use with the run.
        field: the option named in the message.

    Raises:
        InputError: N or K differs.
    """
    seen = info["data"]
    for key, actual in (("n_agents", demos.n_agents), ("n_goals", demos.n_goals)):
        if seen[key] != actual:
            raise InputError(f"{field}: the dataset has {key}={actual} but the run was trained with "
                             f"{seen[key]}; use data of the same shape or train a new run")


def _kind(spec: DecoderSpec) -> str:
    obs = f"{'images' if spec.image else 'vectors'} {tuple(spec.obs_shape)}"
    act = f"discrete actions ({spec.n_actions})" if spec.discrete else \
        f"continuous actions of {spec.action_dim}"
    feats = f", features of {spec.feature_dim}" if spec.feature_dim else ""
    goals = f"goals of {spec.goal_dim} {'relative to the agent' if spec.relative_goal else 'as given'}"
    return f"{obs}{feats}, {goals}, {act}"


def check_decoder_fits(spec: DecoderSpec, demos: Demonstrations, field: str = "--data") -> None:
    """Refuse a dataset of another kind than the decoder reads: observations of another shape
    (images for a vector decoder, or the reverse), other goal or feature widths, no positions for
    a decoder of relative goals (or the reverse), discrete actions for a continuous decoder (or
    the reverse, or another number of them).

    Args:
        spec: the trained decoder's DecoderSpec.
        demos: the dataset to use with it.
        field: the option named in the message.

    Raises:
        InputError: naming what the data holds and what the decoder reads.
    """
    seen = DecoderSpec.from_demonstrations(demos)
    same = (seen.obs_shape, seen.goal_dim, seen.feature_dim, seen.discrete, seen.n_actions, seen.action_dim,
            seen.relative_goal) == (spec.obs_shape, spec.goal_dim, spec.feature_dim, spec.discrete,
                                    spec.n_actions, spec.action_dim, spec.relative_goal)
    if not same:
        raise InputError(f"{field}: the dataset holds {_kind(seen)}, but the run's decoder reads "
                         f"{_kind(spec)}; use data of the kind the run was trained on, or train a run on it")


def _known(cls: type, values: dict[str, Any]) -> dict[str, Any]:
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in values.items() if k in names}


def run_env(run: Run, builtin: bool = False, what: str = "evaluate") -> tuple[EnvConfig, ExpertConfig]:
    """The environment (and expert) a run's data came from, rebuilt from its config.json.

    A run trained on data from elsewhere (e.g. `Demonstrations.from_arrays`) has no built-in
    environment to be scored in; with `builtin` the built-in one is used with the run's N and K.

    Args:
        run: the loaded run.
        builtin: use lga's environment (with the run's N and K) where the data names none.
        what: the verb named in the message ("evaluate", "render").

    Returns:
        (EnvConfig, ExpertConfig) rebuilt from config.json (fields they do not know dropped).

    Raises:
        InputError: no environment and not `builtin`, or invalid recorded values.
    """
    env = run.env
    if env is None:
        if not builtin:
            raise InputError(f"{what} {run.path}: the run's data did not come from lga's environment "
                             "(no env in its metadata); pass --builtin-env to use the built-in "
                             "navigation env with the run's N and K")
        data = run.info["data"]
        env = EnvConfig(n_agents=data["n_agents"], n_goals=data["n_goals"])
    return env, run.expert
