"""The pictures of docs/real-match.md: the learned slots on a pitch, each player's slot over time
with exchanges marked, and ghost rollouts over the real paths (mplsoccer draws the pitch).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lga.sports.roles import role_recovery  # noqa: E402

PITCH = {"pitch_type": "secondspectrum", "pitch_length": 105, "pitch_width": 68}


def _pitch(ax: Any) -> None:
    from mplsoccer import Pitch

    Pitch(**PITCH, line_color="#888888", linewidth=1).draw(ax=ax)


def slots_on_pitch(halves: list[dict[str, Any]], path: Path) -> Path:
    """Each team-half's proposed slots (seed 0) around the team's mean reference, each named by
    the lineup role matched to it, beside the identity template's role positions (hollow).
    """
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.6))
    for ax, half in zip(axes.flat, halves, strict=True):
        _pitch(ax)
        row = half["seeds"][0]
        slots = row["proposer_fit"].slots
        centre = np.nanmean(row["proposer_fit"].reference, axis=0)
        matched = role_recovery(row["inferred"], len(slots))["matched"]
        role_of = {s: half["roles"][c] for c, s in enumerate(matched)}
        tpl = half["template"].slots + np.nanmean(half["template"].reference, axis=0)
        ax.scatter(tpl[:, 0], tpl[:, 1], s=160, facecolors="none", edgecolors="#999999", zorder=3)
        pts = slots + centre
        ax.scatter(pts[:, 0], pts[:, 1], s=160, c="#1f77b4", zorder=4)
        for j, (px, py) in enumerate(pts):
            ax.annotate(role_of.get(j, "?"), (px, py), color="white", ha="center", va="center",
                        fontsize=7, zorder=5)
        ax.set_title(f"{half['team']}, half {half['period']} (attacking right)", fontsize=9)
    fig.suptitle("Formation slots proposed from positions (filled; named by the role matched to them) and "
                 "the lineup roles' mean positions (hollow)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def slots_over_time(half: dict[str, Any], path: Path, minutes: float = 12.0) -> Path:
    """lga's slot for each column over the first `minutes` of a half; a tick marks each step at
    which a column's slot differs from its previous observed step (an exchange).
    """
    row = half["seeds"][0]
    demos, inferred = row["demos"], row["inferred"]  # [M, H, N]
    rate = demos.metadata["sports"]["rate"]
    first = np.asarray(demos.metadata["sports"]["episode_frames"]) - half["frames"].frames[0]
    steps = (first[:, None] + np.arange(demos.horizon)[None, :]).reshape(-1)
    slot = inferred.reshape(-1, inferred.shape[-1])
    keep = steps < minutes * 60 * rate
    t, slot = steps[keep] / rate / 60, slot[keep]
    matched = role_recovery(inferred, demos.n_goals)["matched"]
    colour = plt.get_cmap("tab10")
    fig, ax = plt.subplots(figsize=(11, 4))
    n = slot.shape[1]
    for c in range(n):
        seen = slot[:, c] >= 0
        ax.scatter(t[seen], np.full(seen.sum(), c), c=[colour(s % 10) for s in slot[seen, c]], s=4,
                   marker="s", linewidths=0)
        prev = np.where(seen)[0]
        change = prev[1:][slot[prev[1:], c] != slot[prev[:-1], c]]
        ax.scatter(t[change], np.full(len(change), c + 0.35), marker="v", s=10, c="black")
    labels = [f"{half['roles'][c]} ({half['columns'][c].split()[-1]})" for c in range(n)]
    ax.set_yticks(range(n), labels, fontsize=7)
    ax.set_xlabel("minutes into the half")
    handles = [plt.Line2D([], [], marker="s", ls="", color=colour(matched[c] % 10),
                          label=f"slot of {half['roles'][c]}") for c in range(n)]
    ax.legend(handles=handles, fontsize=6, ncol=5, loc="upper center", bbox_to_anchor=(0.5, -0.18))
    ax.set_title(f"{half['team']}, half {half['period']}: each player's slot (lga, seed 0; colour: the "
                 "slot, named by the role matched to it; ▼ a change of slot)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def ghost_rollouts(result: dict[str, Any], path: Path) -> Path:
    """8 s ghost rollouts of every player from the start with the most players seen: the real
    paths, lga's and constant velocity's.
    """
    real, paths = result["real"], result["paths"]  # [S, N, steps, 2]
    seen = np.isfinite(real[..., 0]).all(-1).sum(1)  # [S] players seen throughout
    s = int(np.argmax(seen))
    fig, ax = plt.subplots(figsize=(8, 5.4))
    _pitch(ax)
    for i in range(real.shape[1]):
        r = real[s, i]
        if not np.isfinite(r[:, 0]).any():
            continue
        ax.plot(r[:, 0], r[:, 1], color="black", lw=1.5, zorder=3)
        ax.plot(paths["lga"][s, i, :, 0], paths["lga"][s, i, :, 1], color="#d62728", lw=1.2, zorder=4)
        ax.plot(paths["constant velocity"][s, i, :, 0], paths["constant velocity"][s, i, :, 1],
                color="#7f7f7f", lw=1, ls="--", zorder=2)
    ax.plot([], [], color="black", label="real path")
    ax.plot([], [], color="#d62728", label="lga ghost (its predicted slots, others replayed)")
    ax.plot([], [], color="#7f7f7f", ls="--", label="constant velocity")
    ax.legend(fontsize=7, loc="lower left")
    ax.set_title(f"{result['team']}: 8 s open-loop rollouts on half {result['test']} (trained on half "
                 f"{result['train']})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def draw_all(halves: list[dict[str, Any]], results: list[dict[str, Any]], out: Path) -> list[Path]:
    """Every figure into `out`."""
    return [slots_on_pitch(halves, out / "match_slots.png"),
            slots_over_time(halves[0], out / "match_slots_over_time.png"),
            ghost_rollouts(next(r for r in results if r["seed"] == 0), out / "match_ghosts.png")]
