"""Meta-World throughput: raw environment, evaluation with a recurrent actor, demonstration collection.

Measures, on the tasks given (MT10 by default):

- ``raw``: Meta-World's own environment (``MetaWorldEnv.raw``) stepped with uniform random actions
  in 500-step episodes, resets included; one process.
- ``wrapper``: the same through ``MetaWorldEnv`` (float32 cast, action clipping).
- ``eval`` (and ``eval_2_workers``, half the environments in a worker process): ``Evaluator.run``
  with a randomly initialised recurrent actor whose actions are uniform noise plus its own output,
  so the simulator sees the same kind of actions as in ``raw``; ``stop_on_success=False`` so every
  episode runs 500 steps as in ``raw``. ``eval/raw`` is the issue's target (>= 0.8). With
  ``--episodes`` > 1 waves run task by task (``Evaluator.jobs``; ``--max-envs 1`` for episode by
  episode). ``--actor``:

  - ``policy`` (default): a ``RecurrentPolicy`` with the Meta-World fleet's architecture
    (``MetaWorldFleet.policy_config``: MLP encoder 256, LSTM of ``--hidden`` units (default 128),
    head 256; ``--encoder`` / ``--head`` change the widths) through ``policy.actor()``, which is
    what evaluation uses: on the CPU the pure-numpy ``NumpyPolicyActor``;
  - ``policy-torch``: the same policy through the torch adapter (``policy.actor("torch")``, one
    torch forward per step: what ``policy.actor()`` was before the numpy path);
  - ``torch-lstm``: a bare torch LSTM (default 64 units) and linear head, one thread (the earlier
    default, kept for comparison with older numbers);
  - ``numpy-rnn``: a numpy tanh-RNN (default 64 units), the cheapest recurrent actor, to show the
    loop's own cost.
- ``sync`` / ``async``: the same actor through Gymnasium's ``SyncVectorEnv`` (one env per task) and
  ``AsyncVectorEnv`` (2 worker processes, 2 tasks) against our loop on the same envs, to back the
  choice of an in-process loop.
- ``collect``: ``collect`` with the scripted experts and ``--workers`` processes: steps per CPU
  second and per wall second per worker (the issue's target: >= 1000 per core), and the
  expert's success rate per task.
- ``build``: building one ``MetaWorldEnv`` per task, and (``--mt50-build``) Meta-World's ``MT50``
  benchmark object.

Rates are reported per wall second and per CPU second of the measuring process (CPU time is not
inflated by other load on a shared machine). Run from the repository root::

    python perf/metaworld_throughput.py --tasks mt10 --out /tmp/mw_throughput.json
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
import torch

from fleetmerge.benchmarks.metaworld import MetaWorldFleet
from fleetmerge.envs.metaworld import Evaluator, collect, make_env, obs_dim, resolve_tasks
from fleetmerge.envs.metaworld.gym_env import MetaWorldEnv
from fleetmerge.policies import Normalizer, PolicyConfig, RecurrentCore, RecurrentPolicy

EPISODE_STEPS = 500


@dataclass(frozen=True)
class Rate:
    """Steps over wall and CPU seconds."""

    steps: int
    wall: float
    cpu: float

    @property
    def per_wall_second(self) -> float:
        return self.steps / self.wall

    @property
    def per_cpu_second(self) -> float:
        return self.steps / self.cpu

    def as_dict(self) -> dict[str, float]:
        return {
            "steps": self.steps,
            "steps_per_s": self.per_wall_second,
            "steps_per_cpu_s": self.per_cpu_second,
        }


def timed(fn: Callable[[], int]) -> Rate:
    """Run ``fn`` (which returns the steps it took) under both clocks."""
    wall, cpu = time.perf_counter(), time.process_time()
    steps = fn()
    return Rate(steps, time.perf_counter() - wall, time.process_time() - cpu)


class RandomLSTMActor:
    """A random LSTM policy, batched: its cost is a real recurrent policy's, its actions random noise."""

    def __init__(self, in_dim: int, hidden: int, seed: int) -> None:
        torch.manual_seed(seed)
        self.core = torch.nn.LSTM(in_dim, hidden, batch_first=True)
        self.head = torch.nn.Linear(hidden, 4)
        self.rng = np.random.default_rng(seed)

    def initial_state(self, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        zeros = torch.zeros(1, batch_size, self.core.hidden_size)
        return zeros, zeros.clone()

    def act(self, obs: np.ndarray, state: Any) -> tuple[np.ndarray, Any]:
        with torch.inference_mode():
            out, state = self.core(torch.from_numpy(obs).unsqueeze(1), state)
            policy = torch.tanh(self.head(out[:, 0])).numpy()
        noise = self.rng.uniform(-1.0, 1.0, size=policy.shape).astype(np.float32)
        return np.clip(noise + 0.1 * policy, -1.0, 1.0), state


class RandomRNNActor:
    """A random numpy tanh-RNN: the cheapest recurrent actor, to show the loop's own cost."""

    def __init__(self, in_dim: int, hidden: int, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.w_in = rng.normal(0, in_dim**-0.5, (in_dim, hidden)).astype(np.float32)
        self.w_h = rng.normal(0, hidden**-0.5, (hidden, hidden)).astype(np.float32)
        self.w_out = rng.normal(0, hidden**-0.5, (hidden, 4)).astype(np.float32)
        self.rng = rng

    def initial_state(self, batch_size: int) -> np.ndarray:
        return np.zeros((batch_size, self.w_h.shape[0]), dtype=np.float32)

    def act(self, obs: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        state = np.tanh(obs @ self.w_in + state @ self.w_h)
        noise = self.rng.uniform(-1.0, 1.0, size=(obs.shape[0], 4)).astype(np.float32)
        return np.clip(noise + 0.1 * np.tanh(state @ self.w_out), -1.0, 1.0), state


class RandomPolicyActor:
    """A randomly initialised ``RecurrentPolicy`` (identity normalisers) behind ``policy.actor(backend)``:
    its cost is a real policy's; actions are uniform noise plus a tenth of its squashed output."""

    def __init__(self, config: PolicyConfig, seed: int, backend: Literal["auto", "torch"]) -> None:
        torch.manual_seed(seed)
        policy = RecurrentPolicy(
            RecurrentCore(config), Normalizer.identity(config.obs_dim), Normalizer.identity(config.action_dim)
        )
        self.actor = policy.actor(backend)
        self.rng = np.random.default_rng(seed)

    def initial_state(self, batch_size: int) -> Any:
        return self.actor.initial_state(batch_size)

    def act(self, obs: np.ndarray, state: Any) -> tuple[np.ndarray, Any]:
        policy, state = self.actor.act(obs, state)
        noise = self.rng.uniform(-1.0, 1.0, size=policy.shape).astype(np.float32)
        return np.clip(noise + 0.1 * np.tanh(policy), -1.0, 1.0), state


Actor = RandomLSTMActor | RandomRNNActor | RandomPolicyActor
ACTORS = ("policy", "policy-torch", "torch-lstm", "numpy-rnn")


def default_hidden(kind: str) -> int:
    """The Meta-World fleet's LSTM width for the policy actors; 64 for the bare ones (older numbers)."""
    return MetaWorldFleet.hidden if kind.startswith("policy") else 64


def widths(text: str) -> tuple[int, ...]:
    """``"256,256"`` -> ``(256, 256)``; ``""`` -> ``()``."""
    return tuple(int(w) for w in text.split(",") if w.strip())


def policy_config(args: argparse.Namespace) -> PolicyConfig:
    """The Meta-World fleet's policy (one-hot observations) with ``--hidden``, ``--encoder``, ``--head``."""
    config = MetaWorldFleet(hidden=args.hidden, onehot=True).policy_config()
    encoder = config.encoder if args.encoder is None else widths(args.encoder)
    head = config.head if args.head is None else widths(args.head)
    return replace(config, encoder=encoder, head=head)


def make_actor(args: argparse.Namespace) -> Actor:
    if args.actor in ("policy", "policy-torch"):
        backend: Literal["auto", "torch"] = "auto" if args.actor == "policy" else "torch"
        return RandomPolicyActor(policy_config(args), seed=0, backend=backend)
    cls = RandomLSTMActor if args.actor == "torch-lstm" else RandomRNNActor
    return cls(obs_dim(task_id_onehot=True), args.hidden, seed=0)


def describe_actor(args: argparse.Namespace) -> dict[str, Any]:
    """The actor's name, the class that computes it (``NumpyPolicyActor`` for ``policy`` on the CPU)
    and, for the policy actors, the architecture."""
    actor = make_actor(args)
    if not isinstance(actor, RandomPolicyActor):
        return {"actor": f"{args.actor}-{args.hidden}", "actor_class": type(actor).__name__}
    config = policy_config(args)
    arch = {"encoder": config.encoder, "core": config.core, "hidden": config.hidden, "head": config.head}
    return {"actor": f"{args.actor}-{args.hidden}", "actor_class": type(actor.actor).__name__, "policy": arch}


def bench_raw(envs: Sequence[MetaWorldEnv], episodes: int, *, wrapped: bool, interleaved: bool) -> Rate:
    """Uniform random actions, 500-step episodes; one env after the other, or round-robin."""
    actions = np.random.default_rng(0).uniform(-1, 1, size=(EPISODE_STEPS, 4)).astype(np.float32)
    targets = [env if wrapped else env.raw for env in envs]

    def reset(env: MetaWorldEnv, seed: int) -> None:
        if wrapped:
            env.reset(seed=seed)
        else:
            env.raw.seed(seed)
            env.raw.reset()

    def run() -> int:
        for episode in range(episodes):
            if interleaved:
                for env in envs:
                    reset(env, episode)
                for action in actions:
                    for target in targets:
                        target.step(action)
            else:
                for env, target in zip(envs, targets, strict=True):
                    reset(env, episode)
                    for action in actions:
                        target.step(action)
        return len(envs) * episodes * EPISODE_STEPS

    return timed(run)


def bench_eval(evaluator: Evaluator, actor: Actor, episodes: int, seed: int) -> Rate:
    """``Evaluator.run`` only: the evaluator's environments and workers exist already."""
    return timed(lambda: evaluator.run(actor, episodes_per_task=episodes, seed=seed).env_steps)


def bench_gym_vector(tasks: list[str], episodes: int, args: argparse.Namespace, mode: str) -> Rate:
    import gymnasium as gym

    factories = [lambda t=t: make_env(t, seed=0, task_id_onehot=True) for t in tasks]
    vector_cls = gym.vector.AsyncVectorEnv if mode == "async" else gym.vector.SyncVectorEnv
    envs = vector_cls(factories)
    actor = make_actor(args)

    def run() -> int:
        obs, _ = envs.reset(seed=0)
        state: Any = actor.initial_state(len(tasks))
        for _ in range(episodes * EPISODE_STEPS):
            action, state = actor.act(obs, state)
            obs, *_ = envs.step(action)
        return len(tasks) * episodes * EPISODE_STEPS

    try:
        return timed(run)
    finally:
        envs.close()


def bench_collect(tasks: list[str], episodes: int, workers: int) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as out:
        wall = time.perf_counter()
        stats = collect(tasks, episodes=episodes, out_dir=out, seed=0, task_id_onehot=False, workers=workers)
        wall = time.perf_counter() - wall
    steps = sum(s.new_steps for s in stats.values())
    per_task = {
        task: {
            "expert_success": s.expert_success_rate,
            "attempts": s.attempts,
            "mean_steps": s.new_steps / max(s.attempts, 1),
            "steps_per_cpu_s": s.steps_per_cpu_second,
            "steps_per_s_per_worker": s.steps_per_second,
        }
        for task, s in stats.items()
    }
    cpu = sum(s.worker_cpu_seconds for s in stats.values())
    worker_wall = sum(s.worker_seconds for s in stats.values())
    return {
        "workers": workers,
        "episodes_per_task": episodes,
        "steps": steps,
        "wall_s": wall,
        "steps_per_s_total": steps / wall,
        "steps_per_cpu_s_per_core": steps / cpu,
        "steps_per_s_per_worker": steps / worker_wall,
        "per_task": per_task,
    }


def bench_build(tasks: list[str], mt50_object: bool) -> dict[str, float]:
    start = time.perf_counter()
    envs = [make_env(task, seed=0, task_id_onehot=True) for task in tasks]
    out = {"build_envs_s": time.perf_counter() - start, "num_envs": float(len(envs))}
    for env in envs:
        env.close()
    if mt50_object:
        import metaworld

        start = time.perf_counter()
        metaworld.MT50(seed=0)
        out["metaworld_MT50_object_s"] = time.perf_counter() - start
    return out


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", default="mt10", help="mt10, mt50 or a,b,c (default mt10)")
    parser.add_argument("--episodes", type=int, default=1, help="500-step episodes per task for raw/eval")
    parser.add_argument("--actor", choices=ACTORS, default="policy", help="see above (default policy)")
    parser.add_argument(
        "--hidden", type=int, default=None, help="recurrent units (default 128 for policy*, else 64)"
    )
    parser.add_argument(
        "--encoder", default=None, help="policy* encoder widths, e.g. 256 or '' (default: the fleet's)"
    )
    parser.add_argument("--head", default=None, help="policy* head widths (default: the fleet's)")
    parser.add_argument("--num-envs", type=int, default=10, help="evaluation wave size")
    parser.add_argument(
        "--max-envs",
        type=int,
        default=128,
        help="Evaluator.max_envs: waves run task by task while tasks x min(episodes, num-envs) fit "
        "(1: episode by episode, the order before)",
    )
    parser.add_argument("--reps", type=int, default=3, help="alternated repetitions of raw / eval")
    parser.add_argument("--collect-tasks", default=None, help="tasks to collect (default: --tasks)")
    parser.add_argument("--collect-episodes", type=int, default=10, help="demos per task (0 skips)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--skip", default="", help="sections to skip: raw,eval,vector,collect,build")
    parser.add_argument("--mt50-build", action="store_true", help="also time metaworld.MT50() (~30 s)")
    parser.add_argument("--out", default=None, help="write the results as JSON here")
    args = parser.parse_args(argv)
    if args.hidden is None:
        args.hidden = default_hidden(args.actor)
    torch.set_num_threads(1)
    tasks = resolve_tasks(args.tasks)
    skip = set(filter(None, args.skip.split(",")))
    results: dict[str, Any] = {
        "tasks": tasks,
        **describe_actor(args),
        "torch_threads": 1,
        "loadavg_before": os.getloadavg(),
    }
    if not skip & {"raw", "eval"}:
        results |= measure_eval(tasks, args)
    if "vector" not in skip:
        results["vector"] = measure_vector(tasks, args)
    if "collect" not in skip and args.collect_episodes > 0:
        collect_tasks = resolve_tasks(args.collect_tasks or args.tasks)
        results["collect"] = bench_collect(collect_tasks, args.collect_episodes, args.workers)
    if "build" not in skip:
        results["build"] = bench_build(tasks, args.mt50_build)
    results["loadavg_after"] = os.getloadavg()
    print(json.dumps(results, indent=2))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)
    return results


def measure_eval(tasks: list[str], args: argparse.Namespace) -> dict[str, Any]:
    """Raw and evaluation rates, alternated ``--reps`` times so that drifting load hits all alike.

    Reported: the median rate of each variant and the median of the per-repetition ratios.
    """
    envs = [make_env(task, seed=0, task_id_onehot=True) for task in tasks]
    actor = make_actor(args)
    settings: dict[str, Any] = {
        "task_id_onehot": True,
        "num_envs": args.num_envs,
        "stop_on_success": False,
        "max_envs": args.max_envs,
    }
    evaluators = {  # variant name -> the evaluator it times
        "eval": Evaluator(tasks, **settings),
        "eval_2_workers": Evaluator(tasks, workers=2, **settings),
    }
    if args.episodes > 1:  # the same evaluation with waves episode by episode, for the pair
        evaluators["eval_by_episode"] = Evaluator(tasks, **{**settings, "max_envs": 1})
    for evaluator in evaluators.values():
        evaluator.run(actor, episodes_per_task=args.episodes, seed=0)  # builds every environment
    variants: dict[str, Callable[[int], Rate]] = {
        "raw": lambda _: bench_raw(envs, args.episodes, wrapped=False, interleaved=False),
        "raw_interleaved": lambda _: bench_raw(envs, args.episodes, wrapped=False, interleaved=True),
        "wrapper_interleaved": lambda _: bench_raw(envs, args.episodes, wrapped=True, interleaved=True),
    }

    def timing(evaluator: Evaluator) -> Callable[[int], Rate]:
        return lambda rep: bench_eval(evaluator, actor, args.episodes, seed=1 + rep)

    variants.update({name: timing(evaluator) for name, evaluator in evaluators.items()})
    runs: dict[str, list[Rate]] = {name: [] for name in variants}
    for rep in range(args.reps):
        for name, run in variants.items():
            runs[name].append(run(rep))
    for evaluator in evaluators.values():
        evaluator.close()
    for env in envs:
        env.close()
    return summarise(runs)


def summarise(runs: dict[str, list[Rate]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, rates in runs.items():
        out[name] = {
            "steps_per_s": float(np.median([r.per_wall_second for r in rates])),
            "steps_per_cpu_s": float(np.median([r.per_cpu_second for r in rates])),
        }

    def ratio(num: str, den: str, clock: str) -> float:
        pairs = zip(runs[num], runs[den], strict=True)
        attr = "per_cpu_second" if clock == "cpu" else "per_wall_second"
        return float(np.median([getattr(a, attr) / getattr(b, attr) for a, b in pairs]))

    out["ratios"] = {
        "eval/raw (cpu)": ratio("eval", "raw", "cpu"),
        "eval/raw (wall)": ratio("eval", "raw", "wall"),
        "eval/raw_interleaved (cpu)": ratio("eval", "raw_interleaved", "cpu"),
        "eval/raw_interleaved (wall)": ratio("eval", "raw_interleaved", "wall"),
        "eval_2_workers/raw (wall)": ratio("eval_2_workers", "raw", "wall"),
        "raw_interleaved/raw (cpu)": ratio("raw_interleaved", "raw", "cpu"),
    }
    if "eval_by_episode" in runs:  # measured only with --episodes > 1
        out["ratios"]["eval_by_episode/raw (cpu)"] = ratio("eval_by_episode", "raw", "cpu")
    return out


def measure_vector(tasks: list[str], args: argparse.Namespace) -> dict[str, Any]:
    """Gymnasium's vector envs against our loop with the same actor and tasks."""
    pair = tasks[:2]
    actor = make_actor(args)
    settings: dict[str, Any] = {"task_id_onehot": True, "stop_on_success": False}
    out: dict[str, Any] = {"sync_vector_env": bench_gym_vector(tasks, args.episodes, args, "sync").as_dict()}
    with Evaluator(tasks, num_envs=len(tasks), **settings) as evaluator:
        evaluator.run(actor, episodes_per_task=1, seed=0)
        out["ours_same_envs"] = bench_eval(evaluator, actor, args.episodes, seed=1).as_dict()
    out["async_vector_env_2proc"] = bench_gym_vector(pair, args.episodes, args, "async").as_dict()
    with Evaluator(pair, num_envs=2, **settings) as evaluator:
        evaluator.run(actor, episodes_per_task=1, seed=0)
        out["ours_same_2_envs"] = bench_eval(evaluator, actor, args.episodes, seed=1).as_dict()
    out["note"] = f"async: 2 processes on {pair}; its CPU time is the parent's only, compare wall rates"
    return out


if __name__ == "__main__":
    main()
