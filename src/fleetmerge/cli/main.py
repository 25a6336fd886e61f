"""``fleetmerge`` command line: ``run`` a fleet, ``report`` or ``evaluate`` a finished run, ``combine``
runs on different seeds, ``collect`` demonstrations, ``flower`` for Flower."""

from __future__ import annotations

import argparse
import logging
import shlex
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from fleetmerge.cli.errors import describe_error, expected_error
from fleetmerge.cli.jobs import jobs_option, set_threads
from fleetmerge.cli.options import (
    add_cache_option,
    add_fleet_options,
    config_from_args,
    csv_list,
    seeds_list,
)
from fleetmerge.cli.progress import progress_bar
from fleetmerge.cli.run import command_run

__all__ = ["DEFAULT_BENCHMARK", "build_parser", "config_from_args", "main"]

DEFAULT_BENCHMARK = "digits"
"""What ``fleetmerge run`` runs with no arguments: the fleet that shows in minutes, with no extra
installed, a merged policy near joint training and alignment lifting a one-shot merge above
averaging (docs/main-job.md; Meta-World is ``--benchmark metaworld``)."""


class Parser(argparse.ArgumentParser):
    """The top-level parser, which knows its commands' parsers (so that an option a command does
    not know is reported with that command's usage, not the top level's)."""

    commands: Mapping[str, argparse.ArgumentParser]

    def parse_args(self, args: Sequence[str] | None = None, namespace: Any = None) -> Any:  # type: ignore[override]
        parsed, extra = self.parse_known_args(args, namespace)
        if extra:
            command = self.commands.get(getattr(parsed, "command", None) or "")
            (command or self).error(f"unrecognized arguments: {' '.join(extra)}")
        return parsed


def build_parser() -> Parser:
    import fleetmerge

    parser = Parser(prog="fleetmerge", description=__doc__)
    parser.add_argument("--version", action="version", version=f"fleetmerge {fleetmerge.__version__}")
    parser.add_argument(
        "--debug",
        action="store_true",
        help="on a failure, show Python's traceback instead of one line (anywhere on the command line)",
    )
    sub = parser.add_subparsers(dest="command")
    parser.commands = sub.choices
    _add_run_parser(sub)
    report = sub.add_parser("report", help="regenerate the report and plots of a run (a partial one too)")
    report.add_argument("run_dir", type=Path)
    _add_results_parser(sub)
    _add_evaluate_parser(sub)
    combine = sub.add_parser(
        "combine",
        help="one run from finished runs of one configuration on different seeds (e.g. from two machines)",
    )
    combine.add_argument(
        "run_dirs", type=Path, nargs="+", help="finished runs of one configuration on disjoint seeds"
    )
    combine.add_argument("--out", type=Path, required=True, help="the combined run directory (new)")
    from fleetmerge.cli.collect import add_collect_parser
    from fleetmerge.cli.convert import add_convert_parser
    from fleetmerge.cli.flower import add_flower_parser
    from fleetmerge.cli.merge import add_merge_parser

    add_merge_parser(sub)
    add_convert_parser(sub)
    add_collect_parser(sub)
    add_flower_parser(sub, add_fleet_options)
    return parser


def _add_run_parser(sub: Any) -> None:
    run = sub.add_parser(
        "run", help=f"run a fleet end to end and compare methods (default: {DEFAULT_BENCHMARK})"
    )
    machine = add_fleet_options(run)
    machine.add_argument(
        "--jobs",
        type=jobs_option,
        default=None,
        help="seeds run at once, each in its own process with --threads threads (default auto: as "
        "many as the seeds and this machine's cores allow; 1 runs them one after another; docs/fleet.md)",
    )
    machine.add_argument(
        "--extend",
        action="store_true",
        help="give the run in --out more --rounds: it continues from its last round (its other "
        "options repeated; iterative merges, constant server schedule; docs/fleet.md)",
    )
    run.set_defaults(benchmark=DEFAULT_BENCHMARK)


def _add_results_parser(sub: Any) -> None:
    results = sub.add_parser("results", help="write a docs/results page from runs (unfinished ones marked)")
    results.add_argument("run_dirs", type=Path, nargs="+")
    results.add_argument("--out", type=Path, required=True, help="Markdown file, e.g. docs/results/digits.md")
    results.add_argument("--title", default="fleetmerge results")
    results.add_argument(
        "--append",
        type=Path,
        action="append",
        default=[],
        help="Markdown file appended verbatim (repeatable)",
    )


