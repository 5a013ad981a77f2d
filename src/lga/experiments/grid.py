"""The paper's grid (Section 4, Appendix C) and the suites beyond it: cells, their settings, and
the datasets and folders each cell reads and writes.

A cell is one (method, preset, number of demonstrations, seed, scenario). Each (scenario, seed)
has one dataset, RESULTS/data/<name>.npz, shared by every method and count: a count takes its
first episodes, and generation is prefix-stable, so any two grids of the same seed train on the
same data for the same count.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from lga.config import (
    LGA_ONLY_PRESETS,
    METHODS,
    PRESETS,
    SEED_MAX,
    EnvConfig,
    MethodName,
    PresetName,
    Range,
    Scenario,
    TrainConfig,
    check_ranges,
    opt,
    preset_config,
    scenario_config,
)
from lga.data.dataset import Demonstrations
from lga.data.format import checksum
from lga.errors import InputError

PAPER_DEMOS = (500, 1500, 2500, 3500)


DATA_SEED_OFFSET = 1000  # dataset of seed s is generated with seed 1000 + s


EVAL_SEED = 2024  # every cell is evaluated on the same 100 episodes


@dataclass(frozen=True)
class Cell:
    """One cell of the grid: a method trained on one dataset size and seed."""

    method: MethodName
    preset: PresetName
    n_demos: int
    seed: int
    variant: str = ""  # a hash of every grid setting that is not the default (GridConfig.variant)
    scenario: Scenario = "static"

    @property
    def id(self) -> str:
        """The cell's name, its run folder's and record's: [scenario-]method-preset-n<count>-s<seed>
        [-variant], the scenario only where not static.
        """
        base = f"{self.method}-{self.preset}-n{self.n_demos}-s{self.seed}"
        if self.scenario != "static":
            base = f"{self.scenario}-{base}"
        return f"{base}-{self.variant}" if self.variant else base


@dataclass(frozen=True)
class GridConfig:
    """The grid; defaults are the paper's: four counts, five seeds, 100 evaluation episodes."""

    methods: tuple[MethodName, ...] = opt(("oracle", "bc", "hard-em", "lga"), "methods of the grid")
    demos: tuple[int, ...] = opt(PAPER_DEMOS, "numbers of demonstrations", bounds=Range(1, 1_000_000))
    seeds: tuple[int, ...] = opt((0, 1, 2, 3, 4), "seeds (each has its own dataset and training seed)",
                                 bounds=Range(0, SEED_MAX))
    presets: tuple[PresetName, ...] = opt(("default",), "training presets (paper applies to lga only)")
    eval_episodes: int = opt(100, "evaluation episodes per cell, the same for every cell",
                             bounds=Range(1, 100_000))
    threads: int = opt(1, "torch threads per cell, fixed so records do not depend on the backend",
                       bounds=Range(1, 256))
    scenarios: tuple[Scenario, ...] = opt(("static",), "goal dynamics of the data (each its own datasets)")
    overrides: dict[str, Any] = field(default_factory=dict)  # TrainConfig fields for every cell
    env: dict[str, Any] = field(default_factory=dict)  # EnvConfig fields for every dataset

    def __post_init__(self) -> None:
        for name, values, allowed in (("methods", self.methods, METHODS), ("presets", self.presets, PRESETS)):
            bad = [v for v in values if v not in allowed]
            if bad:
                raise InputError(f"--{name}: unknown {', '.join(map(str, bad))}; choose from "
                                 f"{', '.join(allowed)}")
        try:
            check_ranges(self)
        except ValueError as e:
            raise InputError(str(e)) from None
        for scenario in self.scenarios:
            try:
                self.env_config(scenario)
            except (TypeError, ValueError) as e:
                raise InputError(f"--scenarios {scenario}: {e}") from None

    @property
    def variant(self) -> str:
        """'' for the paper's settings; otherwise a short hash of the settings that differ, so a
        cell id names every override and two grids never share a cell by accident.
        """
        changed: dict[str, Any] = {}
        if self.overrides:
            changed["overrides"] = self.overrides
        if self.eval_episodes != 100:
            changed["eval_episodes"] = self.eval_episodes
        if self.threads != 1:
            changed["threads"] = self.threads
        if self.env:
            changed["env"] = self.env
        if not changed:
            return ""
        text = json.dumps(changed, sort_keys=True, default=_jsonable)
        return hashlib.sha256(text.encode()).hexdigest()[:8]

    def cells(self) -> list[Cell]:
        """Every cell of the grid, scenario-major, then seed, count, preset and method (the paper
        preset only with lga).

        Returns:
            The cells in that order.
        """
        return [Cell(m, p, n, s, self.variant, sc) for sc in self.scenarios for s in self.seeds
                for n in self.demos for p in self.presets for m in self.methods
                if not (p in LGA_ONLY_PRESETS and m != "lga")]

    def env_config(self, scenario: Scenario) -> EnvConfig:
        """The environment of a scenario's datasets: its recommended defaults, then `env`.

        Args:
            scenario: the goal dynamics.

        Returns:
            scenario_config(scenario, **env); an invalid field is a ValueError or TypeError.
        """
        return scenario_config(scenario, **self.env)

    def dataset_name(self, scenario: Scenario, seed: int) -> str:
        """data/<name>.npz: seed<s> for the paper's task, else prefixed by scenario and env hash.

        Args:
            scenario: the goal dynamics.
            seed: the grid seed.

        Returns:
            "seed<s>", "<scenario>-seed<s>", or "<scenario>-<8 hex of env>-seed<s>" with env fields.
        """
        if scenario == "static" and not self.env:
            return f"seed{seed}"
        if not self.env:
            return f"{scenario}-seed{seed}"
        env = hashlib.sha256(json.dumps(self.env, sort_keys=True).encode()).hexdigest()[:8]
        return f"{scenario}-{env}-seed{seed}"

    def train_config(self, cell: Cell) -> TrainConfig:
        """The training configuration of a cell: its method's preset with the cell's seed, the
        grid's threads and overrides.

        Args:
            cell: a cell of this grid.

        Returns:
            The TrainConfig.
        """
        return preset_config(cell.method, cell.preset, seed=cell.seed, threads=self.threads,
                             **self.overrides)


