"""The options of a fleet run on the command line (``run``, ``flower simulate``, ``flower app``) and
the configuration they resolve to."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import Any

from fleetmerge.benchmarks.presets import PRESETS, resolve_config
from fleetmerge.cli.compress_options import add_compress_options, with_compression
from fleetmerge.cli.own_data import add_own_data_options, own_data
from fleetmerge.cli.server_options import add_server_options, with_optimisers
from fleetmerge.fleet.config import KNOWN_METHODS, RL_BENCHMARKS, FleetConfig


def add_cache_option(parser: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    """``--cache``: where datasets live (read by every command that needs data; ``default_cache``)."""
    parser.add_argument(
        "--cache",
        type=Path,
        default=None,
        help="dataset cache (default: $FLEETMERGE_CACHE or ~/.cache/fleetmerge)",
    )


def csv_list(text: str) -> tuple[str, ...]:
    """``a,b, c`` -> ``("a", "b", "c")`` (empty items dropped)."""
    return tuple(x.strip() for x in text.split(",") if x.strip())


def seeds_list(text: str) -> tuple[int, ...]:
    """``--seeds``: always a list (``7`` is seed 7; ``0,4,7`` three seeds)."""
    try:
        return tuple(int(x) for x in csv_list(text))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--seeds takes seeds separated by commas, e.g. 0,1,2; got {text!r}"
        ) from None


def _count(text: str) -> int:
    try:
        count = int(text)
    except ValueError:
        count = 0
    if count < 1:
        raise argparse.ArgumentTypeError(f"--num-seeds takes a count of at least 1, got {text!r}")
    return count


def _option(text: str) -> tuple[str, Any]:
    key, _, value = text.partition("=")
    if not value:
        raise argparse.ArgumentTypeError(f"--option needs KEY=VALUE, got {text!r}")
    for cast in (int, float):
        try:
            return key, cast(value)
        except ValueError:
            pass
    return key, None if value == "none" else value


def _preset_help() -> str:
    listed = "; ".join(f"{name}: {', '.join(presets)}" for name, presets in PRESETS.items())
    return f"the benchmark's budgets (default: default). {listed}"


def add_fleet_options(parser: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """The options of a fleet run (shared by ``run`` and ``flower simulate``), in ``--help`` groups.

    Returns the last group, "output and machine", where ``run`` adds ``--jobs``.
    """
    _what_to_run(parser.add_argument_group("what to run"))
    _rounds_of_merging(parser.add_argument_group("rounds of merging"))
    _training(parser.add_argument_group("training"))
    _alignment(parser.add_argument_group("FLEET-MERGE alignment"))
    add_server_options(parser.add_argument_group("server optimiser"))
    add_compress_options(parser.add_argument_group("compression"))
    out = parser.add_argument_group("output and machine")
    _output_and_machine(out)
    return out


def _what_to_run(what: argparse._ArgumentGroup) -> None:
    """Benchmark, preset, methods, tasks, robots, seeds, benchmark options."""
    what.add_argument(
        "--benchmark", default="digits", help=f"one of {sorted(PRESETS)} (default: %(default)s)"
    )
    what.add_argument("--preset", default="default", help=_preset_help())
    what.add_argument(
        "--methods", type=csv_list, help=f"comma-separated subset of {', '.join(KNOWN_METHODS)}"
    )
    what.add_argument(
        "--tasks",
        help="the benchmark's tasks: metaworld mt10, mt50 or names a,b,... (one robot per task unless "
        "--robots says otherwise); the same as --option tasks=...",
    )
    add_own_data_options(what)
    what.add_argument("--robots", type=int, help="robots in the fleet (the preset's)")
    seeds = what.add_mutually_exclusive_group()
    seeds.add_argument(
        "--seeds", type=seeds_list, help="the seeds, separated by commas: 0,4,7 (7 alone is seed 7)"
    )
    seeds.add_argument("--num-seeds", type=_count, help="seeds 0 to N-1 (--num-seeds 3 = --seeds 0,1,2)")
    what.add_argument(
        "--option",
        type=_option,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a benchmark option, repeatable (e.g. episodes=50, hidden=128, onehot=1; an unknown key "
        "lists the valid ones)",
    )


def _rounds_of_merging(rounds: argparse._ArgumentGroup) -> None:
    """How iterative merging runs: rounds, local steps, fraction, start, evaluation, fine-tuning."""
    rounds.add_argument("--rounds", type=int, help="merges in iterative merging (the preset's)")
    rounds.add_argument("--local-steps", type=int, help="each robot's training steps between merges")
    rounds.add_argument(
        "--fraction", type=float, help="fraction of the robots that train in each round (0, 1]"
    )
    rounds.add_argument(
        "--start",
        choices=["shared", "independent"],
        help="iterative merging starts every robot from one global initialisation (shared, default) or "
        "each from its own, as robots that trained apart joining a fleet (independent; docs/fleet.md)",
    )
    rounds.add_argument(
        "--eval-every", type=int, help="evaluate the global policy every N rounds, and at the end"
    )
    rounds.add_argument(
        "--barrier-points",
        type=int,
        help="points on the linear path between two robots' local policies for the loss and score "
        "barriers (default: the preset's; 0: no barriers, which on a simulated fleet saves scoring "
        "episodes at every point)",
    )
    rounds.add_argument(
        "--finetune-steps",
        type=int,
        help="after the last merge, each robot fine-tunes the merged policy this many steps on its own "
        "data (fleet_merge+finetune; default 0: off)",
    )
    rounds.add_argument(
        "--rounds-after-merge",
        type=int,
        metavar="R",
        help="after each one-shot merge, R rounds of FedAvg from it, --local-steps each "
        "(oneshot_<merger>+fedavg<R>; default 0: off)",
    )


def _training(train: argparse._ArgumentGroup) -> None:
    """Behaviour-cloning training of every phase, and the robots' optimiser in the rounds."""
    train.add_argument(
        "--lr",
        type=float,
        help="learning rate of local, one-shot and joint training, and of the rounds unless --client-lr",
    )
    train.add_argument("--batch-size", type=int, help="windows per gradient step, every phase (the preset's)")
    train.add_argument(
        "--joint-steps",
        type=int,
        help="joint training's steps (default: the fleet's total, robots x rounds x local steps)",
    )
    train.add_argument(
        "--client-opt", choices=["adamw", "sgd"], help="robots' optimiser in merging rounds (default adamw)"
    )
    train.add_argument("--client-lr", type=float, help="robots' learning rate in merging rounds")


