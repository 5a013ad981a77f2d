"""The `lga` command line: generate, inspect, train, evaluate, infer, demo."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from lga.config import METHODS, PRESETS, ModelConfig, TrainConfig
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


def train_config(args: argparse.Namespace) -> TrainConfig:
    from lga.config import preset_config

    overrides: dict[str, Any] = {"seed": args.seed, "device": args.device}
    if args.iterations is not None:
        overrides["iterations"] = args.iterations
    if args.posterior is not None:
        overrides["posterior"] = args.posterior
    if args.constraint is not None:
        overrides["one_goal_per_agent"] = args.constraint == "one-goal-per-agent"
    if args.covariance is not None:
        overrides["model"] = ModelConfig(covariance=args.covariance)
    try:
        return preset_config(args.method, args.preset, **overrides)
    except ValueError as e:
        raise InputError(str(e)) from None


def cmd_train(args: argparse.Namespace) -> None:
    from lga.data import Demonstrations
    from lga.evaluate import label_monitor
    from lga.train import check_data_fits, read_run_info, resolve_device, train

    resolve_device(args.device)
    out = Path(args.out)
    demos = Demonstrations.load(args.data)
    cfg = train_config(args)
    if args.resume:
        if not (out / "checkpoint.pt").is_file():
            raise InputError(f"--resume {out}: no checkpoint.pt there; start the run without --resume")
        check_data_fits(read_run_info(out), demos)
    elif (out / "config.json").exists() and not args.force:
        raise InputError(f"--out {out}: a run exists there; pass --resume to continue it "
                         "or --force to replace it")
    result = train(demos, cfg, run_dir=out, resume=args.resume, monitor=label_monitor(demos),
                   progress=not args.quiet)
    last = result.metrics[-1]
    print(f"trained {cfg.method} ({cfg.preset}) for {len(result.metrics)} iterations into {out}: "
          + "  ".join(f"{k}={v:.4g}" for k, v in last.items() if k != "iteration"))


def parse_assignment(text: str | None, n_goals: int) -> list[int] | None:
    if text is None:
        return None
    try:
        z = [int(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"--assignment {text!r}: give goal indices separated by commas, "
                         "e.g. 2,0,1") from None
    if len(set(z)) != len(z) or min(z) < 0 or max(z) >= n_goals:
        raise InputError(f"--assignment {text!r}: need distinct goal indices in [0, {n_goals})")
    return z


def cmd_evaluate(args: argparse.Namespace) -> None:
    import json

    from lga.config import EnvConfig
    from lga.evaluate import evaluate
    from lga.train import load_run

    run = load_run(args.run)
    env_config = EnvConfig(n_agents=run.info["data"]["n_agents"], n_goals=run.info["data"]["n_goals"])
    z = parse_assignment(args.assignment, env_config.n_goals)
    if z is not None and len(z) != env_config.n_agents:
        raise InputError(f"--assignment: give one goal index per agent ({env_config.n_agents})")
    result = evaluate(run.model, env_config, episodes=args.episodes, seed=args.seed, assignment=z)
    result["run"] = str(args.run)
    result["method"] = run.config.method
    if args.json:
        print(json.dumps(result, indent=2))
        return
    p, e = result["policy"], result["expert"]
    print(f"{run.config.method} on {args.episodes} episodes (seed {args.seed})"
          + ("" if z is None else f", assignment {z}"))
    print(f"  normalised reward {result['normalised_reward']:.3f}   (vs zero action: "
          f"{result['normalised_vs_zero']:.3f})")
    print(f"  team reward {p['team_reward']:.2f}   expert {e['team_reward']:.2f}   random-init "
          f"{result['random_init']['team_reward']:.2f}   "
          f"zero action {result['zero_action']['team_reward']:.2f}")
    print(f"  success {p['success']:.3f} (expert {e['success']:.3f})   final distance "
          f"{p['final_distance']:.3f}   collisions/episode {p['collisions']:.2f}")


def cmd_infer(args: argparse.Namespace) -> None:
    import json

    import numpy as np

    from lga.data import Demonstrations
    from lga.evaluate import assignment_accuracy
    from lga.io import atomic_write
    from lga.methods.lga import posterior_of
    from lga.train import check_data_fits, load_run

    run = load_run(args.run)
    demos = Demonstrations.load(args.data)
    check_data_fits(run.info, demos)
    out = Path(args.out)
    if out.exists() and not args.force:
        raise InputError(f"--out {out}: file exists; pass --force to overwrite it")
    lam = posterior_of(run.model, demos, run.config)  # [M, H, N, K]
    with atomic_write(out) as f:
        np.savez(f, posterior=lam.astype(np.float32))
    report: dict[str, Any] = {"out": str(out), "shape": list(lam.shape)}
    if demos.hidden_assignments is not None:
        report.update(assignment_accuracy(lam, demos.hidden_assignments))
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(f"wrote posterior lambda {tuple(lam.shape)} to {out}")
        if "acc_step" in report:
            print(f"  assignment accuracy: per step {report['acc_step']:.4f}   "
                  f"per episode {report['acc_episode']:.4f}")


def cmd_reproduce(args: argparse.Namespace) -> None:
    import dataclasses

    from lga.experiments import QUICK, GridConfig, markdown_table, reproduce, summarise

    if args.workers < 1:
        raise InputError(f"--workers {args.workers}: must be at least 1")
    grid = QUICK if args.quick else GridConfig()
    changes: dict[str, Any] = {}
    if args.presets:
        changes["presets"] = tuple(args.presets.split(","))
        bad = [p for p in changes["presets"] if p not in PRESETS]
        if bad:
            raise InputError(f"--presets: unknown {bad}; choose from {', '.join(PRESETS)}")
    if args.methods:
        changes["methods"] = tuple(args.methods.split(","))
        bad = [m for m in changes["methods"] if m not in METHODS]
        if bad:
            raise InputError(f"--methods: unknown {bad}; choose from {', '.join(METHODS)}")
    for key in ("demos", "seeds"):
        text = getattr(args, key)
        if text:
            try:
                changes[key] = tuple(int(v) for v in text.split(","))
            except ValueError:
                raise InputError(f"--{key} {text!r}: give integers separated by commas") from None
    if any(n < 1 for n in changes.get("demos", ())):
        raise InputError("--demos: every count must be at least 1")
    grid = dataclasses.replace(grid, **changes)
    t0 = time.perf_counter()
    records = reproduce(args.out, grid, backend=args.backend, workers=args.workers,
                        address=args.address, progress=not args.quiet)
    print(markdown_table(summarise(records)))
    print(f"{len(records)} cells in {args.out}/results.csv ({time.perf_counter() - t0:.0f} s this run)")
    if not args.no_plot:
        from lga.plots import plot_all

        for path in plot_all(args.out):
            print(f"wrote {path}")


def cmd_plot(args: argparse.Namespace) -> None:
    from lga.plots import plot_all

    for path in plot_all(args.results, args.out):
        print(f"wrote {path}")


def cmd_render(args: argparse.Namespace) -> None:
    from lga.render import render_gif
    from lga.train import load_run

    run = load_run(args.run)
    z = parse_assignment(args.assignment, run.info["data"]["n_goals"])
    render_gif(run.model, args.out, seed=args.seed, options=None if z is None else {"assignment": z})
    print(f"wrote {args.out}")


def cmd_demo(args: argparse.Namespace) -> None:
    """The main job on its embedded default: the quick grid, its table and the figures."""
    cmd_reproduce(argparse.Namespace(quick=True, out=args.out, backend="local", workers=args.workers,
                                     address=None, presets=None, methods=None, demos=None, seeds=None,
                                     no_plot=False, quiet=False))


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit code 2), like every other bad-input error here."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="lga", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)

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

    t = sub.add_parser("train", help="train a policy on a dataset")
    t.add_argument("--method", required=True, choices=METHODS)
    t.add_argument("--data", required=True)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--out", required=True, help="run folder")
    t.add_argument("--preset", default="default", choices=PRESETS)
    t.add_argument("--iterations", type=_positive("--iterations"), default=None,
                   help="EM steps (epochs for bc and oracle); default from the preset")
    t.add_argument("--posterior", choices=("step", "episode"), default=None,
                   help="lga: E-step per step (eq. 7) or tied over each episode")
    t.add_argument("--constraint", choices=("one-goal-per-agent", "none"), default=None,
                   help="lga: restrict the posterior to injective agent -> goal maps")
    t.add_argument("--covariance", choices=("diag", "full"), default=None)
    t.add_argument("--device", default="cpu")
    t.add_argument("--resume", action="store_true", help="continue an interrupted run")
    t.add_argument("--force", action="store_true", help="replace an existing run")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="roll a trained policy out (Section 4 protocol)")
    e.add_argument("run")
    e.add_argument("--episodes", type=_positive("--episodes"), default=100)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--assignment", help="re-task: goal index per agent, e.g. 2,0,1")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=cmd_evaluate)

    f = sub.add_parser("infer", help="write the posterior over goals for every step of a dataset")
    f.add_argument("run")
    f.add_argument("--data", required=True)
    f.add_argument("--out", required=True)
    f.add_argument("--force", action="store_true")
    f.add_argument("--json", action="store_true")
    f.set_defaults(func=cmd_infer)

    r = sub.add_parser("reproduce", help="run the paper's grid (Fig. 2) and write results and figures")
    r.add_argument("--quick", action="store_true", help="a reduced grid, minutes on a laptop")
    r.add_argument("--out", required=True, help="results folder; finished cells there are skipped")
    r.add_argument("--backend", default="local", choices=("local", "ray"))
    r.add_argument("--workers", type=int, default=1, help="parallel cells (local processes or ray CPUs)")
    r.add_argument("--address", default=None, help="ray: join this cluster instead of starting one")
    r.add_argument("--presets", default=None, help="comma-separated, e.g. default,paper")
    r.add_argument("--methods", default=None, help="comma-separated subset of the methods")
    r.add_argument("--demos", default=None, help="comma-separated demonstration counts")
    r.add_argument("--seeds", default=None, help="comma-separated seeds")
    r.add_argument("--no-plot", action="store_true")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=cmd_reproduce)

    pl = sub.add_parser("plot", help="draw Fig. 2, Fig. 3 and the assignment figure from a results folder")
    pl.add_argument("results")
    pl.add_argument("--out", default=None, help="figure folder (default RESULTS/figures)")
    pl.set_defaults(func=cmd_plot)

    rd = sub.add_parser("render", help="an animated GIF of one rollout of a trained run")
    rd.add_argument("run")
    rd.add_argument("--out", required=True)
    rd.add_argument("--seed", type=int, default=0)
    rd.add_argument("--assignment", default=None)
    rd.set_defaults(func=cmd_render)

    d = sub.add_parser("demo", help="the main job on an embedded default")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--workers", type=int, default=2)
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # argparse has printed its one-line error or the help
        return int(e.code or 0)
    try:
        args.func(args)
    except InputError as e:
        print(f"lga {args.command}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