def _add_evaluate_parser(sub: Any) -> None:
    evaluate = sub.add_parser(
        "evaluate",
        help="score a finished run's policies again with more evaluation episodes per task",
    )
    evaluate.add_argument("run_dirs", type=Path, nargs="+")
    evaluate.add_argument(
        "--policy",
        type=Path,
        help="score this saved policy directory (e.g. fleetmerge merge's) on the run's benchmark and "
        "seeds, instead of the run's own policies",
    )
    evaluate.add_argument(
        "--episodes", type=int, help="evaluation episodes per task (required but with --policy)"
    )
    evaluate.add_argument(
        "--first-episode",
        type=int,
        default=0,
        help="score episodes from this index of each seed's evaluation range (default 0: the run's own "
        "first episodes; e.g. 1000 for fresh ones no page has used, 500000 for validation episodes)",
    )
    evaluate.add_argument("--methods", type=csv_list, help="a subset of the run's methods (default: all)")
    evaluate.add_argument(
        "--seeds",
        type=seeds_list,
        help="a subset of the run's seeds, separated by commas (default: all), e.g. the seeds a figure "
        "was reported on",
    )
    evaluate.add_argument("--out", type=Path, help="also write a Markdown page, e.g. docs/results/x.md")
    evaluate.add_argument("--title", default="fleetmerge evaluation")
    evaluate.add_argument(
        "--jobs", type=int, default=1, help="seeds evaluated at once, each in its own process (default 1)"
    )
    add_cache_option(evaluate)


def command_report(args: argparse.Namespace) -> int:
    from fleetmerge.eval.report import format_table, regenerate_report, write_report
    from fleetmerge.runs.partial import partial_summary

    try:
        if (args.run_dir / "summary.json").exists():
            print(regenerate_report(args.run_dir))
            return 0
        summary = partial_summary(args.run_dir)  # an unfinished run: what it has finished
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"fleetmerge report: {err}") from None
    print(format_table(summary))
    print(f"\n{write_report(args.run_dir, summary, [])}")
    return 0


def command_results(args: argparse.Namespace) -> int:
    from fleetmerge.eval.report import plain_table
    from fleetmerge.eval.results import overview, write_results
    from fleetmerge.runs.partial import load_run

    command = "fleetmerge results " + " ".join(str(d) for d in args.run_dirs) + f" --out {args.out}"
    command += f" --title {shlex.quote(args.title)}"
    command += "".join(f" --append {a}" for a in args.append)
    try:
        runs = [load_run(run_dir) for run_dir in args.run_dirs]  # an unfinished one marked partial
        page = write_results(args.run_dirs, args.out, args.title, command, args.append, runs)
        header, rows = overview(runs)
    except FileNotFoundError as err:
        raise SystemExit(f"fleetmerge results: {err}") from None
    if rows:
        print(plain_table(header, rows))
    print(page)
    return 0


def command_evaluate(args: argparse.Namespace) -> int:
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.data.cache import default_cache
    from fleetmerge.eval.report import plain_table
    from fleetmerge.runs.processes import SeedProcessError
    from fleetmerge.runs.rescore import (
        AGAINST_OWN,
        HEADER,
        against_own,
        rescore_run,
        rows,
        write_page,
    )

    if args.policy is not None:
        return _score_policy(args)
    if args.episodes is None:
        raise SystemExit("fleetmerge evaluate: --episodes N (evaluation episodes per task) is required")
    # Later episodes on a page are compared with the run's own first ones at the same count (read
    # back, not scored, where the run itself evaluated that many: its evaluations are stored).
    firsts = [args.first_episode] + ([0] if args.first_episode and args.out is not None else [])
    results: dict[int, list[dict[str, Any]]] = {first: [] for first in firsts}
    try:
        for first in firsts:
            for run_dir in args.run_dirs:
                mine = " (its own episodes)" if first != args.first_episode else ""
                what = f"evaluate {run_dir.name}{mine}"
                bar, progress = progress_bar(what, unit="policy")
                with bar:
                    results[first].append(
                        rescore_run(
                            run_dir,
                            args.episodes,
                            cache_dir=args.cache or default_cache(),
                            make_benchmark=make_benchmark,
                            methods=args.methods,
                            progress=progress,
                            jobs=args.jobs,
                            first_episode=first,
                            seeds=args.seeds,
                        )
                    )
    except (FileNotFoundError, ValueError, SeedProcessError) as err:
        raise SystemExit(f"fleetmerge evaluate: {err}") from None
    later = results[args.first_episode]
    own = results.get(0, []) if args.first_episode else []
    print(plain_table(HEADER, [r for result in later for r in rows(result)]))
    if own:
        pairs = [r for a, b in zip(later, own, strict=True) for r in against_own(a, b)]
        print(plain_table(AGAINST_OWN, pairs))
    for run_dir, result in zip(args.run_dirs, later, strict=True):
        print(f"evaluations: {run_dir / 'evaluations' / result['file']}")
    if args.out is not None:
        command = "fleetmerge evaluate " + " ".join(str(d) for d in args.run_dirs)
        command += f" --episodes {args.episodes}"
        command += f" --first-episode {args.first_episode}" if args.first_episode else ""
        command += f" --methods {','.join(args.methods)}" if args.methods else ""
        command += f" --seeds {','.join(map(str, args.seeds))}" if args.seeds else ""
        command += f" --out {args.out} --title {shlex.quote(args.title)}"
        print(write_page(later, args.out, args.title, command, own))
    return 0


