"""Online fleet RL: robots learn by REINFORCE or recurrent PPO on their own CartPole variant and merge.

Needs the ``rl`` extra (``gymnasium``). ``fleetmerge run --benchmark cartpole`` runs it.
"""

from fleetmerge.fleet.config import RL_BENCHMARKS
from fleetmerge.fleet.rl.agent import AgentConfig, RecurrentActorCritic
from fleetmerge.fleet.rl.config import RLConfig
from fleetmerge.fleet.rl.envs import ENV_ID, CartPoleVariant, MaskedCartPoleEnv, draw_variants, register_envs
from fleetmerge.fleet.rl.learner import Learner, distillation_loss, evaluate, learner_step, make_learner
from fleetmerge.fleet.rl.loop import run_rl_fleet

__all__ = [
    "ENV_ID",
    "RL_BENCHMARKS",
    "AgentConfig",
    "CartPoleVariant",
    "Learner",
    "MaskedCartPoleEnv",
    "RLConfig",
    "RecurrentActorCritic",
    "distillation_loss",
    "draw_variants",
    "evaluate",
    "learner_step",
    "make_learner",
    "register_envs",
    "run_rl_fleet",
]
