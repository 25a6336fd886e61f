"""Env steps per second of the online-RL fleet loop against the raw vectorised env rate.

    python perf/rl_throughput.py [--benchmark cartpole|metaworld-rl] [--updates 10] [--envs 8]

The learner settings are the benchmark's ``default`` preset (``fleetmerge.fleet.config.PRESETS``),
``--envs`` envs per robot. Prints one JSON object; every rate is env steps per wall second, and
``cpu`` beside it per CPU second of this process (less inflated by other load on a shared machine):

- ``raw_vector_env``: ``SyncVectorEnv`` of the robot's sub-envs stepped with random actions (no
  policy); ``raw_reference``: the same number of Gymnasium's ``CartPole-v1`` (``make_vec``) or of
  bare ``MetaWorldEnv`` (no replay wrapper, no vector env) stepped in a loop, for reference;
- ``acting``: collecting PPO rollouts with the recurrent actor-critic (burn-in, one forward per step);
- ``ppo_update`` / ``reinforce_update``: whole learner updates (collection plus gradient steps) —
  the rate a robot in the fleet loop learns at (REINFORCE: CartPole only);
- ``fleet_round``: one fleet round (``--robots`` robots on different variants, K updates each,
  FLEET-MERGE alignment on each robot and the server merge) in env steps per second of wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import gymnasium as gym
import torch

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.fleet.rl.agent import RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.family import EnvFamily
from fleetmerge.fleet.rl.learner import learner_step, make_learner
from fleetmerge.fleet.rl.registry import resolve_rl
from fleetmerge.fleet.rl.robot_env import RobotEnv, make_vector_env
from fleetmerge.fleet.rl.rollout import collect
from fleetmerge.fleet.server import merge_updates


def rate(steps: int | Callable[[], int], fn: Callable[[], object]) -> dict[str, float]:
    """Steps per wall and per CPU second of ``fn()``; ``steps`` may be counted after it ran."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    done = steps() if callable(steps) else steps
    return {"wall": done / wall, "cpu": done / max(cpu, 1e-9)}


def random_actions(space: gym.Space[Any], steps: int) -> list[Any]:
    space.seed(0)
    return [space.sample() for _ in range(steps)]


def raw_rate(envs: gym.vector.VectorEnv[Any, Any, Any], steps: int) -> dict[str, float]:
    envs.reset(seed=0)
    actions = random_actions(envs.action_space, steps)
    return rate(steps * envs.num_envs, lambda: [envs.step(a) for a in actions])


def reference_rate(benchmark: str, variant: RobotEnv, num_envs: int, steps: int, max_steps: int) -> dict:
    """Gymnasium's CartPole-v1, or bare Meta-World envs stepped one after another."""
    if benchmark == "cartpole":
        return raw_rate(gym.make_vec("CartPole-v1", num_envs=num_envs, vectorization_mode="sync"), steps)
    from fleetmerge.envs.metaworld import make_env

    envs = [
        make_env(variant.name, seed=i, task_id_onehot=False, max_steps=max_steps) for i in range(num_envs)
    ]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    actions = random_actions(envs[0].action_space, steps)

    def run() -> None:
        for a in actions:
            for env in envs:
                if env.step(a)[3]:
                    env.reset()

    return rate(steps * num_envs, run)


def learner_rate(family: EnvFamily, rl: RLConfig, variant: RobotEnv, updates: int) -> dict[str, float]:
    learner = make_learner(0, RecurrentActorCritic(family.agent_config(rl)), (variant,) * rl.num_envs, rl, 0)
    return rate(lambda: learner.runner.env_steps, lambda: [learner.update() for _ in range(updates)])


def fleet_round_rate(
    family: EnvFamily, rl: RLConfig, variants: list[RobotEnv], updates: int, align_steps: int
) -> dict[str, float]:
    agent = RecurrentActorCritic(family.agent_config(rl))
    spec, anchor = agent.permutation_spec(), agent.state_dict()
    learners = [
        make_learner(i, RecurrentActorCritic(family.agent_config(rl)), (v,) * rl.num_envs, rl, i)
        for i, v in enumerate(variants)
    ]
    from fleetmerge.merge import AlignConfig

    def one_round() -> None:
        ups = [
            learner_step(
                learner,
                spec,
                anchor,
                method="fleet_merge",
                updates=updates,
                align=AlignConfig(steps=align_steps),
                align_on_robot=True,
            )
            for learner in learners
        ]
        merge_updates("fleet_merge", spec, anchor, ups)

    return rate(lambda: sum(learner.runner.env_steps for learner in learners), one_round)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--benchmark", default="cartpole", choices=["cartpole", "metaworld-rl"])
    parser.add_argument("--updates", type=int, default=10)
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    preset = resolve_config(args.benchmark, "default", {})
    family, rl = resolve_rl(args.benchmark, {**preset.options, "num_envs": args.envs})
    variants = family.variants(args.robots, 0)
    agent = RecurrentActorCritic(family.agent_config(rl))
    learner = make_learner(0, agent, (variants[0],) * args.envs, rl, 0)
    raw_steps = 2000 if args.benchmark == "cartpole" else 300
    out: dict[str, Any] = {
        "benchmark": args.benchmark,
        "threads": args.threads,
        "load_average_1min": os.getloadavg()[0],
        "num_envs": args.envs,
        "rollout_steps": rl.rollout_steps,
        "variant": variants[0].name,
        "raw_vector_env": raw_rate(
            make_vector_env([variants[0]] * args.envs, rl.max_episode_steps), raw_steps
        ),
        "raw_reference": reference_rate(
            args.benchmark, variants[0], args.envs, raw_steps, rl.max_episode_steps
        ),
        "acting": rate(
            args.updates * rl.rollout_steps * args.envs,
            lambda: [
                collect(agent, learner.runner, rl.rollout_steps, torch.Generator())
                for _ in range(args.updates)
            ],
        ),
        "ppo_update": learner_rate(family, replace(rl, algo="ppo"), variants[0], args.updates),
    }
    if args.benchmark == "cartpole":
        out["reinforce_update"] = learner_rate(
            family, replace(rl, algo="reinforce"), variants[0], max(2, args.updates // 3)
        )
    out["fleet_round"] = fleet_round_rate(
        family, rl, variants, max(1, args.updates // 3), preset.round_align_steps
    )
    out["load_average_1min_after"] = os.getloadavg()[0]
    family.close()
    rounded = {
        k: {m: round(x, 1) for m, x in v.items()} if isinstance(v, dict) else v for k, v in out.items()
    }
    print(json.dumps(rounded, indent=2))


if __name__ == "__main__":
    main()
