"""Egocentric image observations (`lga generate --obs image`): what is drawn where, that the
landmarks never are, and that a rollout renders exactly what the dataset holds."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from lga.cli.main import main
from lga.config import ModelConfig
from lga.data.dataset import Demonstrations
from lga.data.generate import generate_demonstrations
from lga.env.images import ImageView, render_observations
from lga.models import DecoderSpec, GaussianPolicy, Inputs


def test_other_agents_and_the_arena_edge_are_drawn_where_they_are():
    view = ImageView(size=32, view=1.0, agent_radius=0.15, arena=1.0)
    # own velocity, own position (0.5, 0), one other agent 0.5 to the right and 0.5 up
    obs = torch.tensor([0.0, 0.0, 0.5, 0.0, 0.5, 0.5])
    img = render_observations(obs, view)  # [2, 32, 32]
    assert img.shape == (2, 32, 32) and img.dtype == torch.uint8
    rows, cols = torch.nonzero(img[0] == 255, as_tuple=True)
    # pixel centres x = (c + 0.5) / 16 - 1, y = 1 - (r + 0.5) / 16 (row 0 on top): the disc of
    # radius 0.15 around (0.5, 0.5)
    x, y = (cols.float() + 0.5) / 16 - 1, 1 - (rows.float() + 0.5) / 16
    assert abs(x.mean().item() - 0.5) < 0.04 and abs(y.mean().item() - 0.5) < 0.04
    assert torch.sqrt((x - 0.5) ** 2 + (y - 0.5) ** 2).max() <= 0.15
    # outside the arena: absolute x = 0.5 + pixel x > 1, i.e. pixel columns from 24 on
    outside = img[1] == 255
    assert outside[:, 24:].all() and not outside[:, :24].any()


def test_landmarks_are_never_drawn_and_features_are_the_velocity():
    vec = generate_demonstrations(3, seed=4)
    img = generate_demonstrations(3, seed=4, obs="image")
    np.testing.assert_array_equal(img.features, vec.observations[..., 0:2])
    np.testing.assert_array_equal(img.positions, vec.positions)
    np.testing.assert_array_equal(img.goals, vec.goals)
    moved = render_observations(torch.from_numpy(vec.observations), ImageView.of_dict(img.metadata))
    np.testing.assert_array_equal(moved.numpy(), img.observations)  # from obs alone: no goal in it
    assert img.metadata["observation"]["kind"] == "egocentric-image"


def test_a_rollout_renders_what_the_dataset_holds():
    vec = generate_demonstrations(2, seed=1)
    img = generate_demonstrations(2, seed=1, obs="image")
    torch.manual_seed(0)
    model = GaussianPolicy(DecoderSpec.from_demonstrations(img), ModelConfig(hidden=16))
    obs, goal = torch.from_numpy(vec.observations[:, 3]), torch.from_numpy(vec.goals[:, 3, :3])  # [2, N, .]
    from_dataset = model.mean_action(Inputs(torch.from_numpy(img.observations[:, 3]),
                                            torch.from_numpy(img.features[:, 3]),
                                            goal - torch.from_numpy(img.positions[:, 3])))
    assert torch.equal(model.act(obs, goal), from_dataset)


def test_cli_generate_image(tmp_path: Path, capsys):
    out = tmp_path / "im.npz"
    assert main(["generate", "--obs", "image", "--episodes", "2", "--out", str(out), "--quiet"]) == 0
    assert Demonstrations.load(out).observations.shape == (2, 26, 3, 2, 32, 32)
    assert main(["generate", "--obs", "image", "--episodes", "30000", "--out", str(out), "--force"]) == 2
    assert "at most" in capsys.readouterr().err
