"""What the figures read from a results folder and compute from its runs: the records, the
finished run of a cell, one scene rolled out, posteriors over an episode, accuracy around
switches. Nothing here draws.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lga.config import EnvConfig
from lga.data.dataset import Demonstrations
from lga.env.navenv import NavEnv
from lga.env.rollout import Policy, Trajectories, rollout
from lga.errors import InputError
from lga.experiments.records import check_record
from lga.methods.base import TrainingData, log_likelihood, uniform_log_prior
from lga.methods.lga import assignment_posterior, e_step
from lga.models import GaussianPolicy
from lga.runs import Run, is_finished, load_run
from lga.schema import parse_json


def cell_runs(results_dir: str | Path, method: str, seed: int, preset: str = "default",
              scenario: str = "static") -> dict[int, Path]:
    """The finished run folders (RESULTS_DIR/runs/<cell>) of (method, preset, seed) on
    `scenario`'s data by number of demonstrations, found through the records of results.json.

    Args:
        results_dir: a `lga reproduce` results folder.
        method: the method name.
        seed: the grid seed.
        preset: the preset name.
        scenario: the data's scenario.

    Returns:
        {n_demos: run folder} of the finished ones; where grids of other settings share the
        folder, the default grid's record of a count wins, else the later one.

    Raises:
        InputError: results.json is missing or damaged.
    """
    results = Path(results_dir)
    found: dict[int, Path] = {}
    for r in sorted(read_results(results), key=lambda r: not r.get("variant")):  # default grid last
        if (r.get("method") == method and r.get("preset") == preset and r.get("seed") == seed
                and r.get("scenario", "static") == scenario):
            run = results / "runs" / str(r["cell"])
            if is_finished(run):
                found[int(r["n_demos"])] = run
    return found


def load_cell_run(results_dir: str | Path, method: str, n_demos: int, seed: int,
                  preset: str = "default", what: str = "plot") -> Run:
    """The trained run of one cell; a missing or damaged one is an InputError naming it.

    Args:
        results_dir: a `lga reproduce` results folder.
        method: the method name.
        n_demos: the cell's number of demonstrations.
        seed: the grid seed.
        preset: the preset name.
        what: the figure named in the message.

    Returns:
        The loaded run (static data).
    """
    runs = cell_runs(results_dir, method, seed, preset)
    if n_demos not in runs:
        raise InputError(f"{what}: no finished {method} run ({preset} preset, {n_demos} demos, seed "
                         f"{seed}) in {Path(results_dir) / 'runs'}; run `lga reproduce --out "
                         f"{results_dir}` to train it")
    return load_run(runs[n_demos])


def _largest_count(results_dir: str | Path, methods: Sequence[str], seed: int, what: str) -> int:
    counts = {m: set(cell_runs(results_dir, m, seed)) for m in methods}
    common = set.intersection(*counts.values())
    if not common:
        folder = Path(results_dir) / "runs"
        if len(methods) == 1:
            raise InputError(f"{what}: no {methods[0]} run (default preset, seed {seed}) in {folder}; "
                             f"run `lga reproduce --out {results_dir}` first")
        have = "; ".join(f"{m}: {sorted(c) or 'none'}" for m, c in counts.items())
        raise InputError(f"{what}: no demonstration count has a run of each of {', '.join(methods)} "
                         f"(default preset, seed {seed}) in {folder} (counts found: {have}); "
                         f"run `lga reproduce --out {results_dir}` first")
    return max(common)


def scene_rollout(policy: Policy, scene: dict[str, Any] | None = None,
                  env_config: EnvConfig | None = None) -> Trajectories:
    """One deterministic episode: `scene` (reset options) with the rest drawn from seed 0.

    Args:
        policy: (obs [1, N, D], goal [1, N, 2]) -> action [1, N, 2].
        scene: reset options (agent_pos, landmark_pos, assignment, ...); None: all drawn.
        env_config: the environment (default: the paper's task).

    Returns:
        The episode (B = 1), without action noise.
    """
    env = NavEnv(env_config or EnvConfig(), batch_size=1)
    return rollout(env, policy, seed=0, options=scene)


def assignment_over_time(model: GaussianPolicy, episode: Demonstrations,
                         one_goal_per_agent: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-step and cumulative posteriors over goals for a one-episode dataset  ([H, N, K] each).

    Per step: eq. (7) at step t alone with a uniform prior. Cumulative: the evidence of steps
    1..t summed (goals do not move within an episode), plus the uniform prior, normalised per
    agent or, with `one_goal_per_agent`, over injective agent -> goal maps.

    Args:
        model: the trained decoder.
        episode: a one-episode dataset (its labels are not read).
        one_goal_per_agent: normalise the cumulative posterior over injective maps.

    Returns:
        (per-step lambda [H, N, K], cumulative lambda [H, N, K]), float64.
    """
    data = TrainingData.from_demonstrations(episode.unlabeled())
    _, _, k = data.shape
    log_lik = log_likelihood(model, data).double()  # [H, N, K]
    log_theta = uniform_log_prior(k).double()
    step, _ = e_step(log_lik, log_theta, data.horizon, posterior="step", one_goal_per_agent=False)
    cumulative = log_lik.cumsum(0) + log_theta
    if one_goal_per_agent:
        cum, _ = assignment_posterior(cumulative)
    else:
        cum = torch.softmax(cumulative, dim=-1)
    return step.numpy(), cum.numpy()


SWITCH_METHODS = (("lga", "default"), ("lga", "episode"), ("lga", "step"), ("hard-em-viterbi", "default"),
                  ("hard-em", "default"))


SWITCH_WINDOW = (-5, 10)  # steps before / after a switch shown


def steps_from_switch(assignments: np.ndarray) -> np.ndarray:
    """Each (episode, step, agent)'s signed distance in steps to its nearest change of goal
    [M, H, N]: 0 is the first step with the new goal, -1 the last with the old; a large
    sentinel (H) where the agent's goal never changes in the episode.

    Args:
        assignments: [M, H, N] hidden goals z^t.

    Returns:
        [M, H, N] int64 offsets (the earlier switch wins a tie).
    """
    m, h, n = assignments.shape
    t = np.arange(h)[None, :, None]
    change = np.zeros(assignments.shape, dtype=bool)
    change[:, 1:] = assignments[:, 1:] != assignments[:, :-1]  # step t starts a new goal
    best = np.full(assignments.shape, h, dtype=np.int64)
    for s in range(1, h):  # each possible switch step s
        here = change[:, s:s + 1]  # [M, 1, N]
        offset = np.broadcast_to(t - s, assignments.shape)
        closer = here & (np.abs(offset) < np.abs(best))
        best = np.where(closer, offset, best)
    return best


def switch_accuracy(results_dir: str | Path, scenario: str) -> dict[tuple[str, str], np.ndarray]:
    """Per-step accuracy of each method's own assignment against the signed steps from a switch,
    on each cell's training data, averaged over the seeds' runs: (method, preset) -> accuracy for
    offsets SWITCH_WINDOW[0] .. SWITCH_WINDOW[1].

    Args:
        results_dir: a `lga reproduce` results folder.
        scenario: the scenario whose cells are read (swap, relay).

    Returns:
        {(method, preset): [SWITCH_WINDOW[1] - SWITCH_WINDOW[0] + 1] accuracies} for the
        SWITCH_METHODS with a finished run; 0 at an offset no step has; {} when there are none.
    """
    from lga.methods import inferred_assignment

    results = Path(results_dir)
    lo, hi = SWITCH_WINDOW
    hits: dict[tuple[str, str], np.ndarray] = {}
    counts: dict[tuple[str, str], np.ndarray] = {}
    for r in read_results(results):
        key = (str(r["method"]), str(r["preset"]))
        run_dir = results / "runs" / str(r["cell"])
        if r.get("scenario") != scenario or key not in SWITCH_METHODS or not is_finished(run_dir):
            continue
        run = load_run(run_dir)
        demos = Demonstrations.load(results / str(r["dataset"]), field="dataset").subset(int(r["n_demos"]))
        assert demos.hidden_assignments is not None  # generated data: the labels, for measurement
        lam = inferred_assignment(run.scorer, run.config, demos, run.method_state)
        correct = lam.argmax(-1) == demos.hidden_assignments  # [M, H, N]
        offset = steps_from_switch(demos.hidden_assignments)
        h = hits.setdefault(key, np.zeros(hi - lo + 1))
        c = counts.setdefault(key, np.zeros(hi - lo + 1))
        for j, d in enumerate(range(lo, hi + 1)):
            at = offset == d
            h[j] += correct[at].sum()
            c[j] += at.sum()
    return {k: hits[k] / np.maximum(counts[k], 1) for k in hits}


def read_results(results_dir: str | Path) -> list[dict[str, Any]]:
    """The cell records of RESULTS_DIR/results.json, each checked; a missing or damaged table is
    an InputError naming it.

    Args:
        results_dir: a `lga reproduce` results folder.

    Returns:
        The records, at least one.
    """
    table = Path(results_dir) / "results.json"
    if not table.is_file():
        raise InputError(f"{table}: not found; run `lga reproduce --out {results_dir}` first")
    fix = f"re-run `lga reproduce --out {results_dir}` to rebuild it from the cell records"
    records = parse_json(table.read_bytes(), str(table), fix, nan_ok=True)
    if not isinstance(records, list) or not records:
        raise InputError(f"{table}: holds no cell records; run `lga reproduce --out {results_dir}`")
    return [check_record(r, f"{table}: record {i}", fix) for i, r in enumerate(records)]
