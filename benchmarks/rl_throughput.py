"""Env steps per second of the online-RL fleet loop against the raw vectorised env rate.

    python benchmarks/rl_throughput.py [--updates 10] [--envs 8] [--threads 1]

Prints one JSON object:

- ``raw_vector_env``: ``SyncVectorEnv`` of masked-CartPole sub-envs stepped with random actions (no
  policy); ``raw_cartpole_v1``: Gymnasium's own ``CartPole-v1`` the same way, for reference;
- ``acting``: collecting PPO rollouts with the recurrent actor-critic (burn-in, one forward per step);
- ``ppo_update`` / ``reinforce_update``: whole learner updates (collection plus gradient steps) —
  the rate a robot in the fleet loop learns at;
- ``fleet_round``: one fleet round (3 robots, K updates each, FLEET-MERGE alignment on each robot
  and the server merge) in env steps per second of wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch

from fleetmerge.fleet.rl.agent import RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.envs import CartPoleVariant, make_vector_env
from fleetmerge.fleet.rl.learner import learner_step, make_learner
from fleetmerge.fleet.rl.rollout import collect
from fleetmerge.fleet.server import merge_updates
from fleetmerge.merge import AlignConfig


def rate(steps: int, fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return steps / (time.perf_counter() - start)


def raw_rate(envs: gym.vector.VectorEnv, steps: int) -> float:
    envs.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 2, size=(steps, envs.num_envs))
    return rate(steps * envs.num_envs, lambda: [envs.step(a) for a in actions])


def learner_rate(algo: str, updates: int, num_envs: int) -> float:
    config = RLConfig(algo=algo, num_envs=num_envs)  # type: ignore[arg-type]
    learner = make_learner(
        0, RecurrentActorCritic(config.agent_config()), (CartPoleVariant(),) * num_envs, config, 0
    )
    start = time.perf_counter()
    for _ in range(updates):
        learner.update()
    return learner.runner.env_steps / (time.perf_counter() - start)


def fleet_round_rate(updates: int, num_envs: int) -> float:
    config = RLConfig(num_envs=num_envs)
    agent = RecurrentActorCritic(config.agent_config())
    spec = agent.permutation_spec()
    anchor = agent.state_dict()
    variants = [CartPoleVariant(0.4, 0.1), CartPoleVariant(0.7, 0.2), CartPoleVariant(1.0, 0.3)]
    learners = [
        make_learner(i, RecurrentActorCritic(config.agent_config()), (v,) * num_envs, config, i)
        for i, v in enumerate(variants)
    ]
    start = time.perf_counter()
    ups = [
        learner_step(
            learner,
            spec,
            anchor,
            method="fleet_merge",
            updates=updates,
            align=AlignConfig(steps=30),
            align_on_robot=True,
        )
        for learner in learners
    ]
    merge_updates("fleet_merge", spec, anchor, ups)
    return len(learners) * updates * num_envs * config.rollout_steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--updates", type=int, default=10)
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    config = RLConfig(num_envs=args.envs)
    agent = RecurrentActorCritic(config.agent_config())
    learner = make_learner(0, agent, (CartPoleVariant(),) * args.envs, config, 0)
    acting_steps = args.updates * config.rollout_steps
    out = {
        "threads": args.threads,
        "load_average_1min": os.getloadavg()[0],
        "num_envs": args.envs,
        "raw_vector_env": raw_rate(make_vector_env([CartPoleVariant()] * args.envs), 2000),
        "raw_cartpole_v1": raw_rate(
            gym.make_vec("CartPole-v1", num_envs=args.envs, vectorization_mode="sync"), 2000
        ),
        "acting": rate(
            acting_steps * args.envs,
            lambda: [
                collect(agent, learner.runner, config.rollout_steps, torch.Generator())
                for _ in range(args.updates)
            ],
        ),
        "ppo_update": learner_rate("ppo", args.updates, args.envs),
        "reinforce_update": learner_rate("reinforce", max(2, args.updates // 3), args.envs),
        "fleet_round": fleet_round_rate(max(1, args.updates // 3), args.envs),
    }
    out["load_average_1min_after"] = os.getloadavg()[0]
    print(json.dumps({k: round(v, 1) if isinstance(v, float) else v for k, v in out.items()}, indent=2))


if __name__ == "__main__":
    main()