def _score_policy(args: argparse.Namespace) -> int:
    """``fleetmerge evaluate RUN --policy DIR``: a saved policy on the run's benchmark, seed by seed."""
    import numpy as np

    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.data.cache import default_cache
    from fleetmerge.eval.report import plain_table
    from fleetmerge.runs.rescore import score_policy

    table = []
    for run_dir in args.run_dirs:
        try:
            result = score_policy(run_dir, args.policy, cache_dir=args.cache or default_cache(),
                                  make_benchmark=make_benchmark, episodes=args.episodes,
                                  first_episode=args.first_episode)  # fmt: skip
        except (FileNotFoundError, ValueError) as err:
            raise SystemExit(f"fleetmerge evaluate: {err}") from None
        for seed, per_task in result["per_seed"].items():
            table.append([run_dir.name, str(seed), f"{float(np.mean(list(per_task.values()))):.3f}"])
        table.append([run_dir.name, "mean ± std", f"{result['score_mean']:.3f} ± {result['score_std']:.3f}"])
    print(f"policy {args.policy}")
    print(plain_table(["run", "seed", "score"], table))
    return 0


def command_combine(args: argparse.Namespace) -> int:
    from fleetmerge.eval.report import format_table
    from fleetmerge.runs.combine import combine_runs

    try:
        summary = combine_runs(args.run_dirs, args.out)
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"fleetmerge combine: {err}") from None
    print(format_table(summary))
    print(f"\nseeds {summary['seeds']}   report: {args.out / 'report.md'}", end="   ")
    print(f"summary: {args.out / 'summary.json'}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``fleetmerge``: an expected failure prints one line and exits 1 (its traceback with ``--debug``)."""
    words = list(argv if argv is not None else sys.argv[1:])
    debug = "--debug" in words
    words = [w for w in words if w != "--debug"]
    try:
        return _main(words)
    except SystemExit as stop:  # a command's own one-line refusal: --debug shows what caused it
        if debug and isinstance(stop.__context__, Exception):
            raise stop.__context__ from None
        raise
    except Exception as err:
        if debug or not expected_error(err):
            raise
        command = next((f" {w}" for w in words if not w.startswith("-")), "")
        print(f"fleetmerge{command}: {describe_error(err)}", file=sys.stderr)
        print("  (add --debug to see where it happened)", file=sys.stderr)
        return 1


def _main(words: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(words)
    if args.command is None:  # bare `fleetmerge`: what it can do, and the command that starts
        parser.print_help()
        print(
            "\nstart with: fleetmerge run   (the built-in default fleet; fleetmerge run --help for options)"
        )
        return 0
    args.argv = words
    logging.basicConfig(
        level=logging.INFO if getattr(args, "verbose", False) else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    if args.command != "run":  # run sets them once its configuration is accepted
        set_threads(args)
    if args.command == "flower":
        from fleetmerge.cli.flower import command_flower

        return command_flower(args)
    if args.command == "convert":
        from fleetmerge.cli.convert import command_convert

        return command_convert(args)
    if args.command == "merge":
        from fleetmerge.cli.merge import command_merge

        return command_merge(args)
    if args.command == "collect":
        from fleetmerge.cli.collect import command_collect
        from fleetmerge.data.cache import default_cache

        return command_collect(args, args.cache or default_cache())
    commands = {
        "run": command_run,
        "report": command_report,
        "results": command_results,
        "evaluate": command_evaluate,
        "combine": command_combine,
    }
    return commands[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
