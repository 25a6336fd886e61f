"""Score a finished run's policies again with more evaluation episodes (``fleetmerge evaluate``).

A run evaluates few episodes per task to stay short (Meta-World's presets: 5), so a task's success
reads in steps of 0.2 and the count of tasks at success >= 0.5 moves by a few between seeds by
chance alone. This loads the final weights each method left in the run directory and evaluates
them again on the benchmark's fixed evaluation seeds. Episode ``e`` of a task always starts from the
same reset, so the first episodes are the run's own: scoring with the run's count reproduces its
numbers exactly (``tests/test_rescore.py``).

Each (seed, method) evaluation is stored as a record in the run's state
(``state/seed_<s>/<method>/eval_episodes_<n>.json``), so an interrupted re-scoring resumes and a
second call reads what the first computed; the summary goes to ``evaluations/episodes_<n>.json``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fleetmerge.eval.paired import POPULATION_STD, paired_difference, signed
from fleetmerge.eval.report import resume_hint
from fleetmerge.eval.results import SOLVED, page_header
from fleetmerge.fleet.benchmark import Benchmark
from fleetmerge.fleet.config import ITERATIVE_METHODS, RL_BENCHMARKS, FleetConfig
from fleetmerge.fleet.phases import Fleet, build_fleet
from fleetmerge.fleet.store import RunStore
from fleetmerge.policies.policy import write_json_atomic, write_text_atomic
from fleetmerge.runs.processes import run_seeds_in_processes, seed_progress
from fleetmerge.runs.run import read_run_config, resolve_device
from fleetmerge.symmetry.spec import Params

NOT_KEPT = {f"{m}+finetune": "the fine-tuned copies' weights are not kept" for m in ITERATIVE_METHODS}
"""Methods whose final weights a run does not store, and why (they are reported, not re-scored)."""


def final_policies(fleet: Fleet, method: str) -> list[tuple[Params, list[str]]]:
    """``(weights, tasks)`` to evaluate for ``method``: one policy on every task, or for ``local``
    each robot's own policy on the tasks it owns (as the run scored them)."""
    store, key = fleet.store, fleet.key
    if store.record(key(method, "result")) is None:
        raise ValueError(
            f"{method} of seed {fleet.seed} has not finished in {store.root.parent}: "
            f"{resume_hint(store.root.parent)}"
        )
    if method == "local":
        out = []
        for robot in fleet.robots:
            owned = [t for t in fleet.tasks if fleet.data.task_owner[t] == robot.robot]
            if owned:
                out.append((store.params(key("local", f"robot_{robot.robot}"), fleet.device), owned))
        return out
    if method in ITERATIVE_METHODS:
        last = f"round_{fleet.config.rounds - 1:04d}"
        return [(store.params(key(method, last), fleet.device), fleet.tasks)]
    return [(store.params(key(method, "result"), fleet.device), fleet.tasks)]  # one-shot merges, joint


