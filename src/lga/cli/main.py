"""The `lga` command: the parser of every verb (its options derived from the configuration
dataclasses, lga.options) and `main`, the one error boundary: bad input of any kind is one line
on stderr naming the field and the fix, exit code 2; Ctrl-C is one line with how to continue,
exit code 130 (SIGTERM the same, exit code 143); `--debug` (or LGA_DEBUG=1) adds the traceback.
Building the parser imports no torch, so `lga --help` and a mistyped option answer at once.
"""

from __future__ import annotations

import argparse
import difflib
import os
import signal
import sys
import threading
import traceback
import typing
from collections.abc import Sequence
from typing import Any, NoReturn

from lga.cli.common import (
    MAX_EVALUATE,
    MAX_GENERATE,
    MAX_IMAGE_EPISODES,
    MAX_WORKERS,
    RUN_FIELDS,
    SCHEDULE_HELP,
    _int_at_least,
    _positive,
    _seed,
)
from lga.cli.data_verbs import RECORD_ENVS, cmd_export, cmd_generate, cmd_import, cmd_inspect, cmd_record
from lga.cli.errors import _INTERRUPTED, _one_line, os_error_message
from lga.cli.grid_verbs import cmd_plot, cmd_reproduce
from lga.cli.run_verbs import cmd_evaluate, cmd_infer, cmd_render, cmd_train
from lga.config import (
    METHODS,
    PRESETS,
    EnvConfig,
    ExpertConfig,
    Posterior,
    TrainConfig,
    default_threads,
    preset_config,
)
from lga.errors import InputError
from lga.options import add_fields


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit code 2), like every other bad-input error here; an
    option the verb does not know is named with the verb and the closest options it has.
    """

    argv: list[str] = []

    def parse_known_args(self, args: Any = None, namespace: Any = None) -> Any:
        """argparse's, remembering the arguments for `error`'s suggestions."""
        self.argv = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(args, namespace)

    def error(self, message: str) -> NoReturn:
        """Print the usage error on one line and exit 2 (argparse's default adds the usage); an
        unknown option wins over what it caused (a mistyped required option is missing too).

        Args:
            message: argparse's message.
        """
        prog, unknown = unknown_option(self)
        if unknown:
            message = unknown
        self.exit(2, f"{prog}: error: {message}\n")


def _verb_parser(parser: argparse.ArgumentParser) -> tuple[argparse.ArgumentParser, list[str]]:
    """The parser of the verb named in parser.argv (itself for a verb's parser) and its arguments."""
    argv = getattr(parser, "argv", [])
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for i, token in enumerate(argv):
                if token in action.choices:
                    return action.choices[token], argv[i + 1:]
    return parser, argv


def unknown_option(parser: argparse.ArgumentParser) -> tuple[str, str]:
    """(prog, message) for the first option in the arguments that the verb does not know, with
    the closest ones it has; (parser.prog, "") when every option is known.

    Args:
        parser: the parser that failed (the top one or a verb's), with `argv` recorded.

    Returns:
        ("lga VERB", "unrecognized option --metod (did you mean --method?)"), or (prog, "").
    """
    verb, argv = _verb_parser(parser)
    if verb is parser and parser.prog == "lga":  # no verb named: a mistyped verb?
        verbs = [c for a in parser._actions if isinstance(a, argparse._SubParsersAction) for c in a.choices]
        first = next((t for t in argv if not t.startswith("-")), None)
        if first is not None and first not in verbs:
            close = difflib.get_close_matches(first, verbs, n=2, cutoff=0.6)
            hint = f" (did you mean {' or '.join(close)}?)" if close else f"; choose from {', '.join(verbs)}"
            return parser.prog, f"unknown command {first[:40]!r}{hint}"
    known = [s for a in verb._actions for s in a.option_strings]
    for token in argv:
        if token == "--":
            break
        name = token.split("=", 1)[0]
        if not name.startswith("-") or len(name) < 2 or name[1:2].isdigit() or name == "-":
            continue  # a value (a negative number among them)
        if name in known or (name.startswith("--") and any(k.startswith(name) for k in known)):
            continue  # known, or one of argparse's unambiguous abbreviations
        close = difflib.get_close_matches(name, [k for k in known if k.startswith("--")], n=2, cutoff=0.75)
        hint = f" (did you mean {' or '.join(close)}?)" if close else f"; see `{verb.prog} --help`"
        return verb.prog, f"unrecognized option {name[:60]}{hint}"
    return verb.prog, ""


class _Version(argparse.Action):
    """--version: the version and the commit (git is asked only when the option is given)."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS, **kwargs: Any) -> None:
        super().__init__(option_strings, dest=dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, namespace: Any, values: Any,
                 option_string: str | None = None) -> None:
        from lga.version import version_line

        print(version_line())
        parser.exit(0)


def _threads_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=_int_at_least("--threads", 1, 256), default=None,
                   help="torch CPU threads (default: OMP_NUM_THREADS if set, else 1; "
                        f"now {default_threads()})")


def _scaled_arena_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scaled-arena", action="store_true",
                   help="many agents: arena half-side and horizon grow as sqrt(N / 3) (stored as the "
                        "numbers; --arena / --horizon given explicitly win)")


def _builtin_env_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--builtin-env", action="store_true",
                   help="use lga's navigation env (with the run's N and K) for a run whose data came "
                        "from elsewhere")


class _Subparsers(argparse._SubParsersAction):
    """Every verb also takes --debug (as `lga --debug VERB` does)."""

    def add_parser(self, name: str, **kwargs: Any) -> argparse.ArgumentParser:
        parser = super().add_parser(name, **kwargs)
        _debug_option(parser)
        return parser


def _debug_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show the traceback of an error (also: LGA_DEBUG=1)")


def _dataset_output_options(p: argparse.ArgumentParser, seed_help: str) -> None:
    """The options of a verb that writes demonstrations: --episodes, --seed, --out, --force, --quiet."""
    p.add_argument("--episodes", type=_int_at_least("--episodes", 1, MAX_GENERATE), default=500,
                   help=f"number of demonstrations M, at most {MAX_GENERATE} (default: 500)")
    p.add_argument("--seed", type=_seed(), default=0, help=f"{seed_help} (default: 0)")
    p.add_argument("--out", required=True, help="dataset file to write (.npz)")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    """The `lga` parser: one subcommand per verb, each with its options (many derived from the
    config dataclasses) and `func` set to its cmd_* function.

    Returns:
        The parser.
    """
    p = Parser(prog="lga", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _debug_option(p)
    p.add_argument("--version", action=_Version, help="print the version and the commit it was built from")
    p.register("action", "parsers", _Subparsers)
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)

    g = sub.add_parser("generate", help="write expert demonstrations to a dataset file")
    _dataset_output_options(g, "dataset seed")
    g.add_argument("--obs", choices=("vector", "image"), default="vector",
                   help="vector: lga's observation (default); image: each agent's egocentric "
                        "view (lga.env.images.ImageView) of the other agents and the arena "
                        "edge (never the landmarks) with its velocity beside it; at most "
                        f"{MAX_IMAGE_EPISODES} episodes")
    _threads_option(g)
    _scaled_arena_option(g)
    add_fields(g.add_argument_group("environment"), EnvConfig)
    add_fields(g.add_argument_group("expert"), ExpertConfig)
    g.set_defaults(func=cmd_generate)

    rc = sub.add_parser("record", help="record demonstrations from a PettingZoo env (lga.data.record)")
    rc.add_argument("--env", required=True, choices=RECORD_ENVS,
                    help="lga: lga's env (PettingZoo adapter) with the PD expert; simple_spread_v3 / v4: "
                         "mpe2's, discrete actions, lga.data.spread's scripted controller (needs "
                         "lga[mpe2]; v4 mpe2 >= 1.2.0)")
    _dataset_output_options(rc, "recording seed")
    _threads_option(rc)
    add_fields(rc.add_argument_group("environment (lga; simple_spread_v3 reads --agents, --horizon)"),
               EnvConfig)
    add_fields(rc.add_argument_group("expert (lga; simple_spread reads --noise: the chance of a "
                                     "uniform action, default 0.1)"), ExpertConfig)
    po = rc.add_argument_group("simple_spread_v4's partial observability (unobserved entities are zeros, "
                               "so observations keep one size)")
    po.add_argument("--radius", type=_positive("--radius"), default=None,
                    help="agents and landmarks farther than this are not observed")
    po.add_argument("--agent-neighbors", type=_int_at_least("--agent-neighbors", 1, 1000), default=None,
                    help="observe only this many nearest other agents")
    po.add_argument("--landmark-neighbors", type=_int_at_least("--landmark-neighbors", 1, 1000), default=None,
                    help="observe only this many nearest landmarks")
    po.add_argument("--knn-mode", choices=("compact", "masked"), default=None,
                    help="compact: the observed ones nearest first (mpe2's default); masked: every entity "
                         "in its own slot, the unobserved ones zero")
    po.add_argument("--terminate-on-success", action="store_true",
                    help="an episode ends once every landmark is covered (episodes of different lengths)")
    rc.set_defaults(func=cmd_record)

    ex = sub.add_parser("export", help="write a dataset as a Minari dataset or flat per-agent trajectories, "
                                       "or a run's policy for deployment without lga")
    ex.add_argument("data", metavar="DATA_OR_RUN",
                    help="dataset file (format 2); for --to policy a run folder")
    ex.add_argument("--to", required=True, choices=("minari", "flat", "policy"),
                    help="minari: a Minari dataset (the joint Dict of the agents; needs lga[minari]); "
                         "flat: one trajectory per (episode, agent) in a .npz (imitation's fields); "
                         "policy: the run's deterministic policy as a torch.export program (.pt2) that "
                         "torch alone loads")
    ex.add_argument("--dataset-id", default=None, help="minari: the dataset id, e.g. lga/nav/expert-v0")
    ex.add_argument("--minari-root", default=None,
                    help="minari: the datasets folder (default: MINARI_DATASETS_PATH or ~/.minari/datasets)")
    ex.add_argument("--out", default=None, help="flat: the .npz to write; policy: the .pt2 to write")
    ex.add_argument("--force", action="store_true", help="replace an existing dataset or file")
    ex.set_defaults(func=cmd_export)

    im = sub.add_parser("import", help="read a Minari dataset (as lga export writes it), or one team of "
                                       "a kloppy tracking file, into a dataset file")
    im.add_argument("dataset", metavar="DATASET", help="the Minari dataset id, or kloppy's raw tracking file")
    im.add_argument("--from", dest="source", required=True, choices=("minari", "kloppy"), help="where from")
    im.add_argument("--minari-root", default=None,
                    help="the datasets folder (default: MINARI_DATASETS_PATH or ~/.minari/datasets)")
    from lga.sports.importer_cli import add_arguments as kloppy_arguments

    kloppy_arguments(im)
    im.add_argument("--out", required=True, help="dataset file to write (.npz)")
    im.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    im.set_defaults(func=cmd_import)

    i = sub.add_parser("inspect", help="print a summary of a dataset file")
    i.add_argument("file")
    i.set_defaults(func=cmd_inspect)

    t = sub.add_parser("train", help="train a policy on a dataset")
    t.add_argument("--method", choices=METHODS, default=None,
                   help="learning method (required, except with --resume: the run's own)")
    t.add_argument("--preset", default=None, choices=PRESETS,
                   help="named defaults the options below change (default: default; paper = Appendix C)")
    t.add_argument("--data", default=None,
                   help="dataset file (lga generate, or your own; required, except with --resume: "
                        "the run's own)")
    t.add_argument("--out", required=True, help="run folder")
    how = t.add_mutually_exclusive_group()
    how.add_argument("--resume", action="store_true",
                     help="continue an interrupted run with its own method, data and settings")
    how.add_argument("--force", action="store_true", help="replace an existing run")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.add_argument("--tensorboard", action="store_true",
                   help="also log every EM step's metrics to RUN/tensorboard (tensorboard --logdir "
                        "RUN/tensorboard; needs lga[tensorboard])")
    _threads_option(t)
    add_fields(t.add_argument_group("training (defaults of lga's default preset)"), TrainConfig,
               defaults=preset_config("lga"), skip=("method", "preset", "threads"),
               also=("paper preset", preset_config("lga", "paper")))
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="roll a trained policy out (Section 4 protocol)")
    e.add_argument("run", help="run folder")
    e.add_argument("--episodes", type=_int_at_least("--episodes", 1, MAX_EVALUATE), default=100,
                   help=f"evaluation episodes, at most {MAX_EVALUATE} (default: 100)")
    e.add_argument("--seed", type=_seed(), default=0, help="episode seed (default: 0)")
    e.add_argument("--assignment", help="re-task: goal index per agent, e.g. 2,0,1")
    e.add_argument("--schedule", help=SCHEDULE_HELP)
    e.add_argument("--json", action="store_true", help="print the full result as JSON")
    _builtin_env_option(e)
    _threads_option(e)
    e.set_defaults(func=cmd_evaluate)

    f = sub.add_parser("infer", help="write the posterior over goals for every step of a dataset")
    f.add_argument("run", help="run folder")
    f.add_argument("--data", required=True, help="dataset file")
    f.add_argument("--out", required=True, help="file for lambda [M, H, N, K] (.npz)")
    f.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    f.add_argument("--json", action="store_true", help="print the report as JSON")
    f.add_argument("--posterior", choices=typing.get_args(Posterior), default=None,
                   help="lga: the E-step to use instead of the run's own")
    f.add_argument("--plot", default=None, metavar="DIR",
                   help="where the data has labels, also draw lambda's reliability diagram into DIR "
                        "(fig_reliability.png and .pdf)")
    _threads_option(f)
    f.set_defaults(func=cmd_infer)

    from lga.experiments.grid import GridConfig

    r = sub.add_parser("reproduce", help="run the paper's grid (Fig. 2) and write results and figures")
    r.add_argument("--out", required=True, help="results folder; finished cells there are skipped")
    r.add_argument("--quick", action="store_true",
                   help="a reduced grid, minutes on a laptop (100 and 500 demos, seeds 0,1,2)")
    r.add_argument("--suite", choices=("dynamic", "sharing"), default=None,
                   help="dynamic: every scenario x oracle, bc, hard-em (per step and Viterbi), lga with "
                        "each posterior at 500 demonstrations, and 20 / 50 on the static task; sharing: "
                        "gather, handoff and late x oracle, oracle-nll, bc, lga at 500")
    r.add_argument("--backend", default="local", choices=("local", "ray"), help="(default: local)")
    r.add_argument("--workers", type=_int_at_least("--workers", 1, MAX_WORKERS), default=1,
                   help="parallel cells, local processes or ray CPUs (default: 1)")
    r.add_argument("--address", default=None, help="ray: join this cluster instead of starting one")
    r.add_argument("--no-plot", action="store_true", help="skip the figures")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    add_fields(r.add_argument_group("grid"), GridConfig, skip=("overrides", "env"))
    _scaled_arena_option(r)
    add_fields(r.add_argument_group("environment of every dataset"), EnvConfig, skip=("scenario",))
    add_fields(r.add_argument_group("training of every cell (defaults of lga's default preset)"),
               TrainConfig, defaults=preset_config("lga"), skip=RUN_FIELDS,
               also=("paper preset", preset_config("lga", "paper")))
    r.set_defaults(func=cmd_reproduce)

    pl = sub.add_parser("plot", help="draw Fig. 2, Fig. 3 and the assignment figure from a results folder, "
                                     "or a run's learning curves")
    pl.add_argument("results", metavar="RESULTS_OR_RUN",
                    help="results folder of lga reproduce, or a run folder of lga train (its learning "
                         "curves)")
    pl.add_argument("--out", default=None, help="figure folder (default RESULTS/figures, RUN/figures)")
    pl.add_argument("--data", default=None, help="a run folder: also the reliability diagram of its "
                                                 "posterior on this labelled dataset (how far lambda is a "
                                                 "probability)")
    pl.set_defaults(func=cmd_plot)

    rd = sub.add_parser("render", help="an animated GIF of one rollout of a trained run")
    rd.add_argument("run", help="run folder")
    rd.add_argument("--out", required=True, help="GIF file to write")
    rd.add_argument("--seed", type=_seed(), default=0, help="scene seed (default: 0)")
    rd.add_argument("--assignment", default=None, help="re-task: goal index per agent, e.g. 2,0,1")
    rd.add_argument("--schedule", default=None, help=SCHEDULE_HELP)
    rd.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    _builtin_env_option(rd)
    _threads_option(rd)
    rd.set_defaults(func=cmd_render)

    d = sub.add_parser("demo", help="the main job on an embedded default (the quick grid)")
    d.add_argument("--out", default="runs/demo", help="results folder (default: runs/demo)")
    d.add_argument("--workers", type=_int_at_least("--workers", 1, MAX_WORKERS), default=2,
                   help="parallel cells (default: 2)")
    d.set_defaults(func=cmd_demo)
    return p


def cmd_demo(args: argparse.Namespace) -> None:
    """The main job on its embedded default: the quick grid, its table and the figures."""
    cmd_reproduce(build_parser().parse_args(
        ["reproduce", "--quick", "--out", args.out, "--workers", str(args.workers)]))


def _shorten(message: str, most: int = 600) -> str:
    """A message of at most `most` characters: its start and its end (where the fix is) kept."""
    if len(message) <= most:
        return message
    return f"{message[:most // 2]} ...({len(message) - most} characters)... {message[-most // 3:]}"


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as Ctrl-C is (the same cleanup, the same resume hint)."""


def _on_sigterm(main_pid: int) -> Any:
    def handler(signum: int, frame: Any) -> None:
        if os.getpid() != main_pid:  # a forked worker: end as SIGTERM ends a process
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        raise Terminated
    return handler


def main(argv: Sequence[str] | None = None) -> int:
    """The `lga` command: parse, run the verb, and turn every failure into one line on stderr.

    Args:
        argv: the arguments after the program name; None: sys.argv[1:].

    Returns:
        The exit code: 0, 2 for bad input (and usage errors, OS errors, out of memory), 130 for
        Ctrl-C, 143 for SIGTERM, 141 for a closed pipe, 1 for a bug.
    """
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # argparse has printed its one-line error or the help
        return int(e.code or 0)
    debug = getattr(args, "debug", False) or os.environ.get("LGA_DEBUG", "") not in ("", "0")
    verb = args.command

    def fail(code: int, message: str) -> int:
        if debug:
            traceback.print_exc()
        print(f"lga {verb}: {message}", file=sys.stderr)
        return code

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _on_sigterm(os.getpid())) if main_thread else None
    try:
        args.func(args)
        sys.stdout.flush()
    except InputError as e:
        return fail(2, f"error: {_shorten(_one_line(str(e)))}")
    except Terminated:
        hint = _INTERRUPTED.get(verb, "nothing was changed")
        return fail(128 + signal.SIGTERM, f"terminated (SIGTERM); {hint}")
    except KeyboardInterrupt:
        hint = _INTERRUPTED.get(verb, "nothing was changed")
        return fail(130, f"interrupted; {hint}")
    except BrokenPipeError:  # the reader went away (`lga inspect f | head -1`): stop quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        if debug:
            traceback.print_exc()
        return 128 + 13  # as a process ended by SIGPIPE
    except OSError as e:
        return fail(2, f"error: {_one_line(os_error_message(e, args))}")
    except MemoryError:
        return fail(2, "error: not enough memory for this; use fewer episodes, agents or a smaller model")
    except Exception as e:  # a bug: still one line, the traceback with --debug
        return fail(1, f"internal error ({type(e).__name__}: {_one_line(str(e))[:200]}); this is a bug "
                       "in lga: rerun with --debug for the traceback and report it")
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
    return 0


if __name__ == "__main__":
    sys.exit(main())
