"""Online fleet RL: robots learn by REINFORCE or recurrent PPO on their own env variant and merge.

Benchmarks (``fleetmerge.fleet.rl.family``): ``cartpole`` (masked CartPole, one pole per robot;
needs the ``rl`` extra, ``gymnasium``) and ``metaworld-rl`` (one Meta-World task per robot, continuous
actions; needs the ``metaworld`` extra, imported only when used: ``fleetmerge.fleet.rl.metaworld``).
``fleetmerge run --benchmark cartpole`` / ``--benchmark metaworld-rl`` runs them
(:func:`fleetmerge.runs.rl.run_rl_fleet`).
"""

from fleetmerge.fleet.config import RL_BENCHMARKS
from fleetmerge.fleet.rl.actions import ActionHead, Categorical, Gaussian
from fleetmerge.fleet.rl.agent import AgentConfig, RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.envs import ENV_ID, CartPoleVariant, MaskedCartPoleEnv, draw_variants, register_envs
from fleetmerge.fleet.rl.family import CartPoleFamily, EnvFamily, EvalScore
from fleetmerge.fleet.rl.learner import Learner, distillation_loss, evaluate, learner_step, make_learner
from fleetmerge.fleet.rl.registry import FAMILIES, resolve_rl
from fleetmerge.fleet.rl.robot_env import RobotEnv, SnapshotEnv, make_vector_env

__all__ = [
    "ENV_ID",
    "FAMILIES",
    "RL_BENCHMARKS",
    "ActionHead",
    "AgentConfig",
    "CartPoleFamily",
    "CartPoleVariant",
    "Categorical",
    "EnvFamily",
    "EvalScore",
    "Gaussian",
    "Learner",
    "MaskedCartPoleEnv",
    "RLConfig",
    "RecurrentActorCritic",
    "RobotEnv",
    "SnapshotEnv",
    "distillation_loss",
    "draw_variants",
    "evaluate",
    "learner_step",
    "make_learner",
    "make_vector_env",
    "register_envs",
    "resolve_rl",
]