def rescore_run(
    run_dir: Path,
    episodes: int,
    *,
    cache_dir: Path,
    make_benchmark: Callable[[FleetConfig], Benchmark],
    methods: Sequence[str] | None = None,
    progress: Callable[[str], None] | None = None,
    jobs: int = 1,
    first_episode: int = 0,
    seeds: Sequence[int] | None = None,
) -> dict[str, Any]:
    """Evaluate every finished method of every seed of ``run_dir`` (or of ``seeds``, a subset of the
    run's) with ``episodes`` per task;
    ``jobs > 1`` evaluates that many seeds at once, each in its own process (as ``run --jobs``).
    ``first_episode > 0`` scores episodes ``first_episode, ...`` of each seed's evaluation range
    instead of the first ones (fresh or validation episodes that no run has scored).

    Returns (and writes to ``run_dir/evaluations/<file>``, ``episodes_<n>.json`` or with the first
    episode and a subset of seeds in its name) per method: the score of each
    seed, their mean and std, the mean per task, and the tasks at success >= 0.5 on the mean and on
    each seed, beside the run's own score. The data comes from the cache as the run's did.
    """
    run_dir = Path(run_dir)
    config, summary, chosen, skipped = _checked(run_dir, episodes, first_episode, methods, jobs)
    run_seeds = list(config.seeds)
    if seeds is not None:
        config = replace(config, seeds=_subset(seeds, config.seeds, run_dir))
    run_episodes, benchmark = _rescoring_benchmark(config, make_benchmark, episodes, first_episode)
    device = resolve_device(config.device)
    emit = progress or (lambda _: None)
    stored_as = episodes_label(episodes, first_episode)
    work = partial(_evaluate_seed, methods=tuple(chosen), episodes=episodes, label=stored_as)
    if jobs > 1 and len(config.seeds) > 1:
        scores = run_seeds_in_processes(config, benchmark, run_dir, cache_dir, device, jobs, emit, work)
    else:
        scores = {}
        for seed in config.seeds:
            label = partial(_labelled, emit, seed)
            scores[seed] = work(config, benchmark, seed, run_dir, cache_dir, str(device), progress=label)
    per_seed = {m: [scores[seed][m] for seed in config.seeds] for m in chosen}
    at = [run_seeds.index(seed) for seed in config.seeds]  # where the run's own figures list them
    subset = "" if list(config.seeds) == run_seeds else "_seeds_" + "_".join(map(str, config.seeds))
    file = f"{stored_as}{subset}.json"
    result = {
        "run": run_dir.name,
        "benchmark": config.benchmark,
        "seeds": list(config.seeds),
        "episodes": episodes,
        "first_episode": first_episode,
        "run_episodes": run_episodes,
        "methods": {m: _summarise(per_seed[m], summary["methods"].get(m, {}), at) for m in chosen},
        "not_rescored": skipped,
        "file": file,
    }
    write_json_atomic(result, run_dir / "evaluations" / file)
    return result


def _subset(seeds: Sequence[int], run_seeds: Sequence[int], run_dir: Path) -> tuple[int, ...]:
    """``seeds`` as asked, refused unless they are distinct seeds of the run."""
    chosen = tuple(int(s) for s in seeds)
    if not chosen:
        raise ValueError("seeds: name at least one of the run's seeds, or leave the option out")
    if len(set(chosen)) != len(chosen):
        raise ValueError(f"seeds: {list(chosen)} names a seed twice")
    missing = sorted(set(chosen) - set(run_seeds))
    if missing:
        raise ValueError(f"{run_dir.name} did not run seeds {missing}; it ran seeds {list(run_seeds)}")
    return chosen


def _checked(
    run_dir: Path, episodes: int, first_episode: int, methods: Sequence[str] | None, jobs: int
) -> tuple[FleetConfig, dict[str, Any], list[str], dict[str, str]]:
    """What :func:`rescore_run` is asked, refused before anything is scored: the run's configuration
    and summary, the methods to score and those whose weights a run does not keep."""
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    if first_episode < 0:
        raise ValueError(f"the first episode must be >= 0, got {first_episode}")
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    config = read_run_config(run_dir)
    if config.benchmark in RL_BENCHMARKS:
        raise ValueError(
            f"{config.benchmark} is an online-RL run; fleetmerge evaluate scores behaviour-cloning runs"
        )
    summary_path = run_dir / "summary.json"
    if not summary_path.exists():
        raise ValueError(f"{run_dir} has not finished (no summary.json yet): {resume_hint(run_dir)}")
    summary = json.loads(summary_path.read_text())
    ran = list(summary["methods"])  # the configured methods and the fine-tuning they led to
    chosen = list(methods or ran)
    unknown = sorted(set(chosen) - set(ran))
    if unknown:
        raise ValueError(f"{run_dir.name} did not run {unknown}; it ran {ran}")
    skipped = {m: NOT_KEPT[m] for m in chosen if m in NOT_KEPT}
    return config, summary, [m for m in chosen if m not in skipped], skipped


