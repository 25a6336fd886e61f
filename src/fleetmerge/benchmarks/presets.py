"""Every benchmark's presets (named budgets: ``smoke``, ``default``, ``mt10``, ...) and
:func:`resolve_config`, which turns a benchmark, a preset and the command line's overrides into a
:class:`fleetmerge.fleet.config.FleetConfig`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

from fleetmerge.fleet.config import FleetConfig, TrainConfig
from fleetmerge.merge.settings import AlignConfig

_TOOLS_DEFAULT: Mapping[str, Any] = {
    "robots": 5,
    "rounds": 5,
    "local_steps": 60,
    "seeds": (0, 1, 2),
    "barrier_points": 3,
    "eval_every": 5,
    "align": AlignConfig(steps=50),
    "round_align_steps": 15,
    "train": TrainConfig(batch_size=32),
    "options": {"tasks": "wrench", "tools": "all", "episodes": 20, "eval_episodes": 5, "max_steps": 160},
}
"""FLEET-TOOLS ``default`` preset, which ``large`` scales up."""

_TOOLS_LARGE: Mapping[str, Any] = {
    **_TOOLS_DEFAULT,
    "rounds": 10,
    "local_steps": 120,
    "eval_every": 10,
    "options": {**_TOOLS_DEFAULT["options"], "episodes": 80, "eval_episodes": 10, "workers": 2},
}
"""FLEET-TOOLS ``large`` preset: the default's fleet with four times the demonstrations and steps."""

