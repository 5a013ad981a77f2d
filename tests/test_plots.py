"""Figures (lga.plots) and GIFs (lga.plots.render) from a tiny reproduce results folder.

One module-scoped grid of tiny models (a few seconds on a CPU) stands in for a real sweep: the
tests check that every figure is written as a valid PNG and PDF, shows what it should (one
line per method), fails with an InputError naming a missing input, and that GIFs hold one
frame per step and are written atomically.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from PIL import Image, ImageSequence

from lga.config import EnvConfig, ModelConfig
from lga.env.expert import PDExpert
from lga.errors import InputError
from lga.experiments.grid import GridConfig
from lga.experiments.runner import reproduce
from lga.plots.analysis import cell_runs, load_cell_run, steps_from_switch, switch_accuracy
from lga.plots.figures import plot_all
from lga.plots.paper import FIG3_SCENE, build_fig2, build_fig3, fig2, fig3, fig_assignment
from lga.plots.render import render_gif

GRID = GridConfig(methods=("bc", "lga", "oracle"), demos=(20, 40), seeds=(0, 1), eval_episodes=10,
                  overrides=dict(iterations=2, max_iterations=None, steps_per_iteration=20, batch_size=256,
                                 model=ModelConfig(hidden=32)))
MIN_PX = 300


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A reproduce folder of the tiny grid: cells, tables, models and datasets."""
    root = tmp_path_factory.mktemp("results")
    reproduce(root, GRID, backend="local", workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def records(results: Path) -> list[dict[str, Any]]:
    return json.loads((results / "results.json").read_text())


def assert_png(path: Path) -> None:
    assert path.is_file()
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == "PNG"
        assert min(im.size) > MIN_PX


def assert_pdf(path: Path) -> None:
    assert path.is_file()
    data = path.read_bytes()
    assert data.startswith(b"%PDF") and b"%%EOF" in data[-1024:]


def assert_figure_files(paths: list[Path], name: str) -> None:
    assert [p.name for p in paths] == [f"{name}.png", f"{name}.pdf"]
    assert_png(paths[0])
    assert_pdf(paths[1])
    assert not list(paths[0].parent.glob(".*.tmp")), "atomic write left a temporary file"


def test_fig2_files(results: Path, records: list[dict[str, Any]], tmp_path: Path) -> None:
    assert_figure_files(fig2(records, tmp_path), "fig2")


def test_fig2_one_line_per_method(records: list[dict[str, Any]]) -> None:
    fig = build_fig2(records)
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert set(legend) == {"lga", "bc", "oracle", "95 % CI over seeds"}
    for ax in fig.axes:  # both panels: reward and assignment accuracy
        lines = [line for line in ax.get_lines() if not line.get_label().startswith("_")]
        assert sorted(line.get_label() for line in lines) == ["bc", "lga", "oracle"]
        for line in lines:
            np.testing.assert_array_equal(line.get_xdata(), [20, 40])
        oracle = next(line for line in lines if line.get_label() == "oracle")
        assert oracle.get_linestyle() == "--"
        assert len(ax.collections) == 3  # one CI band per line (two seeds per point)


def test_fig2_paper_preset_label(records: list[dict[str, Any]]) -> None:
    paper = [{**r, "preset": "paper"} for r in records if r["method"] == "lga"]
    legend = [t.get_text() for t in build_fig2(records + paper).legends[0].get_texts()]
    assert "lga (paper preset)" in legend and "lga" in legend


def test_fig2_no_records() -> None:
    with pytest.raises(InputError, match="no cell records"):
        build_fig2([])


def test_fig3_files(results: Path, tmp_path: Path) -> None:
    assert_figure_files(fig3(results, tmp_path), "fig3")
    fig = build_fig3(results, n_demos=20, seed=1)
    assert len(fig.axes) == 3
    assert "20 demonstrations" in fig.get_suptitle()
    for ax in fig.axes:
        assert ax.get_aspect() == 1.0
        assert "world units" in ax.get_xlabel()


def test_fig3_scene_is_valid() -> None:
    z = FIG3_SCENE["assignment"]
    assert np.shape(FIG3_SCENE["agent_pos"]) == (3, 2) and np.shape(FIG3_SCENE["landmark_pos"]) == (3, 2)
    assert sorted(z) == [0, 1, 2]
    # The paths cross: no agent's nearest landmark is its own.
    agents, marks = np.array(FIG3_SCENE["agent_pos"]), np.array(FIG3_SCENE["landmark_pos"])
    nearest = np.linalg.norm(agents[:, None] - marks[None], axis=-1).argmin(1)
    assert (nearest != np.array(z)).all()


def test_fig3_default_count_is_largest(results: Path) -> None:
    assert set(cell_runs(results, "lga", 0)) == {20, 40}
    assert "40 demonstrations" in build_fig3(results).get_suptitle()


def test_fig3_missing_model(results: Path, tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"no finished lga run \(default preset, 999 demos, seed 0\)"):
        fig3(results, tmp_path, n_demos=999)
    partial = tmp_path / "partial"
    shutil.copytree(results, partial)
    for path in (partial / "runs").glob("bc-*/model.pt"):
        path.unlink()
    with pytest.raises(InputError, match="bc"):
        fig3(partial, tmp_path)
    model = cell_runs(partial, "lga", 0)[20] / "model.pt"
    model.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="corrupt"):
        load_cell_run(partial, "lga", 20, 0)


