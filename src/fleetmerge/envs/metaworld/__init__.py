"""Meta-World v3 (MT10, MT50): environments, scripted-expert demonstrations, evaluation.

Importing this package needs no simulator; anything that does raises ``ImportError`` naming
``pip install -e '.[metaworld]'``. Modules: ``tasks`` (names, ``resolve_tasks``), ``seeds`` (the
demonstration / evaluation seed ranges), ``env`` (``make_env``, experts), ``gym_env`` (the
Gymnasium environment; importing it imports the simulator), ``evaluation`` (with ``remote``, its
worker processes) and ``collection`` (with ``chunks``, its worker side).
See ``docs/notes/metaworld.md``.
"""

from fleetmerge.envs.metaworld.collection import OBS_KEY, CollectStats, collect, demo_path
from fleetmerge.envs.metaworld.env import ExpertActor, expert_policy, make_env, obs_dim
from fleetmerge.envs.metaworld.evaluation import EvalResult, Evaluator, TaskScore, evaluate
from fleetmerge.envs.metaworld.seeds import demo_seed, eval_seed
from fleetmerge.envs.metaworld.tasks import (
    INSTALL_HINT,
    all_tasks,
    mt10_tasks,
    mt50_tasks,
    require_metaworld,
    resolve_tasks,
    task_index,
)

__all__ = [
    "INSTALL_HINT",
    "OBS_KEY",
    "CollectStats",
    "EvalResult",
    "Evaluator",
    "ExpertActor",
    "TaskScore",
    "all_tasks",
    "collect",
    "demo_path",
    "demo_seed",
    "eval_seed",
    "evaluate",
    "expert_policy",
    "make_env",
    "mt10_tasks",
    "mt50_tasks",
    "obs_dim",
    "require_metaworld",
    "resolve_tasks",
    "task_index",
]