def _jsonable(value: Any) -> Any:
    return asdict(value) if hasattr(value, "__dataclass_fields__") else str(value)


QUICK = GridConfig(demos=(100, 500), seeds=(0, 1, 2), eval_episodes=100)


# Beyond the paper: every scenario at 500 demonstrations, and little data on the
# paper's static task; the baselines with hard-em's Viterbi variant, lga with each posterior.
_DYNAMIC = GridConfig(methods=("oracle", "bc", "hard-em", "hard-em-viterbi", "lga"),
                      presets=("default", "episode", "step"), demos=(500,),
                      scenarios=("static", "swap", "moving", "relay"))


# Goals that agents share and agents that commit late (docs/environment.md), at 500 demonstrations;
# with the oracle fitted by lga's own loss too, which tells what the labels cost from what the loss does.
_SHARING = GridConfig(methods=("oracle", "oracle-nll", "bc", "lga"), demos=(500,),
                      scenarios=("gather", "handoff", "late"))


SUITES: dict[str, tuple[GridConfig, ...]] = {
    "dynamic": (_DYNAMIC, replace(_DYNAMIC, demos=(20, 50), scenarios=("static",))),
    "sharing": (_SHARING,),
}


def dataset_path(results: Path, seed: int, grid: GridConfig | None = None,
                 scenario: Scenario = "static") -> Path:
    """Where the dataset of a (scenario, seed) lives in a results folder.

    Args:
        results: the results folder.
        seed: the grid seed.
        grid: the grid (its env settings name the file); None: the default grid.
        scenario: the goal dynamics.

    Returns:
        RESULTS/data/<GridConfig.dataset_name>.npz.
    """
    return results / "data" / f"{(grid or GridConfig()).dataset_name(scenario, seed)}.npz"


def run_path(results: Path, cell: Cell) -> Path:
    """A cell's run folder.

    Args:
        results: the results folder.
        cell: the cell.

    Returns:
        RESULTS/runs/<cell id>.
    """
    return results / "runs" / cell.id


def record_path(results: Path, cell: Cell) -> Path:
    """A cell's record.

    Args:
        results: the results folder.
        cell: the cell.

    Returns:
        RESULTS/cells/<cell id>.json.
    """
    return results / "cells" / f"{cell.id}.json"


def seed_dataset(results: Path, grid: GridConfig, scenario: Scenario, seed: int,
                 episodes: int) -> Demonstrations:
    """The first `episodes` episodes of the (scenario, seed) dataset, generating or extending it.

    Generation is prefix-stable, so extending the file keeps every episode a finished cell
    trained on; a file that is not the prefix of what this lga generates (or a format-1 file of an
    older lga) is refused.

    Args:
        results: the results folder.
        grid: the grid (its env settings).
        scenario: the goal dynamics.
        seed: the grid seed (generated with DATA_SEED_OFFSET + seed).
        episodes: how many episodes are needed.

    Returns:
        The first `episodes` episodes, hidden labels included (for the monitor and oracle);
        the file on disk holds at least that many afterwards.

    Raises:
        InputError: the file on disk is damaged, or not a prefix of what this lga generates.
    """
    path = dataset_path(results, seed, grid, scenario)
    if path.is_file():
        have = Demonstrations.load(path, field=f"dataset of seed {seed}")
        if have.n_episodes >= episodes:
            return have.subset(episodes)
    else:
        have = None
    from lga.data.generate import generate_demonstrations  # torch: not when a parser is built

    demos = generate_demonstrations(episodes, seed=DATA_SEED_OFFSET + seed,
                                    env_config=grid.env_config(scenario))
    if have is not None and have.version == 1:
        raise InputError(f"{path}: a format-1 dataset, made by an older lga; use a new --out folder")
    if have is not None and checksum(demos.subset(have.n_episodes).arrays()) != checksum(have.arrays()):
        raise InputError(f"{path}: not the data this lga version generates for seed {seed} (made by "
                         "another version?); use a new --out folder")
    demos.save(path)
    return demos


def prepare_datasets(results: Path, grid: GridConfig) -> None:
    """Generate each (scenario, seed) dataset once, with as many episodes as the largest count.

    Args:
        results: the results folder.
        grid: the grid.
    """
    for scenario in grid.scenarios:
        for seed in grid.seeds:
            seed_dataset(results, grid, scenario, seed, max(grid.demos))


def cell_data(results: Path, grid: GridConfig, cell: Cell) -> Demonstrations:
    """A cell's training data: the first n_demos episodes of its (scenario, seed) dataset.

    Args:
        results: the results folder (its datasets prepared).
        grid: the grid.
        cell: the cell.

    Returns:
        The demonstrations, labels included (the trainer hands learners the unlabelled view).
    """
    return Demonstrations.load(dataset_path(results, cell.seed, grid, cell.scenario)).subset(cell.n_demos)