def test_fig_assignment_files(results: Path, tmp_path: Path) -> None:
    assert_figure_files(fig_assignment(results, tmp_path, seed=1, episode=3), "fig_assignment")
    with pytest.raises(InputError, match="episode=40"):
        fig_assignment(results, tmp_path, episode=40)


def test_plot_all(results: Path) -> None:
    paths = plot_all(results)
    assert sorted(p.name for p in paths) == sorted(
        f"{n}.{e}" for n in ("fig2", "fig3", "fig_assignment") for e in ("png", "pdf"))
    assert all(p.parent == results / "figures" for p in paths)


def test_plot_all_without_models(results: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(results / "results.json", bare / "results.json")
    paths = plot_all(bare, tmp_path / "figs")
    assert [p.name for p in paths] == ["fig2.png", "fig2.pdf"]
    err = capsys.readouterr().err
    assert "skipped fig3" in err and "skipped fig_assignment" in err


def test_plot_all_needs_results_json(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="results.json"):
        plot_all(tmp_path)
    (tmp_path / "results.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        plot_all(tmp_path)


def gif_frames(path: Path) -> list[Image.Image]:
    with Image.open(path) as im:
        assert im.format == "GIF"
        return [f.copy().convert("RGB") for f in ImageSequence.Iterator(im)]


def test_render_gif_model(results: Path, tmp_path: Path) -> None:
    model = load_cell_run(results, "lga", 40, 0).model
    out = render_gif(model, tmp_path / "episode.gif", seed=3)
    assert out == tmp_path / "episode.gif"
    frames = gif_frames(out)
    assert len(frames) == EnvConfig().horizon + 1 == 26
    assert frames[0].size == (400, 400)
    assert [p.name for p in tmp_path.iterdir()] == ["episode.gif"]  # no temporary file left


def test_render_gif_policy_and_options(tmp_path: Path) -> None:
    calls: list[torch.Tensor] = []
    expert = PDExpert()

    def policy(obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        calls.append(goal)
        return expert(obs, goal)

    out = render_gif(policy, tmp_path / "sub" / "scene.gif", options=FIG3_SCENE, fps=5)
    assert len(gif_frames(out)) == 26 and len(calls) == 25
    marks = torch.tensor(FIG3_SCENE["landmark_pos"])[FIG3_SCENE["assignment"]]
    torch.testing.assert_close(calls[0][0], marks)  # each agent is handed its assigned landmark
    with Image.open(out) as im:
        assert im.info["duration"] == 200


def test_render_gif_bad_input(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="fps"):
        render_gif(PDExpert(), tmp_path / "x.gif", fps=0)
    with pytest.raises(InputError, match="assignment"):
        render_gif(PDExpert(), tmp_path / "x.gif", options={"assignment": [0, 3, 1]})
    assert not list(tmp_path.iterdir())


def test_steps_from_switch_is_the_signed_distance_to_the_nearest_change():
    z = np.array([[0, 0, 0, 1, 1, 1, 1, 2]])[:, :, None]  # switches start steps 3 and 7
    assert steps_from_switch(z)[0, :, 0].tolist() == [-3, -2, -1, 0, 1, 2, -1, 0]
    assert (steps_from_switch(np.zeros((1, 5, 1), dtype=np.int64)) == 5).all()  # never: the sentinel H


def test_dynamic_figures_from_a_swap_grid(tmp_path: Path) -> None:
    grid = GridConfig(methods=("hard-em-viterbi", "lga"), presets=("default", "episode"), demos=(20,),
                      seeds=(0,), eval_episodes=5, scenarios=("swap",),
                      overrides=dict(iterations=3, max_iterations=None, steps_per_iteration=30,
                                     batch_size=256, posterior="chain", model=ModelConfig(hidden=32)))
    reproduce(tmp_path, grid, progress=False)
    paths = {p.name for p in plot_all(tmp_path)}
    assert {"fig_switches.png", "fig_assignment_swap.png", "fig_switches.pdf"} <= paths
    assert "fig2.png" not in paths  # Fig. 2 is the paper's static task only
    curves = switch_accuracy(tmp_path, "swap")
    assert set(curves) == {("lga", "default"), ("lga", "episode"), ("hard-em-viterbi", "default")}
    for acc in curves.values():
        assert acc.shape == (16,) and ((0 <= acc) & (acc <= 1)).all()