def _alignment(align: argparse._ArgumentGroup) -> None:
    """FLEET-MERGE's alignment: steps, start and objective."""
    align.add_argument(
        "--align-steps",
        type=int,
        help="alignment steps per robot in one-shot merging (the preset's align.steps)",
    )
    align.add_argument(
        "--round-align-steps",
        type=int,
        help="alignment steps per robot in each round of iterative merging "
        "(default: the preset's, 25 unless it says otherwise)",
    )
    align.add_argument(
        "--align-init",
        choices=("identity", "weight_matching"),
        help="where the first alignment of a model starts: the identity (the paper's, the "
        "default) or the weight-matching permutation, refined by the data objective",
    )
    align.add_argument(
        "--align-objective",
        choices=("data", "weights"),
        help="the alignment objective: each robot's loss on its own data, on the robot "
        "(data, the default), or the weight distance to the anchor, data-free on the server (weights)",
    )
    align.add_argument(
        "--round-anchor",
        choices=("broadcast", "fresh"),
        help="with --align-objective weights: align each round's updates to the model the robots "
        "started from (broadcast, the default) or each to the mean of the round's others (fresh)",
    )
    align.add_argument(
        "--no-align-skip",
        action="store_true",
        help="run the soft alignment even where weight matching found the identity (the full path; "
        "by default such a robot keeps the identity without it: docs/merging.md)",
    )
    align.add_argument(
        "--no-guard",
        action="store_true",
        help="keep the hard projection of the soft permutation as it is (no comparison with the "
        "identity and the start)",
    )
    align.add_argument(
        "--match-margin",
        type=float,
        help="activation matching and RegMean: a layer's units keep their order unless matching them "
        "raises its mean activation correlation by at least this (default 0: always match)",
    )
    align.add_argument(
        "--soft-merge",
        action="store_true",
        help="average the soft-permuted models instead of their hard projections (the paper's "
        "ablation; not function-preserving)",
    )


def _output_and_machine(out: argparse._ArgumentGroup) -> None:
    """Run directory, cache, resume, device and threads."""
    out.add_argument("--out", type=Path, help="run directory (default: runs/<benchmark>-<preset>-<time>)")
    add_cache_option(out)
    out.add_argument("--resume", action="store_true", help="continue an interrupted run in --out")
    out.add_argument(
        "--device", choices=["auto", "cpu", "cuda"], help="where torch runs (default auto: CUDA when present)"
    )
    out.add_argument(
        "--grouped-robots",
        action="store_true",
        help="train the robots of a round (and the local policies) as one batched computation: the "
        "same training up to floating-point rounding, faster for many small robots (in process "
        "only; docs/fleet.md, 'Grouped training')",
    )
    out.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (default 1: small recurrent policies run fastest so; docs/fleet.md)",
    )
    out.add_argument(
        "-v", "--verbose", action="store_true", help="log at INFO level (default: warnings only)"
    )
    out.add_argument(
        "--log",
        action="append",
        default=[],
        metavar="LOGGER",
        help="also write the run's records for an experiment logger when it ends: tensorboard "
        "(into <out>/tensorboard; needs the tensorboard package) or wandb (offline, into <out>/wandb; "
        "needs the wandb package)",
    )


