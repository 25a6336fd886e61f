"""``fleetmerge run``: the banner, the run under its progress bar, the table; and the line that
resumes a run that was stopped."""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fleetmerge.cli.errors import describe_error
from fleetmerge.cli.jobs import resolve_jobs, set_threads
from fleetmerge.cli.options import config_from_args
from fleetmerge.cli.progress import run_bar
from fleetmerge.fleet.config import RL_BENCHMARKS, FleetConfig

if TYPE_CHECKING:
    from fleetmerge.fleet.benchmark import Benchmark

__all__ = ["banner", "command_run", "resume_command"]


def _expected_time(config: FleetConfig) -> list[str]:
    """The banner's line on how long the preset took where it was measured (none elsewhere)."""
    from fleetmerge.benchmarks.presets import MEASURED_MINUTES

    minutes = MEASURED_MINUTES.get((config.benchmark, config.preset))
    if minutes is None:
        return []
    return [
        f"  expected: about {minutes:g} min with the preset's own settings on a quiet 2-core machine "
        "(perf/main_job.py)"
    ]


def banner(config: FleetConfig, out: Path, *, resumed: bool = False, jobs: int = 1) -> str:
    """What a run is about to do, printed before any work: where it writes, what it runs."""
    tasks = config.options.get("tasks")
    fleet = f"{config.robots} robots" + (f" on {tasks}" if tasks else "")
    schedule = f"{config.rounds} rounds x {config.local_steps} local steps, fraction {config.fraction}"
    lines = [
        f"fleetmerge run: {config.benchmark} (preset {config.preset}), {fleet}",
        f"  seeds {', '.join(map(str, config.seeds))}; methods {', '.join(config.methods)}",
        f"  iterative merging: {schedule}, start {config.start}",
        *_expected_time(config),
        f"  {'resuming in' if resumed else 'writing to'} {out}"
        + (
            f"; {jobs} seeds at once"
            if jobs > 1
            else "; --jobs N runs N seeds at once" * (len(config.seeds) > 1)
        ),
    ]
    return "\n".join(lines)


def resume_command(argv: Sequence[str], out: Path) -> str:
    """The command that continues the run ``fleetmerge <argv>`` started in ``out``."""
    words = list(argv) or ["run"]
    if not any(w == "--out" or w.startswith("--out=") for w in words):
        words += ["--out", str(out)]
    if "--resume" not in words and "--extend" not in words:
        words.append("--resume")
    return "fleetmerge " + shlex.join(words)


def _interrupt_on_sigterm() -> None:
    """A scheduler's SIGTERM ends a run as Ctrl-C does: with the line that resumes it."""
    import signal
    import threading

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, interrupt)


def command_run(args: argparse.Namespace) -> int:
    """``fleetmerge run``: refuse what cannot run before anything starts, run, print the table."""
    config = config_from_args(args)  # before the heavy imports: a refused configuration answers at once
    set_threads(args)
    from fleetmerge.eval.report import format_table
    from fleetmerge.runs.rundir import run_finished

    out = args.out or Path("runs") / f"{config.benchmark}-{config.preset}-{time.strftime('%Y%m%d-%H%M%S')}"
    benchmark = _checked_benchmark(config, args)
    loggers = _checked_loggers(args)
    rl = benchmark is None
    jobs = 1 if rl else resolve_jobs(args.jobs, len(config.seeds), args.threads or 1)
    _interrupt_on_sigterm()
    resumed = bool(args.resume or args.extend)
    finished = args.resume and not args.extend and run_finished(out)  # run_fleet leaves it as it is
    if not finished:
        print(banner(config, out, resumed=resumed, jobs=jobs), file=sys.stderr)
    summary = _run(config, benchmark, out, args, jobs)
    if finished:  # said once run_fleet has found the run to be this configuration's
        print(
            f"fleetmerge run: {out} has finished; there is nothing to resume and nothing was changed "
            "(its table is below; --extend with more --rounds continues it)",
            file=sys.stderr,
        )
    print(format_table(summary))
    print(f"\nreport: {out / 'report.md'}   summary: {out / 'summary.json'}")
    if loggers:
        from fleetmerge.runs.logs import HINTS, write_logs

        for kind, folder in write_logs(out, loggers):
            print(f"logs: {folder}   ({HINTS[kind].format(folder=folder)})")
    return 0


def _checked_loggers(args: argparse.Namespace) -> list[str]:
    """``--log``'s loggers, each known and installed (refused before anything starts)."""
    kinds = [k.strip() for given in getattr(args, "log", []) for k in given.split(",") if k.strip()]
    if kinds:
        from fleetmerge.runs.logs import check_loggers

        try:
            check_loggers(kinds)
        except ValueError as err:
            raise SystemExit(f"fleetmerge run: {err}") from None
    return kinds


def _checked_benchmark(config: FleetConfig, args: argparse.Namespace) -> Benchmark | None:
    """The data benchmark ``config`` names (``None`` for online RL), once its options are accepted:
    what can be refused is refused before anything starts."""
    from fleetmerge.benchmarks.registry import local_benchmark, make_benchmark

    rl = config.benchmark in RL_BENCHMARKS  # online RL: robots learn from their own environments
    for flag, given in (("--jobs", args.jobs not in (None, 1)), ("--extend", args.extend)):
        if rl and given:
            raise SystemExit(f"fleetmerge run: {flag} is for the data benchmarks, not {config.benchmark}")
    try:
        if rl:
            from fleetmerge.fleet.rl.loop import check_config

            check_config(config)
            return None
        return local_benchmark(make_benchmark(config))
    except (ValueError, ImportError) as err:
        raise SystemExit(f"fleetmerge run: {err}") from None


def _run(
    config: FleetConfig, benchmark: Benchmark | None, out: Path, args: argparse.Namespace, jobs: int
) -> dict[str, Any]:
    """The run itself, under a progress bar; every expected failure ends in one line (and the command
    that resumes the run where it kept its work)."""
    from tqdm.contrib.logging import logging_redirect_tqdm

    from fleetmerge.data.cache import default_cache
    from fleetmerge.data.episodes import DatasetError
    from fleetmerge.runs.processes import SeedProcessError
    from fleetmerge.runs.run import RunDirError, run_fleet

    resume = resume_command(getattr(args, "argv", ["run"]), out)
    bar, progress = run_bar(config, out, bool(args.resume or args.extend))
    try:
        with logging_redirect_tqdm():  # a warning prints on its own line above the bar, not inside it
            if benchmark is None:
                from fleetmerge.runs.rl import run_rl_fleet

                return run_rl_fleet(config, out, resume=args.resume, progress=progress)
            cache = args.cache or default_cache()
            return run_fleet(config, benchmark, out, cache_dir=cache, resume=args.resume,
                             progress=progress, jobs=jobs, extend=args.extend)  # fmt: skip
    except (RunDirError, SeedProcessError, ValueError, ImportError) as err:
        raise SystemExit(f"fleetmerge run: {err}") from None
    except (OSError, DatasetError) as err:  # bad data, a full or read-only disk: what finished is kept
        bar.close()
        kept = f"\n  then continue with: {resume}" if (out / "config.json").exists() else ""
        raise SystemExit(f"fleetmerge run: {describe_error(err)}{kept}") from None
    except KeyboardInterrupt:
        bar.close()
        raise SystemExit(
            f"\nfleetmerge run: interrupted; every finished step is kept in {out}. Continue with:\n  {resume}"
        ) from None
    finally:
        bar.close()
