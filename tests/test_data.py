"""Dataset format: round trip, determinism, validation of bad input, atomic writes, CLI errors."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np
import pytest

from lga.cli.main import main
from lga.data.dataset import Demonstrations
from lga.data.generate import generate_demonstrations
from lga.errors import InputError


@pytest.fixture(scope="module")
def demos() -> Demonstrations:
    return generate_demonstrations(40, seed=5)


def arrays(m=4, h=5, n=3, k=3):
    rng = np.random.default_rng(0)
    return dict(observations=rng.normal(size=(m, h, n, 4 + 2 * (n - 1))).astype(np.float32),
                actions=rng.normal(size=(m, h, n, 2)).astype(np.float32),
                goals=rng.normal(size=(m, h, k, 2)).astype(np.float32))


def test_round_trip(tmp_path: Path, demos: Demonstrations):
    path = demos.save(tmp_path / "d.npz")
    back = Demonstrations.load(path)
    for name, arr in demos.arrays().items():
        np.testing.assert_array_equal(back.arrays()[name], arr)
    assert back.metadata["seed"] == 5 and back.metadata["env"]["n_agents"] == 3
    assert back.hidden_assignments is not None and back.unlabeled().hidden_assignments is None


def test_same_seed_same_bytes_other_seed_differs(tmp_path: Path):
    a = generate_demonstrations(30, seed=1).save(tmp_path / "a.npz").read_bytes()
    b = generate_demonstrations(30, seed=1).save(tmp_path / "b.npz").read_bytes()
    c = generate_demonstrations(30, seed=2).save(tmp_path / "c.npz").read_bytes()
    assert a == b and a != c


def test_from_arrays_without_optional_fields(tmp_path: Path):
    a = arrays()
    d = Demonstrations.from_arrays(**{k: np.concatenate([v, v[:, -1:]], 1) if k != "actions" else v
                                      for k, v in a.items()})  # format 2: the final observation too
    back = Demonstrations.load(d.save(tmp_path / "x.npz"))
    assert back.rewards is None and back.hidden_assignments is None and back.n_episodes == 4


@pytest.mark.parametrize("change, message", [
    (lambda a: a.update(actions=a["actions"][..., :1]), "actions: shape"),
    (lambda a: a.update(goals=a["goals"][:, :3]), "goals: shape"),
    (lambda a: a.update(observations=a["observations"][0]), r"observations: expected \[M, H\+1, N"),
    (lambda a: a.update(observations=a["observations"].astype(np.int32)), "observations: expected floating"),
    (lambda a: a["actions"].__setitem__((0, 0, 0, 0), np.nan), "actions: contains NaN"),
    (lambda a: a["goals"].__setitem__((1, 2, 0, 1), np.inf), "goals: contains NaN or infinite"),
    (lambda a: a.update(arrays(n=1)), "N=1 agents"),
    (lambda a: a.update(goals=a["goals"][:, :, :0]), "K=0"),
    (lambda a: a.update(assignments=np.full((4, 5, 3), 3)), r"goal indices must lie in \[0, 3\)"),
    (lambda a: a.update(assignments=np.zeros((4, 5, 3), dtype=np.float32)), "assignments: expected integer"),
    (lambda a: a.update(metadata={"env": {"n_agents": 4}}), "metadata: env.n_agents=4 contradicts"),
])
def test_bad_arrays_are_refused_naming_the_field(change, message):
    a = arrays()
    change(a)
    with pytest.raises(InputError, match=message):
        Demonstrations.from_arrays(**a)


def test_missing_truncated_and_tampered_files(tmp_path: Path, demos: Demonstrations):
    with pytest.raises(InputError, match="no such file"):
        Demonstrations.load(tmp_path / "none.npz")
    good = demos.save(tmp_path / "good.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(good[: len(good) // 2])
    with pytest.raises(InputError, match="unreadable or truncated"):
        Demonstrations.load(tmp_path / "cut.npz")
    # Rewrite one array with altered values but keep the metadata: the checksum must catch it.
    with zipfile.ZipFile(tmp_path / "good.npz") as zf:
        entries = {n: zf.read(n) for n in zf.namelist()}
    tampered = demos.actions.copy()
    tampered[0, 0, 0, 0] += 0.5
    import io
    buf = io.BytesIO()
    np.lib.format.write_array(buf, tampered)
    entries["actions.npy"] = buf.getvalue()
    with zipfile.ZipFile(tmp_path / "bad.npz", "w") as zf:
        for n, b in entries.items():
            zf.writestr(n, b)
    with pytest.raises(InputError, match="checksum mismatch"):
        Demonstrations.load(tmp_path / "bad.npz")
    meta = json.loads(entries["metadata.json"])
    meta["env"]["n_goals"] = 5
    entries["actions.npy"] = zipfile.ZipFile(tmp_path / "good.npz").read("actions.npy")
    entries["metadata.json"] = json.dumps(meta).encode()
    with zipfile.ZipFile(tmp_path / "meta.npz", "w") as zf:
        for n, b in entries.items():
            zf.writestr(n, b)
    with pytest.raises(InputError, match="env.n_goals=5 contradicts"):
        Demonstrations.load(tmp_path / "meta.npz")


def test_interrupted_write_keeps_the_old_file(tmp_path: Path, demos: Demonstrations, monkeypatch):
    path = demos.save(tmp_path / "d.npz")
    before = path.read_bytes()

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(np.lib.format, "write_array", boom)
    with pytest.raises(KeyboardInterrupt):
        demos.subset(10).save(path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]


def test_cli_generate_inspect_and_errors(tmp_path: Path, capsys):
    out = tmp_path / "demo.npz"
    assert main(["generate", "--episodes", "12", "--seed", "3", "--out", str(out), "--quiet"]) == 0
    before = out.read_bytes()
    assert main(["generate", "--episodes", "5", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "--force" in err and len(err.splitlines()) == 1
    assert out.read_bytes() == before
    assert main(["generate", "--episodes", "5", "--agents", "1", "--out", str(tmp_path / "e.npz")]) == 2
    assert "--agents must be >= 2" in capsys.readouterr().err
    assert main(["generate", "--episodes", "5", "--agents", "3", "--goals", "2",
                 "--out", str(tmp_path / "e.npz")]) == 2
    assert "--goals >= --agents" in capsys.readouterr().err
    assert not (tmp_path / "e.npz").exists()
    assert main(["inspect", str(out)]) == 0
    assert "episodes M=12" in capsys.readouterr().out
    assert main(["inspect", str(tmp_path / "missing.npz")]) == 2


def test_generation_is_prefix_stable():
    small, large = generate_demonstrations(20, seed=4), generate_demonstrations(1030, seed=4)
    for name, arr in small.arrays().items():
        np.testing.assert_array_equal(large.subset(20).arrays()[name], arr)
    # across the chunk boundary too
    np.testing.assert_array_equal(generate_demonstrations(1025, seed=4).observations,
                                  large.subset(1025).observations)