def _align_on_robot(objective: str | None) -> bool | None:
    """``--align-objective``: ``data`` aligns on the robots, ``weights`` on the server (None: the preset)."""
    return None if objective is None else objective == "data"


def config_from_args(args: argparse.Namespace) -> FleetConfig:
    overrides = {
        "methods": args.methods,
        "robots": args.robots,
        "rounds": args.rounds,
        "local_steps": args.local_steps,
        "fraction": args.fraction,
        "start": args.start,
        "seeds": args.seeds or (tuple(range(args.num_seeds)) if getattr(args, "num_seeds", None) else None),
        "finetune_steps": args.finetune_steps,
        "rounds_after_merge": getattr(args, "rounds_after_merge", None),
        "joint_steps": getattr(args, "joint_steps", None),
        "eval_every": getattr(args, "eval_every", None),
        "barrier_points": getattr(args, "barrier_points", None),
        "round_align_steps": getattr(args, "round_align_steps", None),
        "align_on_robot": _align_on_robot(getattr(args, "align_objective", None)),
        "device": args.device,
        "options": dict(args.option),
    }
    try:
        if getattr(args, "tasks", None):
            if args.benchmark not in ("metaworld", "metaworld-rl", "tools"):
                raise ValueError(
                    f"--tasks names Meta-World or FLEET-TOOLS tasks, and {args.benchmark} has none: add "
                    "--benchmark metaworld (or tools); fleetmerge run's default fleet is digits"
                )
            overrides["options"]["tasks"] = args.tasks
            if args.robots is None and args.benchmark == "metaworld":
                from fleetmerge.envs.metaworld import resolve_tasks

                overrides["robots"] = len(resolve_tasks(args.tasks))
        own_data(args, overrides["options"])
        config = resolve_config(args.benchmark, args.preset, overrides)
        if getattr(args, "align_steps", None) is not None:
            config = replace(config, align=replace(config.align, steps=args.align_steps))
        if getattr(args, "align_init", None) is not None:
            config = replace(config, align=replace(config.align, init=args.align_init))
        config = _with_alignment_switches(config, args)
        train = {"lr": getattr(args, "lr", None), "batch_size": getattr(args, "batch_size", None)}
        if any(v is not None for v in train.values()):
            if config.benchmark in RL_BENCHMARKS:
                raise ValueError(
                    "--lr and --batch-size set behaviour-cloning training; RL robots take the RL "
                    "options (--option lr=...)"
                )
            config = replace(
                config, train=replace(config.train, **{k: v for k, v in train.items() if v is not None})
            )
        return with_optimisers(with_compression(config, args), args)
    except ValueError as err:
        raise SystemExit(f"fleetmerge run: {err}") from None


def _with_alignment_switches(config: FleetConfig, args: argparse.Namespace) -> FleetConfig:
    """``config`` with ``--round-anchor``, ``--no-align-skip``, ``--no-guard``, ``--soft-merge`` and
    ``--match-margin``."""
    switches = {
        "skip_matched": False if getattr(args, "no_align_skip", False) else None,
        "guard": False if getattr(args, "no_guard", False) else None,
        "hard": False if getattr(args, "soft_merge", False) else None,
        "match_margin": getattr(args, "match_margin", None),
    }
    given: dict[str, Any] = {k: v for k, v in switches.items() if v is not None}
    if given:
        config = replace(config, align=replace(config.align, **given))
    if getattr(args, "round_anchor", None) is not None:
        config = replace(config, round_anchor=args.round_anchor)
    if getattr(args, "aggregate", None) is not None:
        config = replace(config, aggregate=args.aggregate)
    if getattr(args, "no_screen", False):
        config = replace(config, screen=False)
    if getattr(args, "update_bound", None) is not None:
        config = replace(config, update_bound=args.update_bound)
    if getattr(args, "direction_screen", False):
        config = replace(config, direction_screen=True)
    if getattr(args, "direction_memory", None) is not None:
        config = replace(config, direction_memory=args.direction_memory)
    if getattr(args, "direction_rule", None) is not None:
        config = replace(config, direction_rule=args.direction_rule)
    if getattr(args, "grouped_robots", False):
        config = replace(config, grouped_robots=True)
    return config
