"""The `lga` command line: generate, inspect, train, evaluate, infer, demo."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from lga.errors import InputError


def _positive(name: str) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"{name} must be at least 1, got {value}")
        return value
    return parse


def cmd_generate(args: argparse.Namespace) -> None:
    from lga.config import EnvConfig
    from lga.generate import generate_demonstrations

    out = Path(args.out)
    if out.exists() and not args.force:
        raise InputError(f"--out {out}: file exists; pass --force to overwrite it")
    if args.noise < 0:
        raise InputError(f"--noise {args.noise}: must be >= 0 (standard deviation of action noise)")
    try:
        env_config = EnvConfig(n_agents=args.agents, n_goals=args.goals)
    except ValueError as e:
        raise InputError(str(e)) from None
    demos = generate_demonstrations(args.episodes, seed=args.seed, env_config=env_config,
                                    noise=args.noise, progress=not args.quiet)
    demos.save(out, force=True)
    print(f"wrote {out}")
    print(demos.summary())


def cmd_inspect(args: argparse.Namespace) -> None:
    from lga.data import Demonstrations

    print(Demonstrations.load(args.file, field="FILE").summary())


def cmd_demo(args: argparse.Namespace) -> None:
    from lga.generate import generate_demonstrations

    out = Path(args.out)
    demos = generate_demonstrations(500, seed=0, progress=True)
    path = demos.save(out / "demos.npz")
    print(f"wrote {path}")
    print(demos.summary())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lga", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="write expert demonstrations to a dataset file")
    g.add_argument("--episodes", type=_positive("--episodes"), default=500)
    g.add_argument("--agents", type=int, default=3)
    g.add_argument("--goals", type=int, default=3)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--noise", type=float, default=0.1)
    g.add_argument("--out", required=True)
    g.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=cmd_generate)

    i = sub.add_parser("inspect", help="print a summary of a dataset file")
    i.add_argument("file")
    i.set_defaults(func=cmd_inspect)

    d = sub.add_parser("demo", help="the main job on an embedded default")
    d.add_argument("--out", default="runs/demo")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except InputError as e:
        print(f"lga {args.command}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
