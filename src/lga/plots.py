"""The paper's figures from a reproduce results folder (lga.experiments), drawn headless.

- Fig. 2 (`fig2`): normalised episodic reward and per-step assignment accuracy against the
  number of expert demonstrations, mean and 95 % confidence band over seeds.
- Fig. 3 (`fig3`): one fixed scene with crossing paths rolled out by the expert, lga and bc.
- `fig_assignment`: lga's inferred assignment over the steps of one demonstration.

Every figure is drawn on a bare `Figure` with the Agg canvas (no pyplot, no display, no global
figure state) and saved atomically as PNG and PDF. The `build_*` functions return the Figure
itself so that tests and notebooks can inspect or restyle it; the others write the files.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import torch
from matplotlib import patheffects
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Rectangle

from lga.config import EnvConfig
from lga.data.dataset import Demonstrations
from lga.env.expert import PDExpert
from lga.env.navenv import NavEnv
from lga.env.pettingzoo import landmark_color
from lga.env.rollout import Policy, Trajectories, rollout
from lga.errors import InputError
from lga.evaluate import episode_scores
from lga.experiments.grid import dataset_path
from lga.experiments.records import check_record
from lga.experiments.tables import summarise
from lga.io import atomic_write
from lga.methods.base import TrainingData, log_likelihood, uniform_log_prior
from lga.methods.lga import assignment_posterior, e_step
from lga.models import GaussianPolicy
from lga.runs import Run, is_finished, load_run, run_env
from lga.schema import parse_json

FORMATS = ("png", "pdf")
DPI = 150
# Font sizes chosen so that the figures stay legible when scaled to one column of a paper.
STYLE: dict[Any, Any] = {"font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 9,
         "xtick.labelsize": 9, "ytick.labelsize": 9, "figure.titlesize": 12,
         "axes.spines.top": False, "axes.spines.right": False}
METHOD_COLORS = {"lga": "tab:blue", "bc": "tab:orange", "hard-em": "tab:green", "oracle": "black"}
PRESET_COLORS = {("lga", "paper"): "tab:purple"}
# Reference-line notes: a light box over the CI bands (zorder 1), under the data lines (zorder 2).
NOTE_BOX = {"facecolor": "white", "edgecolor": "none", "alpha": 0.75, "pad": 1.0}
# A white outline keeps the red contact crosses apart from a red (landmark 0) path under them.
CONTACT_HALO = [patheffects.Stroke(linewidth=4, foreground="white"), patheffects.Normal()]

# Fig. 3's scene: agents 0 and 1 start on the left and cross diagonally to the right, while
# agent 2 crosses both of their paths from the bottom to the top left; no agent's nearest
# landmark is its own (agent 1's is its farthest). A policy that ignores its goal input drifts
# toward the wrong landmarks or the middle, and the crossing puts the agents in each other's way.
FIG3_SCENE: dict[str, list] = {
    "agent_pos": [[-0.8, 0.6], [-0.8, -0.6], [0.2, -0.9]],
    "landmark_pos": [[0.7, 0.6], [0.7, -0.6], [-0.6, 0.7]],
    "assignment": [1, 0, 2],
}


# --------------------------------------------------------------------------------------- common


def _new_figure(width: float, height: float) -> Figure:
    """A bare Figure on the Agg canvas: no pyplot state, no display needed."""
    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, out_dir: str | Path, name: str) -> list[Path]:
    """Write `fig` as out_dir/name.png and out_dir/name.pdf, each atomically; returns the paths.

    The PDF's creation date is left out so that the same figure gives the same bytes.

    Args:
        fig: the figure.
        out_dir: the folder (created).
        name: the file stem.

    Returns:
        [out_dir/name.png, out_dir/name.pdf].
    """
    out = Path(out_dir)
    paths = []
    for ext in FORMATS:
        path = out / f"{name}.{ext}"
        metadata = {"CreationDate": None} if ext == "pdf" else None
        with atomic_write(path) as f:
            fig.savefig(f, format=ext, dpi=DPI, metadata=metadata)
        paths.append(path)
    return paths


def _rgb(index: int) -> tuple[float, float, float]:
    """The landmark colour of the PettingZoo renderer (and the GIFs) as matplotlib RGB."""
    r, g, b = landmark_color(index)
    return r / 255, g / 255, b / 255


def series_label(method: str, preset: str) -> str:
    """Legend label of one (method, preset): the method alone for the default preset.

    Args:
        method: the method name.
        preset: the preset name.

    Returns:
        "lga" or "lga (paper preset)".
    """
    return method if preset == "default" else f"{method} ({preset} preset)"


PRESET_MARKERS = {"default": "o", "episode": "s", "step": "^", "paper": "D"}


def _series_style(method: str, preset: str) -> dict[str, Any]:
    color = PRESET_COLORS.get((method, preset), METHOD_COLORS.get(method, "tab:gray"))
    dashed = method == "oracle"
    return {"color": color, "linestyle": "--" if dashed else "-",
            "marker": PRESET_MARKERS.get(preset, "s")}


# ---------------------------------------------------------------------------------------- Fig. 2


def build_fig2(records: Iterable[dict[str, Any]]) -> Figure:
    """Fig. 2 as a Figure: (a) normalised reward and (b) per-step assignment accuracy vs demos.

    One line per (method, preset), the mean over seeds with its 95 % Student-t band (no band
    where a point has a single seed); the oracle, which trains on the hidden labels, is dashed.

    Args:
        records: cell records (read_results), static ones for the paper's figure.

    Returns:
        The figure.

    Raises:
        InputError: no records.
    """
    records = list(records)  # read twice: the summary, then the goal counts
    rows = summarise(records)
    if not rows:
        raise InputError("fig2: no cell records; run `lga reproduce` first")
    series: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:  # grids of other settings in the same folder are lines of their own
        series.setdefault((r["method"], r["preset"], r.get("variant", "")), []).append(r)
    order = {m: i for i, m in enumerate(("lga", "hard-em", "bc", "oracle"))}
    keys = sorted(series, key=lambda mpv: (order.get(mpv[0], len(order)), mpv[0], mpv[1] != "default",
                                           mpv[1], mpv[2]))
    several = len({k[2] for k in keys}) > 1  # name the grid of each line only then
    counts = sorted({r["n_demos"] for r in rows})
    seeds = sorted({r["seeds"] for r in rows})
    seed_text = f"{seeds[0]} seeds" if len(seeds) == 1 else f"{seeds[0]}-{seeds[-1]} seeds"
    goal_counts = sorted({int(r.get("n_goals", 3)) for r in records})

    with matplotlib.rc_context(STYLE):
        fig = _new_figure(10.5, 4.4)
        ax_r, ax_a = fig.subplots(1, 2)
        for method, preset, variant in keys:
            pts = sorted(series[(method, preset, variant)], key=lambda r: r["n_demos"])
            x = np.array([p["n_demos"] for p in pts], dtype=float)
            style = _series_style(method, preset)
            label = series_label(method, preset) + (f" [{variant or 'default grid'}]" if several else "")
            for ax, key in ((ax_r, "normalised_reward"), (ax_a, "acc_step")):
                y = np.array([p[key] for p in pts])
                ci = np.array([p[key + "_ci"] for p in pts])
                ax.plot(x, y, label=label, linewidth=2, markersize=5, **style)
                ok = np.isfinite(ci)
                if ok.any():
                    lo, hi = y - ci, y + ci
                    if key == "acc_step":  # an accuracy lies in [0, 1], whatever t says
                        lo, hi = np.clip(lo, 0.0, 1.0), np.clip(hi, 0.0, 1.0)
                    ax.fill_between(x[ok], lo[ok], hi[ok], color=style["color"], alpha=0.18, linewidth=0)
        ax_r.axhline(1.0, color="0.55", linewidth=1, linestyle=":", label="_expert")
        ax_r.axhline(0.0, color="0.55", linewidth=1, linestyle=":", label="_random")
        ax_r.annotate("expert = 1", (1.0, 1.0), xycoords=("axes fraction", "data"), ha="right",
                      va="bottom", fontsize=8, color="0.4", bbox=NOTE_BOX, zorder=1.5)
        ax_r.annotate("random-init network = 0", (1.0, 0.0), xycoords=("axes fraction", "data"),
                      ha="right", va="bottom", fontsize=8, color="0.4", bbox=NOTE_BOX, zorder=1.5)
        for n_goals in goal_counts:
            ax_a.axhline(1.0 / n_goals, color="0.55", linewidth=1, linestyle=":", label="_chance")
            ax_a.annotate(f"chance = 1/{n_goals}", (1.0, 1.0 / n_goals), xycoords=("axes fraction", "data"),
                          ha="right", va="bottom", fontsize=8, color="0.4", bbox=NOTE_BOX, zorder=1.5)
        ax_r.set_title("(a) normalised episodic reward")
        ax_r.set_ylabel("normalised episodic reward\n(random-init network = 0, expert = 1)")
        ax_a.set_title("(b) assignment accuracy of the training posterior")
        ax_a.set_ylabel("assignment accuracy per step\n(share of (step, agent) pairs)")
        ax_a.set_ylim(-0.02, 1.05)
        for ax in (ax_r, ax_a):
            ax.set_xlabel("number of expert demonstrations (episodes)")
            if counts[-1] > 10 * counts[0]:  # e.g. 20 ... 3 500: a linear axis piles the small counts up
                ax.set_xscale("log")
                ax.minorticks_off()
                ax.tick_params(axis="x", labelrotation=45)
            ax.set_xticks(counts, [str(c) for c in counts])
            ax.grid(True, alpha=0.3)
        handles, labels = ax_r.get_legend_handles_labels()
        if ax_r.collections:  # no band where every point has a single seed
            handles.append(Patch(color="0.5", alpha=0.18))
            labels.append("95 % CI over seeds")
        fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 6), frameon=False)
        fig.suptitle(f"Fig. 2: imitation quality vs number of demonstrations (mean over {seed_text})")
    return fig


def fig2(records: Iterable[dict[str, Any]], out_dir: str | Path) -> list[Path]:
    """Write Fig. 2 (see `build_fig2`) as out_dir/fig2.png and fig2.pdf; returns the paths.

    Args:
        records: cell records, as a list.
        out_dir: the folder the PNG and PDF go to (created).

    Returns:
        The two paths written (PNG, PDF).
    """
    return save_figure(build_fig2(records), out_dir, "fig2")


# ---------------------------------------------------------------------------------------- models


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


# ---------------------------------------------------------------------------------------- Fig. 3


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


def _draw_scene(ax: Axes, tr: Trajectories, config: EnvConfig) -> dict[str, float]:
    """Paths, starts, end discs, landmarks and contacts of episode 0 of `tr`; returns its scores."""
    pos = tr.positions[0].double().numpy()  # [H + 1, N, 2]
    goals = tr.goals[0, 0].double().numpy()  # [K, 2]
    z = tr.assignments[0, 0].numpy()  # [N]
    hits = tr.collisions[0].numpy()  # [H, N]
    a = config.arena
    ax.add_patch(Rectangle((-a, -a), 2 * a, 2 * a, fill=False, edgecolor="0.8", linestyle="--",
                           linewidth=1))
    for i in range(pos.shape[1]):
        c = _rgb(int(z[i]))
        ax.plot(pos[:, i, 0], pos[:, i, 1], "-", color=c, linewidth=2, alpha=0.9, zorder=2)
        ax.plot(pos[:, i, 0], pos[:, i, 1], ".", color=c, markersize=3, zorder=2)
        ax.plot(*pos[0, i], "o", markersize=9, markerfacecolor="white", markeredgecolor=c,
                markeredgewidth=2, zorder=4)
        ax.annotate(f"A{i}", pos[0, i], xytext=(-8, 7), textcoords="offset points", ha="right",
                    fontsize=9, color=c, fontweight="bold")
        ax.add_patch(Circle(tuple(pos[-1, i]), config.agent_radius, facecolor=c, alpha=0.3,
                            edgecolor=c, zorder=3))
        t_hit = np.nonzero(hits[:, i] > 0)[0]
        if len(t_hit):
            p = pos[t_hit + 1, i]  # collisions[t] is measured on the positions after step t
            ax.plot(p[:, 0], p[:, 1], "x", color="red", markersize=7, markeredgewidth=2, zorder=5,
                    path_effects=CONTACT_HALO)
    for k, g in enumerate(goals):
        ax.plot(*g, "*", markersize=17, color=_rgb(k), markeredgecolor="black", markeredgewidth=0.8,
                zorder=6)
        ax.annotate(f"L{k}", g, xytext=(8, -12), textcoords="offset points", fontsize=9,
                    fontweight="bold", color=_rgb(k))
    scores = episode_scores(tr, config.success_radius)
    # contact_steps: (agent pair, step) contacts; each pair is counted once per step.
    return {"final_distance": float(scores["final_distance"][0]),
            "contact_steps": float(scores["collisions"][0]),
            "reached": float(scores["success"][0] * pos.shape[1])}


def build_fig3(results_dir: str | Path, n_demos: int | None = None, seed: int = 0,
               scene: dict[str, Any] | None = None) -> Figure:
    """Fig. 3 as a Figure: FIG3_SCENE rolled out by (a) the expert, (b) lga and (c) bc.

    The models are the runs of the lga and bc cells (default preset) of `seed`; `n_demos`
    defaults to the largest count that has both. Each agent's path takes the colour of its
    assigned landmark (the same colours as the GIFs of lga.render). The scene is FIG3_SCENE for
    the paper's N = K = 3, otherwise one drawn from seed 0 in the runs' environment.

    Args:
        results_dir: a `lga reproduce` results folder.
        n_demos: the cells' count; None: the largest with both an lga and a bc run.
        seed: the grid seed.
        scene: reset options of the scene; None: as above.

    Returns:
        The figure.

    Raises:
        InputError: the runs are missing or damaged.
    """
    what = "fig3"
    if n_demos is None:
        n_demos = _largest_count(results_dir, ("lga", "bc"), seed, what)
    runs = {m: load_cell_run(results_dir, m, n_demos, seed, what=what) for m in ("lga", "bc")}
    models = {m: r.model for m, r in runs.items()}
    config, expert_config = run_env(runs["lga"], what=what)
    if scene is None and (config.n_agents, config.n_goals) == (3, 3):
        scene = FIG3_SCENE
    policies: list[tuple[str, Policy]] = [
        ("(a) expert (PD controller)", PDExpert(expert_config)),
        ("(b) lga (latent goal allocation)", models["lga"].act),
        ("(c) bc (random goal labels)", models["bc"].act)]
    trajectories = [(title, scene_rollout(p, scene, config)) for title, p in policies]
    everything = np.concatenate([np.concatenate([tr.positions[0].reshape(-1, 2).numpy(),
                                                 tr.goals[0, 0].numpy()]) for _, tr in trajectories])
    lo = min(float(everything.min()) - 0.25, -config.arena - 0.1)
    hi = max(float(everything.max()) + 0.25, config.arena + 0.1)

    with matplotlib.rc_context(STYLE):
        fig = _new_figure(13.0, 6.1)
        axes = fig.subplots(1, 3, sharex=True, sharey=True)
        for ax, (title, tr) in zip(axes, trajectories, strict=True):
            s = _draw_scene(ax, tr, config)
            n = tr.positions.shape[2]
            ax.set_title(f"{title}\nmean final distance {s['final_distance']:.2f} world units,\n"
                         f"{s['reached']:.0f}/{n} within {config.success_radius:g} of their landmark, "
                         f"{s['contact_steps']:.0f} agent-pair contacts", fontsize=10)
            ax.set_xlim(lo, hi)
            ax.set_ylim(lo, hi)
            ax.set_aspect("equal")
            ax.set_xlabel("x (world units)")
            ax.grid(True, alpha=0.25)
        axes[0].set_ylabel("y (world units)")
        proxies = [
            Line2D([], [], color="0.3", linewidth=2, marker=".", label="path (colour of assigned landmark)"),
            Line2D([], [], linestyle="", marker="o", markerfacecolor="white", markeredgecolor="0.3",
                   markeredgewidth=2, markersize=9, label="start (A = agent)"),
            Patch(facecolor="0.3", alpha=0.3, edgecolor="0.3",
                  label=f"end (agent body, radius {config.agent_radius:g})"),
            Line2D([], [], linestyle="", marker="*", color="0.5", markeredgecolor="black", markersize=14,
                   label="landmark (L)"),
            Line2D([], [], linestyle="", marker="x", color="red", markeredgewidth=2, markersize=7,
                   label="in contact with another agent"),
            Line2D([], [], color="0.8", linestyle="--", label="start area"),
        ]
        fig.legend(handles=proxies, loc="outside lower center", ncol=3, frameon=False)
        fig.suptitle(f"Fig. 3: one scene with crossing paths, {config.horizon} steps; learners trained "
                     f"on {n_demos} demonstrations (seed {seed})")
    return fig


def fig3(results_dir: str | Path, out_dir: str | Path, n_demos: int | None = None,
         seed: int = 0) -> list[Path]:
    """Write Fig. 3 (see `build_fig3`) as out_dir/fig3.png and fig3.pdf; returns the paths.

    Args:
        results_dir: a `lga reproduce` results folder.
        out_dir: the folder the PNG and PDF go to (created).
        n_demos: the cells' count; None: the largest with both runs.
        seed: the grid seed.

    Returns:
        The two paths written (PNG, PDF).
    """
    return save_figure(build_fig3(results_dir, n_demos, seed), out_dir, "fig3")


# ------------------------------------------------------------------------------ assignment figure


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


def build_fig_assignment(results_dir: str | Path, seed: int = 0, episode: int = 0,
                         one_goal_per_agent: bool | None = None) -> Figure:
    """lga's posterior lambda_k over the steps of one demonstration, one subplot per agent.

    Uses RESULTS_DIR/data/seed<seed>.npz and the lga model of that seed trained on the most
    demonstrations. `one_goal_per_agent` constrains the cumulative posterior; by default it
    follows the model's training configuration. The true goal (the evaluation-only label of the
    dataset) is the shaded background.

    Args:
        results_dir: a `lga reproduce` results folder.
        seed: the grid seed.
        episode: the episode of the dataset to show.
        one_goal_per_agent: constrain the cumulative posterior; None: as the model was trained.

    Returns:
        The figure.

    Raises:
        InputError: no lga run, a missing dataset, an episode out of range, or no labels.
    """
    what = "fig_assignment"
    results = Path(results_dir)
    n_demos = _largest_count(results, ("lga",), seed, what)
    run = load_cell_run(results, "lga", n_demos, seed, what=what)
    model, cfg = run.model, run.config
    if one_goal_per_agent is None:
        one_goal_per_agent = cfg.one_goal_per_agent
    path = dataset_path(results, seed)
    demos = Demonstrations.load(path, field=f"{what}: dataset")
    if not 0 <= episode < demos.n_episodes:
        raise InputError(f"{what}: episode={episode}, but {path} has episodes 0..{demos.n_episodes - 1}")
    if demos.hidden_assignments is None:
        raise InputError(f"{what}: {path} has no assignments to compare with; use a generated dataset")
    one = demos.subset(1, start=episode)
    step, cum = assignment_over_time(model, one, one_goal_per_agent)
    cum_name = "cumulative, steps 1..t" + (" (one goal per agent)" if one_goal_per_agent else "")
    return _draw_assignment(step, cum, demos.hidden_assignments[episode], cum_name,
                            f"lga's inferred goal assignment over one demonstration\n(episode {episode} "
                            f"of data/seed{seed}.npz; model trained on {n_demos} demonstrations, "
                            f"seed {seed})")


def _draw_assignment(step: np.ndarray, solid: np.ndarray, truth: np.ndarray, solid_name: str,
                     title: str) -> Figure:
    """One subplot per agent: the per-step posterior (dotted) and another posterior (solid)
    over goals  [H, N, K] each, on the true goal [H, N] as shading."""
    h, n, k = step.shape
    t = np.arange(1, h + 1)
    with matplotlib.rc_context(STYLE):
        fig = _new_figure(9.0 if h <= 30 else 12.0, 2.3 * n + 1.4)
        axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
        for i, ax in enumerate(axes):
            start = 0
            for s in range(1, h + 1):  # shade each run of steps with the same true goal
                if s == h or truth[s, i] != truth[start, i]:
                    ax.axvspan(start + 0.5, s + 0.5, color=_rgb(int(truth[start, i])), alpha=0.13,
                               linewidth=0)
                    start = s
            for g in range(k):
                c = _rgb(g)
                ax.plot(t, step[:, i, g], ":", marker="o", markersize=3, linewidth=1.2, color=c)
                ax.plot(t, solid[:, i, g], "-", linewidth=2.4, color=c)
            ok_step = int((step[:, i].argmax(-1) == truth[:, i]).sum())
            ok_solid = int((solid[:, i].argmax(-1) == truth[:, i]).sum())
            goals_text = ", ".join(f"L{g}" for g in dict.fromkeys(truth[:, i].tolist()))
            ax.set_title(f"agent {i}: true goal {goals_text}; argmax correct at {ok_step}/{h} steps "
                         f"(per step), {ok_solid}/{h} (solid)", loc="left")
            ax.set_ylim(-0.04, 1.04)
            ax.set_xlim(0.5, h + 0.5)
            ax.set_ylabel(r"posterior $\lambda_k$")
            ax.grid(True, alpha=0.3)
        axes[-1].set_xlabel(f"time step t of the demonstration (1..{h})")
        handles: list[Artist] = [Line2D([], [], color="0.2", linestyle=":", marker="o", markersize=3,
                                        label="per step, eq. (7) at t alone"),
                                 Line2D([], [], color="0.2", linewidth=2.4, label=solid_name)]
        handles += [Line2D([], [], color=_rgb(g), linewidth=2.4, label=f"goal L{g}") for g in range(k)]
        handles.append(Patch(color="0.5", alpha=0.25, label="shading: true goal (evaluation label)"))
        fig.legend(handles=handles, loc="outside lower center", ncol=3, frameon=False)
        fig.suptitle(title)
    return fig


def fig_assignment(results_dir: str | Path, out_dir: str | Path, seed: int = 0,
                   episode: int = 0) -> list[Path]:
    """Write the assignment figure (see `build_fig_assignment`) as fig_assignment.png / .pdf.

    Args:
        results_dir: a `lga reproduce` results folder.
        out_dir: the folder the PNG and PDF go to (created).
        seed: the grid seed.
        episode: the episode shown.

    Returns:
        The two paths written (PNG, PDF).
    """
    return save_figure(build_fig_assignment(results_dir, seed, episode), out_dir, "fig_assignment")


# -------------------------------------------------------------------------- beyond the paper (dynamic)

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
        lam = inferred_assignment(run.model, run.config, demos, run.method_state)
        correct = lam.argmax(-1) == demos.hidden_assignments  # [M, H, N]
        offset = steps_from_switch(demos.hidden_assignments)
        h = hits.setdefault(key, np.zeros(hi - lo + 1))
        c = counts.setdefault(key, np.zeros(hi - lo + 1))
        for j, d in enumerate(range(lo, hi + 1)):
            at = offset == d
            h[j] += correct[at].sum()
            c[j] += at.sum()
    return {k: hits[k] / np.maximum(counts[k], 1) for k in hits}


def build_fig_switches(results_dir: str | Path, scenarios: Sequence[str] = ("swap", "relay")) -> Figure:
    """Accuracy of each method's assignment against the steps since (or before) a switch of goal,
    one panel per scenario with switches: where an episode-tied posterior must fail and a
    temporal one recovers.

    Args:
        results_dir: a `lga reproduce` results folder.
        scenarios: the scenarios to draw; those without runs are left out.

    Returns:
        The figure.

    Raises:
        InputError: none of the scenarios has a run.
    """
    curves = {sc: switch_accuracy(results_dir, sc) for sc in scenarios}
    curves = {sc: c for sc, c in curves.items() if c}
    if not curves:
        raise InputError("fig_switches: no runs on swap or relay data; run `lga reproduce --suite dynamic`")
    x = np.arange(SWITCH_WINDOW[0], SWITCH_WINDOW[1] + 1)
    with matplotlib.rc_context(STYLE):
        fig = _new_figure(5.2 * len(curves), 4.2)
        axes = fig.subplots(1, len(curves), squeeze=False)[0]
        for ax, (scenario, by_method) in zip(axes, curves.items(), strict=True):
            for (method, preset), acc in sorted(by_method.items()):
                style = _series_style(method, preset)
                style["linestyle"] = {"episode": "--", "step": ":"}.get(preset, "-")
                if method == "hard-em-viterbi":
                    style["color"] = "tab:olive"
                ax.plot(x, acc, label=series_label(method, preset), linewidth=2, markersize=4, **style)
            ax.axvline(-0.5, color="0.5", linewidth=1)
            ax.set_title(f"{scenario}: accuracy around a switch")
            ax.set_xlabel("steps from the switch (0 = first step with the new goal)")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(True, alpha=0.3)
        axes[0].set_ylabel("per-step assignment accuracy\n(each method's own assignment)")
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 5), frameon=False)
        fig.suptitle("Goals that switch: accuracy against time since a switch "
                     "(training data, mean over seeds)")
    return fig


def fig_switches(results_dir: str | Path, out_dir: str | Path) -> list[Path]:
    """Write the switch figure (see `build_fig_switches`, swap and relay) as fig_switches.png / .pdf.

    Args:
        results_dir: a `lga reproduce` results folder.
        out_dir: the folder the PNG and PDF go to (created).

    Returns:
        The two paths written (PNG, PDF).
    """
    return save_figure(build_fig_switches(results_dir), out_dir, "fig_switches")


def build_fig_dynamic_assignment(results_dir: str | Path, scenario: str, seed: int = 0,
                                 episode: int = 0) -> Figure:
    """lga's own posterior (its default preset's, e.g. the chain with its learned switch rate)
    and the per-step eq. (7) over one demonstration of `scenario`, beside the true goals.

    Args:
        results_dir: a `lga reproduce` results folder.
        scenario: the data's scenario.
        seed: the grid seed (the lga default-preset run on the most demonstrations is used).
        episode: the episode of the cell's dataset to show.

    Returns:
        The figure.

    Raises:
        InputError: no such run, or the episode or its labels missing.
    """
    what = f"fig_assignment_{scenario}"
    results = Path(results_dir)
    runs = cell_runs(results, "lga", seed, "default", scenario)
    if not runs:
        raise InputError(f"{what}: no lga run (default preset, seed {seed}) on {scenario} data")
    n_demos = max(runs)
    run = load_run(runs[n_demos])
    record = next(r for r in read_results(results) if str(r["cell"]) == runs[n_demos].name)
    demos = Demonstrations.load(results / str(record["dataset"]), field=f"{what}: dataset")
    if demos.hidden_assignments is None or not 0 <= episode < demos.n_episodes:
        raise InputError(f"{what}: episode {episode} with labels is not in {record['dataset']}")
    from lga.methods import inferred_assignment

    one = demos.subset(1, start=episode)
    own = inferred_assignment(run.model, run.config, one, run.method_state)[0]  # [H, N, K]
    step, _ = assignment_over_time(run.model, one, one_goal_per_agent=False)
    eps = run.method_state.get("eps")
    name = (f"lga's posterior ({run.config.posterior}" + (f", learned eps = {eps:.3f})" if
                                                         run.config.posterior == "chain" and eps else ")"))
    return _draw_assignment(step, own, demos.hidden_assignments[episode], name,
                            f"lga's inferred goals over one {scenario} demonstration (episode {episode}, "
                            f"seed {seed}; model trained on {n_demos} demonstrations)")


def fig_dynamic_assignment(results_dir: str | Path, out_dir: str | Path, scenario: str,
                           seed: int = 0) -> list[Path]:
    """Write `build_fig_dynamic_assignment` (episode 0) as fig_assignment_<scenario>.png / .pdf.

    Args:
        results_dir: a `lga reproduce` results folder.
        out_dir: the folder the PNG and PDF go to (created).
        scenario: the data's scenario.
        seed: the grid seed.

    Returns:
        The two paths written (PNG, PDF).
    """
    return save_figure(build_fig_dynamic_assignment(results_dir, scenario, seed), out_dir,
                       f"fig_assignment_{scenario}")


# -------------------------------------------------------------------------------------------- all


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


def plot_all(results_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Fig. 2, Fig. 3 and the assignment figure of a results folder; returns the files written.

    `out_dir` defaults to RESULTS_DIR/figures. Fig. 2 needs only results.json (an InputError if
    it is missing); the others need models and data and are skipped, with a note on stderr,
    when those are missing. They use seed 0, or the smallest seed of the records.

    Args:
        results_dir: a `lga reproduce` results folder.
        out_dir: where the figures go; None: RESULTS_DIR/figures.

    Returns:
        Every file written (with dynamic-scenario records also the switch and per-scenario
        assignment figures).
    """
    results = Path(results_dir)
    records = read_results(results)
    out = Path(out_dir) if out_dir is not None else results / "figures"
    static = [r for r in records if r.get("scenario", "static") == "static"]
    paths = fig2(static, out) if static else []
    seeds = sorted({int(r["seed"]) for r in records})
    seed = 0 if 0 in seeds else seeds[0]
    others: list[tuple[str, Callable[[], list[Path]]]] = [
        ("fig3", lambda: fig3(results, out, seed=seed)),
        ("fig_assignment", lambda: fig_assignment(results, out, seed=seed))]
    dynamic = sorted({str(r["scenario"]) for r in records if r.get("scenario", "static") != "static"})
    if dynamic:
        others.append(("fig_switches", lambda: fig_switches(results, out)))
    for scenario in dynamic:
        others.append((f"fig_assignment_{scenario}", functools.partial(
            fig_dynamic_assignment, results, out, scenario, seed=seed)))
    for name, make in others:
        try:
            paths += make()
        except InputError as e:
            reason = str(e).removeprefix(f"{name}: ")
            print(f"note: skipped {name}: {reason}", file=sys.stderr)
    return paths
