"""The paper's figures: Fig. 2 (normalised reward and assignment accuracy against the number of
demonstrations, mean and 95 % band over seeds), Fig. 3 (one scene rolled out by the expert, lga
and bc) and lga's inferred assignment over one demonstration. The `build_*` functions return
the Figure; the others write the files.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Rectangle

from lga.config import EnvConfig
from lga.data.dataset import Demonstrations
from lga.env.expert import PDExpert
from lga.env.rollout import Policy, Trajectories
from lga.errors import InputError
from lga.evaluation import episode_scores
from lga.experiments.grid import dataset_path
from lga.experiments.tables import summarise
from lga.plots.analysis import _largest_count, assignment_over_time, load_cell_run, scene_rollout
from lga.plots.style import (
    CONTACT_HALO,
    NOTE_BOX,
    STYLE,
    _new_figure,
    _rgb,
    _series_style,
    save_figure,
    series_label,
)
from lga.runs import run_env

# Fig. 3's scene: agents 0 and 1 start on the left and cross diagonally to the right, while
# agent 2 crosses both of their paths from the bottom to the top left; no agent's nearest
# landmark is its own (agent 1's is its farthest). A policy that ignores its goal input drifts
# toward the wrong landmarks or the middle, and the crossing puts the agents in each other's way.
FIG3_SCENE: dict[str, list] = {
    "agent_pos": [[-0.8, 0.6], [-0.8, -0.6], [0.2, -0.9]],
    "landmark_pos": [[0.7, 0.6], [0.7, -0.6], [-0.6, 0.7]],
    "assignment": [1, 0, 2],
}


def build_fig2(records: Iterable[dict[str, Any]]) -> Figure:
    """Fig. 2 as a Figure: (a) normalised reward and (b) per-step assignment accuracy vs demos.

    One line per (method, preset), the mean over seeds with its 95 % Student-t band (no band
    where a point has a single seed); the oracles, which train on the hidden labels, are dashed.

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
    order = {m: i for i, m in enumerate(("lga", "hard-em", "bc", "oracle", "oracle-nll"))}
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
    scores = episode_scores(tr, config.success_radius, config.agent_radius, config.n_goals)
    # contact_steps: (agent pair, step) contacts; each pair is counted once per step.
    return {"final_distance": float(scores["final_distance"][0]),
            "contact_steps": float(scores["collisions"][0]),
            "reached": float(scores["success"][0] * pos.shape[1])}


def build_fig3(results_dir: str | Path, n_demos: int | None = None, seed: int = 0,
               scene: dict[str, Any] | None = None) -> Figure:
    """Fig. 3 as a Figure: FIG3_SCENE rolled out by (a) the expert, (b) lga and (c) bc.

    The models are the runs of the lga and bc cells (default preset) of `seed`; `n_demos`
    defaults to the largest count that has both. Each agent's path takes the colour of its
    assigned landmark (the same colours as the GIFs of lga.plots.render). The scene is FIG3_SCENE for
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
    model, cfg = run.scorer, run.config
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
    over goals  [H, N, K] each, on the true goal [H, N] as shading.
    """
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