def _rescoring_benchmark(
    config: FleetConfig, make_benchmark: Callable[[FleetConfig], Benchmark], episodes: int, first_episode: int
) -> tuple[int, Benchmark]:
    """The run's own evaluation episodes per task, and its benchmark scoring ``episodes`` from
    ``first_episode`` on; a benchmark with a fixed test set (or no episode offset) is refused."""
    base = make_benchmark(config)
    if not hasattr(base, "eval_episodes"):
        raise ValueError(
            f"{config.benchmark} scores a fixed test set, not episodes: there is nothing to evaluate again"
        )
    options = {**dict(config.options), "eval_episodes": episodes}
    if first_episode:
        if not hasattr(base, "eval_first"):
            raise ValueError(f"{config.benchmark} cannot score other episodes (no eval_first option)")
        options["eval_first"] = first_episode
    return int(base.eval_episodes), make_benchmark(replace(config, options=options))


def score_policy(
    run_dir: Path,
    policy_dir: Path,
    *,
    cache_dir: Path,
    make_benchmark: Callable[[FleetConfig], Benchmark],
    episodes: int | None = None,
    first_episode: int = 0,
) -> dict[str, Any]:
    """A saved policy (``fleetmerge merge``'s, or any ``policies/`` directory) scored on the benchmark
    of the run in ``run_dir``, seed by seed (each seed's data and evaluation episodes): ``{"per_seed":
    {seed: {task: score}}, "score_mean", "score_std"}``. ``episodes`` / ``first_episode`` score other
    evaluation episodes, as :func:`rescore_run` does."""
    from fleetmerge.policies import load_policy
    from fleetmerge.runs.rundir import read_run_config

    config = read_run_config(run_dir)
    if episodes is None:
        benchmark = make_benchmark(config)
    else:
        _, benchmark = _rescoring_benchmark(config, make_benchmark, episodes, first_episode)
    policy = load_policy(policy_dir)
    wanted = benchmark.policy_config()
    if (policy.config.obs_dim, policy.config.action_dim) != (wanted.obs_dim, wanted.action_dim):
        raise ValueError(
            f"{policy_dir} reads {policy.config.obs_dim} observation features and writes "
            f"{policy.config.action_dim} actions; {run_dir}'s benchmark has {wanted.obs_dim} and "
            f"{wanted.action_dim}: score it on a run of its own benchmark"
        )
    per_seed = {}
    for seed in config.seeds:
        data = benchmark.prepare(cache_dir, seed)
        per_seed[seed] = benchmark.evaluate(policy, sorted(data.task_owner), data)
    means = [float(np.mean(list(s.values()))) for s in per_seed.values()]
    return {"per_seed": per_seed, "score_mean": float(np.mean(means)), "score_std": float(np.std(means))}


def episodes_label(episodes: int, first_episode: int = 0) -> str:
    """The name a re-scoring is stored under: ``episodes_<n>``, or ``episodes_<n>_from_<first>``."""
    return f"episodes_{episodes}" + (f"_from_{first_episode}" if first_episode else "")


def _evaluate_seed(
    config: FleetConfig,
    benchmark: Benchmark,
    seed: int,
    run_dir: Path,
    cache_dir: Path,
    device: str,
    *,
    methods: Sequence[str],
    episodes: int,
    label: str = "",
    progress: Callable[[str], None] | None = None,
) -> dict[str, dict[str, float]]:
    """Per task scores of ``methods`` of one seed, each computed once and stored (in this process, or
    in a seed process of :func:`~fleetmerge.runs.processes.run_seeds_in_processes`)."""
    store = RunStore(run_dir)
    fleet = build_fleet(
        config, benchmark, seed, cache_dir=cache_dir, store=store, device=torch.device(device)
    )
    emit = progress or seed_progress(seed)
    out = {}
    for method in methods:
        name = fleet.key(method, f"eval_{label or episodes_label(episodes)}")
        out[method] = store.computed(name, partial(_evaluate, fleet, method, episodes))["per_task"]
        emit(method)
    return out


