"""``fleetmerge collect``: expert demonstrations into the dataset cache that fleet runs read.

    fleetmerge collect --benchmark tools --task wrench --tool-instance 0,1,2 --episodes 20 --workers 2
    fleetmerge collect --benchmark metaworld --tasks mt10 --episodes 50 --workers 2

Files land where the fleet benchmark looks for them (``ToolsFleet.prepare`` /
``MetaWorldFleet.prepare`` under ``--cache``), so a later ``fleetmerge run`` reuses them instead of
collecting; a second ``collect`` resumes an interrupted one.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any


def _ints(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def add_collect_parser(sub: Any) -> None:
    from fleetmerge.cli.options import add_cache_option

    collect = sub.add_parser("collect", help="collect expert demonstrations into the dataset cache")
    collect.add_argument("--benchmark", required=True, choices=["tools", "metaworld"])
    collect.add_argument(
        "--task",
        "--tasks",
        dest="tasks",
        required=True,
        help="tools: hammer, spatula, knife, wrench (comma-separated) or all; metaworld: mt10, mt50 or a,b,c",
    )
    collect.add_argument(
        "--tool-instance", default="all", help="tools: instances 0-4, comma-separated, or all"
    )
    collect.add_argument("--episodes", type=int, required=True, help="successful demonstrations per file")
    collect.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    collect.add_argument("--seed", type=_ints, default=(0,), help="base seed(s), e.g. 0 or 0,1,2 (default 0)")
    collect.add_argument("--point-cloud", choices=["sampled", "rendered"], default="sampled", help="tools")
    collect.add_argument("--points", type=int, default=512, help="tools: points per cloud (default 512)")
    collect.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="tools: noise on the executed actions, a fraction of the action limits, the expert's "
        "actions recorded (DART; default 0: clean)",
    )
    collect.add_argument("--onehot", action="store_true", help="metaworld: append the one-hot task id")
    collect.add_argument("--max-steps", type=int, default=500, help="metaworld: episode horizon")
    collect.add_argument("--out", type=Path, help="directory of the files (default: the benchmark's cache)")
    add_cache_option(collect)


def command_collect(args: argparse.Namespace, cache: Path) -> int:
    from fleetmerge.data import DatasetError

    if args.episodes < 1 or args.workers < 1:
        raise SystemExit("fleetmerge collect: --episodes and --workers must be >= 1")
    if args.action_noise and args.benchmark != "tools":
        raise SystemExit("fleetmerge collect: --action-noise is only for --benchmark tools")
    try:
        for seed in args.seed:
            if args.benchmark == "tools":
                _collect_tools(args, cache, seed)
            else:
                _collect_metaworld(args, cache, seed)
    except (ImportError, ValueError, DatasetError) as err:
        raise SystemExit(f"fleetmerge collect: {err}") from None
    return 0


def _collect_tools(args: argparse.Namespace, cache: Path, seed: int) -> None:
    from fleetmerge.benchmarks.tools import demo_dir, resolve_pairs, task_name
    from fleetmerge.envs.tools.demos import collect_demos, collection_progress, demo_path

    out = args.out or demo_dir(cache, args.point_cloud, args.points, seed, args.action_noise)
    for task, k in resolve_pairs(args.tasks, args.tool_instance):  # every pair is checked before any runs
        start = time.perf_counter()
        with collection_progress(
            demo_path(out, task, k), args.episodes, f"{task_name(task, k)} seed {seed}"
        ) as tick:
            stats = collect_demos(
                task,
                k,
                episodes=args.episodes,
                out_dir=out,
                seed=seed,
                workers=args.workers,
                point_cloud=args.point_cloud,
                num_points=args.points,
                action_noise=args.action_noise,
                on_attempt=tick,
            )
        wall = time.perf_counter() - start
        rate = f"{stats.new_episodes / wall * 60:.1f} demos/min" if stats.new_episodes else "nothing new"
        print(
            f"{task_name(task, k)} seed {seed}: {stats.episodes} episodes (+{stats.new_episodes}), "
            f"expert success {stats.expert_success_rate:.2f} over {stats.attempts} attempts"
            f"{f' under action noise {args.action_noise:g}' if args.action_noise else ''}, "
            f"discarded {stats.discarded or '{}'}; {rate} ({args.workers} workers) -> {stats.path}"
        )
        if not stats.complete:
            raise SystemExit(
                f"fleetmerge collect: {task_name(task, k)} stopped short of {args.episodes} episodes"
            )


def _collect_metaworld(args: argparse.Namespace, cache: Path, seed: int) -> None:
    from fleetmerge.benchmarks.metaworld import demo_dir
    from fleetmerge.envs.metaworld import collect, require_metaworld

    require_metaworld()
    out = args.out or demo_dir(cache, args.onehot, seed)
    start = time.perf_counter()
    stats = collect(
        args.tasks,
        episodes=args.episodes,
        out_dir=out,
        seed=seed,
        task_id_onehot=args.onehot,
        workers=args.workers,
        max_steps=args.max_steps,
    )
    wall = time.perf_counter() - start
    for task, s in stats.items():
        print(
            f"{task} seed {seed}: {s.episodes} episodes (+{s.new_episodes}), expert success "
            f"{s.expert_success_rate:.2f} over {s.attempts} attempts -> {s.path}"
        )
    new = sum(s.new_episodes for s in stats.values())
    print(f"{new} new episodes in {wall:.0f} s" + (f" ({new / wall * 60:.1f} demos/min)" if new else ""))
    short = [t for t, s in stats.items() if not s.complete]
    if short:
        raise SystemExit(
            f"fleetmerge collect: the expert stopped short of {args.episodes} episodes on {short}"
        )
