"""The results tables: mean and 95 % confidence interval per group of cells, as rows and Markdown."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np


def summarise(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean and 95 % confidence half-width (Student t) per (method, preset, n_demos).

    Records are grouped by (scenario, n_demos, method, preset, variant): grids with other
    settings (overrides, env) in one folder stay apart.

    Args:
        records: cell records.

    Returns:
        One row per group (scenarios in the order static, swap, moving, relay, then others):
        its keys ("variant" only where not the default grid's), "seeds" (records in it), and
        for each of normalised_reward, normalised_vs_zero, success, acc_step, acc_episode and
        train_seconds the mean and "<key>_ci" (NaN with one record).
    """
    from scipy import stats

    groups: dict[tuple[str, int, str, str, str], list[dict[str, Any]]] = {}
    for r in records:
        group = (str(r.get("scenario", "static")), int(r["n_demos"]), r["method"], r["preset"],
                 str(r.get("variant", "")))
        groups.setdefault(group, []).append(r)
    rows = []
    order = {s: i for i, s in enumerate(("static", "swap", "moving", "relay"))}
    for (scenario, n, method, preset, variant), rs in sorted(groups.items(),
                                                            key=lambda kv: (order.get(kv[0][0], 9), kv[0])):
        row: dict[str, Any] = {"scenario": scenario, "method": method, "preset": preset, "n_demos": n,
                               **({"variant": variant} if variant else {}), "seeds": len(rs)}
        for key in ("normalised_reward", "normalised_vs_zero", "success", "acc_step", "acc_episode",
                    "train_seconds"):
            x = np.array([float(r[key]) for r in rs])
            half = (float(stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x)))
                    if len(x) > 1 else float("nan"))
            row[key] = float(x.mean())
            row[key + "_ci"] = half
        rows.append(row)
    return rows


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """The README's results table of `summarise` rows.

    Args:
        rows: summarise's rows.

    Returns:
        A Markdown table, one line per row, with a scenario column only where a row is not static
        (where rows come from grids of different settings, each one's variant in brackets after
        the preset).
    """
    scenarios = len({r["scenario"] for r in rows}) > 1 or any(r["scenario"] != "static" for r in rows)
    several = len({r.get("variant", "") for r in rows}) > 1  # grids of other settings side by side
    lines = [("| scenario " if scenarios else "") + "| demos | method | preset | seeds | normalised reward "
             "| vs zero-action | success | acc/step | acc/episode | train s |",
             ("|---" if scenarios else "") + "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            (f"| {r['scenario']} " if scenarios else "") +
            f"| {r['n_demos']} | {r['method']} | {r['preset']}"
            + (f" [{r.get('variant') or 'default grid'}]" if several else "") + f" | {r['seeds']} | "
            f"{r['normalised_reward']:.3f} ± {r['normalised_reward_ci']:.3f} | "
            f"{r['normalised_vs_zero']:.3f} ± {r['normalised_vs_zero_ci']:.3f} | "
            f"{r['success']:.3f} ± {r['success_ci']:.3f} | {r['acc_step']:.3f} | {r['acc_episode']:.3f} | "
            f"{r['train_seconds']:.0f} |")
    return "\n".join(lines)