def _labelled(progress: Callable[[str], None], seed: int, label: str) -> None:
    progress(f"seed {seed}: {label}")  # as a seed process's labels read (seed_progress)


def _evaluate(fleet: Fleet, method: str, episodes: int) -> dict[str, Any]:
    per_task: dict[str, float] = {}
    for params, tasks in final_policies(fleet, method):
        per_task.update(fleet.evaluate(params, tasks))
    return {"method": method, "episodes": episodes, "per_task": per_task}


def _summarise(seeds: list[dict[str, float]], original: dict[str, Any], at: Sequence[int]) -> dict[str, Any]:
    """``seeds``' scores beside the run's own, read at positions ``at`` of the run's seeds."""
    scores = [float(np.mean(list(s.values()))) for s in seeds]
    theirs = original.get("per_seed")
    if theirs is not None:
        theirs = [theirs[i] for i in at]
    tasks = sorted(seeds[0])
    mean = {t: float(np.mean([s[t] for s in seeds])) for t in tasks}
    return {
        "per_seed": scores,
        "score_mean": float(np.mean(scores)),
        "score_std": float(np.std(scores)),
        "per_task": mean,
        "solved_on_mean": sum(v >= SOLVED for v in mean.values()),
        "solved_per_seed": [sum(v >= SOLVED for v in s.values()) for s in seeds],
        "tasks": len(tasks),
        "run_score_mean": original.get("score_mean") if theirs is None else float(np.mean(theirs)),
        "run_per_seed": theirs,
    }


HEADER = [
    "run",
    "method",
    "score (mean ± std)",
    "per seed",
    f"tasks >= {SOLVED} (mean; per seed)",
    "the run's score",
]


def rows(result: dict[str, Any]) -> list[list[str]]:
    """One row per method of a :func:`rescore_run` result."""
    out = []
    for method, m in result["methods"].items():
        solved = f"{m['solved_on_mean']} / {m['tasks']}; " + ", ".join(map(str, m["solved_per_seed"]))
        run = (
            "–"
            if m["run_score_mean"] is None
            else f"{m['run_score_mean']:.3f} ({result['run_episodes']} ep.)"
        )
        out.append(
            [
                result["run"],
                method,
                f"{m['score_mean']:.3f} ± {m['score_std']:.3f}",
                ", ".join(f"{s:.3f}" for s in m["per_seed"]),
                solved,
                run,
            ]
        )
    return out


AGAINST_OWN = [
    "run",
    "method",
    "the run's episodes",
    "later episodes",
    "later − the run's, 95 % CI",
    f"tasks >= {SOLVED}, the run's (mean; per seed)",
    "later (mean; per seed)",
    "later − the run's, tasks per seed, 95 % CI",
]


def _interval(a: Sequence[float], b: Sequence[float], fmt: Callable[[float], str] = signed) -> str:
    """``a − b`` paired seed by seed: its mean and 95 % t interval (one seed: the mean alone)."""
    d = paired_difference(a, b)
    return fmt(d.mean) if d.n < 2 else f"{fmt(d.mean)} [{fmt(d.low)}, {fmt(d.high)}]"


