"""`lga import --from kloppy`: a tracking file of any provider kloppy reads, one team of it as an
lga dataset file (lga.sports.importer), with formation slots proposed from the data as goals.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from lga.errors import InputError

# provider -> (kloppy module, loader): each takes the metadata file and the raw tracking file
PROVIDERS = {"skillcorner": ("skillcorner", "load"), "metrica": ("metrica", "load_tracking_epts"),
             "tracab": ("tracab", "load"), "secondspectrum": ("secondspectrum", "load"),
             "sportec": ("sportec", "load_tracking"), "statsperform": ("statsperform", "load_tracking")}


def load_kloppy(provider: str, meta_data: str | Path, raw_data: str | Path) -> Any:
    """A kloppy TrackingDataset from a provider's metadata and raw tracking files.

    Args:
        provider: one of PROVIDERS.
        meta_data: the provider's metadata file (lineups, pitch, periods).
        raw_data: its tracking file.

    Returns:
        kloppy's TrackingDataset.

    Raises:
        InputError: kloppy missing, an unknown provider, a missing file, or a file kloppy cannot read.
    """
    import importlib

    if provider not in PROVIDERS:
        raise InputError(f"--provider {provider}: choose one of {', '.join(PROVIDERS)}")
    module, loader = PROVIDERS[provider]
    try:
        load = getattr(importlib.import_module(f"kloppy.{module}"), loader)
    except ImportError:
        raise InputError("--from kloppy: kloppy is not installed; pip install 'lga[sports]'") from None
    for name, path in (("--meta-data", meta_data), ("DATASET", raw_data)):
        if not Path(path).is_file():
            raise InputError(f"{name} {path}: no such file")
    try:
        return load(meta_data=str(meta_data), raw_data=str(raw_data))
    except (ValueError, KeyError, TypeError, OSError) as e:
        raise InputError(f"DATASET {raw_data}: kloppy's {provider} reader failed ({type(e).__name__}: "
                         f"{str(e)[:120]}); check --provider and --meta-data") from None


def import_team(dataset: Any, team: str, periods: tuple[int, ...] | None, rate: float, horizon: int,
                goals: str, starts: int, seed: int) -> Any:
    """One team of a kloppy dataset as Demonstrations with proposed (or template) goals.

    Args:
        dataset: kloppy's TrackingDataset.
        team: "home", "away" or the team's name.
        periods: period ids (None: all).
        rate: steps per second.
        horizon: steps per episode.
        goals: "formation" (label-free proposer) or "roles" (the identity template: reads who is
            who, for the oracle).
        starts: the proposer's k-means starts, chosen by objective.
        seed: the first start's seed.

    Returns:
        Demonstrations (lga.sports.importer).
    """
    from lga.sports.formation import fit_formation, fit_template
    from lga.sports.importer import build_demonstrations, team_frames
    from lga.sports.tracks import load_tracks

    frames = team_frames(load_tracks(dataset, rate), team, periods)
    if goals == "roles":
        formation = fit_template(frames.x, rate)
    else:
        formation = fit_formation(frames.x, rate, seed=seed, starts=starts)
    provider = str(getattr(dataset.metadata.provider, "value", dataset.metadata.provider))
    return build_demonstrations(frames, formation, horizon, goal_kind=goals,
                                extra={"provider": provider, "proposer_starts": list(formation.starts),
                                       "seed": seed})


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options `lga import --from kloppy` adds."""
    p.add_argument("--provider", default="skillcorner", choices=tuple(PROVIDERS),
                   help="kloppy: the tracking provider of DATASET")
    p.add_argument("--meta-data", default=None, help="kloppy: the provider's metadata file (lineups)")
    p.add_argument("--team", default="home", help="kloppy: home, away or the team's name")
    p.add_argument("--periods", default=None, help="kloppy: comma-separated period ids (default: all)")
    p.add_argument("--rate", type=float, default=2.0, help="kloppy: steps per second")
    p.add_argument("--horizon", type=int, default=20, help="kloppy: steps per episode")
    p.add_argument("--goals", default="formation", choices=("formation", "roles"),
                   help="kloppy: formation slots proposed from positions (label-free), or the lineup "
                        "roles' mean positions (reads identities: the oracle's goals)")
    p.add_argument("--starts", type=int, default=5, help="kloppy: the proposer's k-means starts")
    p.add_argument("--seed", type=int, default=0, help="kloppy: the proposer's first seed")


def cmd_import_kloppy(args: argparse.Namespace) -> Any:
    """`lga import DATASET --from kloppy ...`: the dataset to write (the caller saves it)."""
    if args.meta_data is None:
        raise InputError("--meta-data: --from kloppy needs the provider's metadata file (lineups)")
    periods = None
    if args.periods:
        try:
            periods = tuple(int(p) for p in args.periods.split(","))
        except ValueError:
            raise InputError(f"--periods {args.periods}: give period ids such as 1 or 1,2") from None
    dataset = load_kloppy(args.provider, args.meta_data, args.dataset)
    return import_team(dataset, args.team, periods, args.rate, args.horizon, args.goals, args.starts,
                       args.seed)