PRESETS: Mapping[str, Mapping[str, Mapping[str, Any]]] = {
    "metaworld": {
        "smoke": {
            "robots": 2,
            "rounds": 2,
            "local_steps": 20,
            "seeds": (0,),
            "align": AlignConfig(steps=10),
            "options": {"tasks": "reach,drawer-close", "episodes": 4, "eval_episodes": 2, "hidden": 64},
        },
        # five tasks, one robot each, 3 seeds (until 2026-12-22 what `fleetmerge run` ran with no
        # arguments; docs/notes/metaworld.md has its measured time, docs/main-job.md why it no longer is)
        "default": {
            "robots": 5,
            "rounds": 5,
            "local_steps": 100,
            "seeds": (0, 1, 2),
            "barrier_points": 5,  # score barriers run the policy in closed loop at every point
            "options": {
                "tasks": "reach,push,pick-place,door-open,drawer-open",
                "episodes": 20,
                "eval_episodes": 3,
                "hidden": 64,
            },
        },
        # all of MT10 at a budget where merging every 50 local steps pays (docs/notes/metaworld.md:
        # at 1000 steps per robot, merging every 50 or 25 steps scored 4x merging every 100)
        "mt10": {
            "robots": 10,
            "rounds": 40,
            "local_steps": 50,
            "seeds": (0, 1, 2),
            "barrier_points": 5,
            "options": {"tasks": "mt10", "episodes": 20, "eval_episodes": 10, "hidden": 64},
        },
        # all of MT50, one robot per task, the mt10 budget per robot; evaluated every 10 rounds
        "mt50": {
            "robots": 50,
            "rounds": 40,
            "local_steps": 50,
            "seeds": (0, 1, 2),
            "barrier_points": 3,
            "eval_every": 10,
            "options": {"tasks": "mt50", "episodes": 20, "eval_episodes": 5, "hidden": 64},
        },
    },
    # your own demonstrations (--data): the robots are the files, counted by resolve_config
    "hdf5": {
        "smoke": {"rounds": 2, "local_steps": 20, "seeds": (0,), "align": AlignConfig(steps=10)},
        "default": {"rounds": 10, "local_steps": 50, "seeds": (0, 1, 2), "eval_every": 5},
    },
    "tools": {
        # one task, two tools, a handful of demonstrations: the whole run (collection included)
        # takes a few minutes on one CPU core (docs/notes/tools.md)
        "smoke": {
            "robots": 2,
            "rounds": 2,
            "local_steps": 20,
            "seeds": (0,),
            "barrier_points": 3,
            "align": AlignConfig(steps=10),
            "round_align_steps": 5,
            "train": TrainConfig(batch_size=16),
            "options": {
                "tasks": "wrench",
                "tools": "0,1",
                "episodes": 4,
                "eval_episodes": 2,
                "points": 64,
                "encoder": "32,32",
                "hidden": 64,
                "max_steps": 150,
            },
        },
        # wrench over all five tool instances (the paper's headline task)
        "default": _TOOLS_DEFAULT,
        # more clean demonstrations were the first lever that helped closed-loop success
        # (docs/notes/tools.md)
        "large": _TOOLS_LARGE,
        # the large preset on DART demonstrations (the env executes the expert's actions plus a
        # correlated noise of 0.3 action limits) with 256 points per cloud, at 1.5-2x the large
        # preset's time per method (docs/notes/tools.md, "Demonstrations with injected noise")
        "dart": {**_TOOLS_LARGE, "options": {**_TOOLS_LARGE["options"], "action_noise": 0.3, "points": 256}},
        # every task over every tool: 20 robots (hours on a CPU; more demonstrations per robot)
        "tasks": {
            "robots": 20,
            "rounds": 10,
            "local_steps": 100,
            "fraction": 0.5,
            "seeds": (0, 1, 2),
            "barrier_points": 5,
            "train": TrainConfig(batch_size=32),
            "options": {"tasks": "all", "tools": "all", "episodes": 30, "eval_episodes": 10, "workers": 2},
        },
    },
    "digits": {
        "smoke": {"robots": 3, "rounds": 3, "local_steps": 20, "seeds": (0,), "align": AlignConfig(steps=20)},
        # what `fleetmerge run` runs with no arguments (docs/main-job.md): MEASURED_MINUTES has its time
        "default": {"robots": 5, "rounds": 10, "local_steps": 40, "seeds": (0, 1, 2)},
        "paper": {
            "robots": 10,
            "rounds": 40,
            "local_steps": 100,
            "seeds": (0, 1, 2, 3, 4),
            "align": AlignConfig(steps=100),
            "finetune_steps": 200,
        },
    },
    "linear": {
        "smoke": {
            "robots": 3,
            "rounds": 3,
            "local_steps": 20,
            "seeds": (0,),
            "align": AlignConfig(steps=20),
            "options": {"episodes": 32, "eval_episodes": 16},
        },
        "default": {"robots": 4, "rounds": 10, "local_steps": 50, "seeds": (0, 1, 2)},
        "paper": {
            "robots": 10,
            "rounds": 40,
            "local_steps": 100,
            "seeds": (0, 1, 2, 3, 4),
            "align": AlignConfig(steps=100),
            "finetune_steps": 200,
            "options": {"episodes": 128},
        },
    },
    "cartpole": {
        "smoke": {
            "methods": ("local", "fedavg", "fleet_merge", "oneshot_fleet_merge"),
            "robots": 2,
            "rounds": 2,
            "local_steps": 2,
            "seeds": (0,),
            "eval_every": 1,
            "align": AlignConfig(steps=5),
            "round_align_steps": 5,
            "options": {"num_envs": 4, "rollout_steps": 32, "eval_episodes": 2, "align_episodes": 2},
        },
        "default": {
            "methods": ("local", "fedavg", "fleet_merge", "oneshot_fedavg", "oneshot_fleet_merge"),
            "robots": 4,
            "rounds": 8,
            "local_steps": 5,
            "seeds": (0, 1, 2),
            "eval_every": 2,
            "align": AlignConfig(steps=30),
            "round_align_steps": 30,
        },
        "paper": {
            "methods": (
                "local",
                "fedavg",
                "git_rebasin",
                "fleet_merge",
                "oneshot_fedavg",
                "oneshot_fleet_merge",
                "joint",
            ),
            "robots": 8,
            "rounds": 40,
            "local_steps": 5,
            "seeds": (0, 1, 2, 3, 4),
            "eval_every": 5,
            "align": AlignConfig(steps=50),
            "round_align_steps": 50,
        },
    },
    # online RL on Meta-World: one robot per task, recurrent PPO with a Gaussian head (docs/rl.md)
    "metaworld-rl": {
        "smoke": {
            "methods": ("local", "fedavg", "fleet_merge"),
            "robots": 2,
            "rounds": 2,
            "local_steps": 1,
            "seeds": (0,),
            "eval_every": 1,
            "align": AlignConfig(steps=3),
            "round_align_steps": 3,
            "options": {
                "tasks": "reach,button-press",
                "num_envs": 2,
                "rollout_steps": 25,
                "max_episode_steps": 40,
                "hidden": 16,
                "eval_episodes": 2,
                "align_episodes": 2,
                "align_window": 25,
                "reward_scale": 0.1,
                "bootstrap_truncation": True,
                "ent_coef": 0.0,
            },
        },
        "default": {
            "methods": ("local", "fedavg", "fleet_merge"),
            "robots": 4,
            "rounds": 8,
            "local_steps": 5,
            "seeds": (0, 1, 2),
            "eval_every": 2,
            "align": AlignConfig(steps=30),
            "round_align_steps": 30,
            "options": {
                "tasks": "reach,button-press,drawer-close,window-open",
                "num_envs": 8,
                "rollout_steps": 100,
                "max_episode_steps": 200,
                "hidden": 64,
                "lr": 1e-3,
                "minibatches": 4,
                "eval_episodes": 10,
                "align_window": 100,
                "reward_scale": 0.1,
                "bootstrap_truncation": True,
                "ent_coef": 0.0,
            },
        },
    },
}


MEASURED_MINUTES: Mapping[tuple[str, str], float] = {("digits", "default"): 5.7}
"""Wall minutes of a preset run with its own settings on a quiet 2-core machine (AMD EPYC, fresh
cache, ``--jobs auto``), measured by ``python perf/main_job.py`` (docs/main-job.md); the banner
quotes it. Re-measure when a preset's budget changes."""


def resolve_config(benchmark: str, preset: str, overrides: Mapping[str, Any]) -> FleetConfig:
    """The preset's values for ``benchmark``, then ``overrides`` (``None`` values are ignored)."""
    if benchmark not in PRESETS:
        raise ValueError(f"unknown benchmark {benchmark!r}; choose one of {sorted(PRESETS)}")
    if preset not in PRESETS[benchmark]:
        raise ValueError(
            f"unknown preset {preset!r} for {benchmark}; choose one of {sorted(PRESETS[benchmark])}"
        )
    base = FleetConfig(benchmark=benchmark, preset=preset)
    values = {**PRESETS[benchmark][preset], **{k: v for k, v in overrides.items() if v is not None}}
    options = {**dict(PRESETS[benchmark][preset].get("options", {})), **dict(overrides.get("options") or {})}
    if benchmark == "hdf5" and "robots" not in values:  # one robot per file of --data
        from fleetmerge.benchmarks.files import data_files

        values["robots"] = len(data_files(str(options.get("data", ""))))
    return replace(base, **{**values, "options": options})