def against_own(later: dict[str, Any], own: dict[str, Any]) -> list[list[str]]:
    """Rows comparing a re-scoring on later episodes (``first_episode > 0``) with the same count of the
    run's own first episodes, per method both hold: each score, their difference paired over seeds
    (Student-t on the sample std), and the tasks at success >= 0.5 on each."""
    if later["seeds"] != own["seeds"] or later["episodes"] != own["episodes"]:
        raise ValueError(
            f"{later['run']}: the two scorings need the same seeds and episode count, got seeds "
            f"{later['seeds']} / {own['seeds']} and {later['episodes']} / {own['episodes']} episodes"
        )
    out = []
    for method, m in later["methods"].items():
        if method not in own["methods"]:
            continue
        o = own["methods"][method]
        out.append(
            [
                later["run"],
                method,
                f"{o['score_mean']:.3f} ± {o['score_std']:.3f}",
                f"{m['score_mean']:.3f} ± {m['score_std']:.3f}",
                _interval(m["per_seed"], o["per_seed"]),
                f"{o['solved_on_mean']} / {o['tasks']}; " + ", ".join(map(str, o["solved_per_seed"])),
                f"{m['solved_on_mean']} / {m['tasks']}; " + ", ".join(map(str, m["solved_per_seed"])),
                _interval(m["solved_per_seed"], o["solved_per_seed"], lambda v: f"{v:+.1f}"),
            ]
        )
    return out


def _read_on(result: dict[str, Any]) -> str:
    """Which of the run's own episodes its figures were read on, beside a re-scoring of its first N."""
    read = result.get("run_episodes")
    if read is None or read >= result["episodes"]:
        return "the ones its figures were read on"
    return f"of which the run's own figures read the first {read}"


def write_page(
    results: Sequence[dict[str, Any]],
    out: Path,
    title: str,
    command: str,
    own: Sequence[dict[str, Any]] = (),
) -> Path:
    """A ``docs/results`` page: the table of every run, then each run's per-task means. ``own``: the
    same runs scored on their own first episodes (same count), compared with ``results`` on later ones."""
    from fleetmerge.eval.report import markdown_table

    lines = page_header(title, command)
    lines += [f"{POPULATION_STD}.", ""]
    lines += [markdown_table(HEADER, [r for result in results for r in rows(result)]), ""]
    if own:
        first = results[0].get("first_episode", 0)
        paired = [r for a, b in zip(results, own, strict=True) for r in against_own(a, b)]
        lines += [
            "## Later episodes against the run's own",
            "",
            f"The same final weights scored on the run's own first {results[0]['episodes']} episodes "
            f"per task (episodes 0 to {results[0]['episodes'] - 1}, {_read_on(results[0])}) and on "
            f"episodes from {first} (none of which any page had scored); the differences "
            "are later − the run's, paired seed by seed, with the sample std (ddof = 1) and a 95 % "
            "Student-t interval (a single seed has none).",
            "",
            markdown_table(AGAINST_OWN, paired),
            "",
        ]
    theirs = {r["run"]: r for r in own}
    for result in results:
        lines += [f"## `{result['run']}`: {result['episodes']} evaluation episodes per task", ""]
        first = result.get("first_episode", 0)
        where = (
            f"episodes {first} to {first + result['episodes'] - 1} of each seed's evaluation range; "
            if first
            else ""
        )
        lines += [
            f"Seeds {result['seeds']}; {where}the run itself evaluated {result['run_episodes']} per task.",
            "",
        ]
        methods = list(result["methods"])
        if not methods:
            continue
        tasks = sorted(result["methods"][methods[0]]["per_task"])
        columns = [(m, result["methods"][m]["per_task"]) for m in methods]
        if result["run"] in theirs:  # each method's score on the run's own episodes beside it
            mine = theirs[result["run"]]["methods"]
            beside = {m: [(f"{m}, the run's", mine[m]["per_task"])] for m in methods if m in mine}
            columns = [c for m, v in columns for c in [(m, v), *beside.get(m, [])]]
        body = [[t, *(f"{v[t]:.2f}" for _, v in columns)] for t in tasks]
        lines += [markdown_table(["task", *(name for name, _ in columns)], body), ""]
        for method, why in result["not_rescored"].items():
            lines += [f"{method}: not evaluated again ({why}).", ""]
    write_text_atomic("\n".join(lines), out)
    return out
