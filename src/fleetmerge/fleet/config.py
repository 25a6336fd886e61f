"""The fleet run's configuration: one frozen dataclass, presets per benchmark, validation."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from fleetmerge.fleet.robot import TrainConfig
from fleetmerge.fleet.server import ServerOptConfig
from fleetmerge.merge import AlignConfig

MERGE_METHODS = ("fedavg", "git_rebasin", "fleet_merge")
METHODS = (
    "local",
    *MERGE_METHODS,
    *(f"oneshot_{m}" for m in MERGE_METHODS),
    "joint",
)
"""Every method a run can compare: local-only, iterative merging, one-shot merging, pooled data."""

ROUND_ANCHORS = ("broadcast", "fresh")
"""What the server aligns a round's updates to (``FleetConfig.round_anchor``)."""

STARTS = ("shared", "independent")
"""Where the robots start iterative merging (``FleetConfig.start``)."""

RL_BENCHMARKS = ("cartpole", "metaworld-rl")
"""Benchmarks run by the online-RL fleet (``fleetmerge.fleet.rl``) instead of behaviour cloning."""


@dataclass(frozen=True)
class FleetConfig:
    """Everything a fleet run depends on; saved, resolved, beside every result."""

    benchmark: str = "digits"
    """Benchmark name (linear, digits, ...)."""
    preset: str = "default"
    """Budget preset the other fields were resolved from (smoke, default, paper)."""
    methods: tuple[str, ...] = METHODS
    """Methods to compare (see ``METHODS``)."""
    robots: int = 5
    """Robots in the fleet."""
    rounds: int = 10
    """Merging rounds R of iterative methods."""
    local_steps: int = 50
    """Local gradient steps K between merges."""
    fraction: float = 1.0
    """Fraction C of robots sampled per round (at least one)."""
    start: str = "shared"
    """Where iterative merging starts: ``shared``, every robot's first round from one global
    initialisation (federated learning's convention); ``independent``, each robot's first round from
    its own initialisation (that of its local policy), so round 0's merge is a merge of models
    trained apart, done as the one-shot merge does it (docs/fleet.md, "Independent starts")."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds; every headline number is a mean and std over them."""
    oneshot_steps: int = 0
    """Local training steps of the local / one-shot models (0: ``rounds * local_steps``)."""
    joint_steps: int = 0
    """Steps of joint training on the pooled data (0: ``oneshot_steps * robots``)."""
    finetune_steps: int = 0
    """After the last round, each robot fine-tunes the merged FLEET-MERGE policy this long (0: off)."""
    train: TrainConfig = TrainConfig()
    """Local optimiser settings."""
    server: ServerOptConfig = ServerOptConfig()
    """Server optimiser applied to every round's merge (default none: the merge is the next anchor)."""
    align: AlignConfig = AlignConfig()
    """FLEET-MERGE soft-alignment settings."""
    round_align_steps: int = 25
    """FLEET-MERGE alignment steps per robot in each round of iterative merging (local policies start
    at the anchor, so far fewer steps are needed than the one-shot ``align.steps``)."""
    align_on_robot: bool = True
    """FLEET-MERGE aligns on each robot's data (True) or data-free on the server (False)."""
    round_anchor: str = "broadcast"
    """What the server aligns a round's updates to when it aligns them itself (``align_on_robot``
    False): ``broadcast``, the round's global model that every robot started from; ``fresh``, each
    update to the mean of the round's other updates (leave-one-out, as in MergeMany), so that an
    anchor that went stale while the robots trained long is not the reference."""
    eval_every: int = 5
    """Evaluate the global model of iterative methods every this many rounds (and at the end)."""
    barrier_points: int = 11
    """Points on the linear path for loss barriers (score barriers use half as many)."""
    options: Mapping[str, Any] = field(default_factory=dict)
    """Benchmark-specific settings (e.g. ``alpha`` for digits, ``spread`` for linear)."""
    device: str = "auto"
    """``auto`` (CUDA when available), ``cpu`` or ``cuda``."""

    def __post_init__(self) -> None:
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown:
            raise ValueError(f"unknown methods {unknown}; choose from {list(METHODS)}")
        if self.robots < 2:
            raise ValueError(f"a fleet needs at least 2 robots, got {self.robots}")
        if not 0.0 < self.fraction <= 1.0:
            raise ValueError(f"fraction must lie in (0, 1], got {self.fraction}")
        if self.rounds < 1 or self.local_steps < 1:
            raise ValueError("rounds and local_steps must be >= 1")
        if self.start not in STARTS:
            raise ValueError(f"unknown start {self.start!r}; choose one of {list(STARTS)}")
        if self.start != "shared" and self.benchmark in RL_BENCHMARKS:
            raise ValueError("--start independent applies to behaviour cloning; RL robots start shared")
        if self.benchmark in RL_BENCHMARKS and (self.server.client_opt or self.server.client_lr):
            raise ValueError(
                "RL robots keep their own Adam across rounds (the RL options' lr); "
                "--client-opt and --client-lr apply to behaviour cloning"
            )
        for name in ("oneshot_steps", "joint_steps", "finetune_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 (0: the default), got {getattr(self, name)}")
        if self.round_align_steps < 0:
            raise ValueError(f"round_align_steps must be >= 0, got {self.round_align_steps}")
        if self.round_anchor not in ROUND_ANCHORS:
            raise ValueError(
                f"unknown round anchor {self.round_anchor!r}; choose one of {list(ROUND_ANCHORS)}"
            )
        if self.round_anchor == "fresh" and self.align_on_robot:
            raise ValueError(
                "--round-anchor fresh aligns the round's updates to each other on the server: it needs "
                "--align-objective weights (a robot sees only the broadcast model, not the others' updates)"
            )
        if self.eval_every < 1:
            raise ValueError(f"eval_every must be >= 1, got {self.eval_every}")
        if not self.seeds:
            raise ValueError("at least one seed is needed")
        twice = sorted({s for s in self.seeds if list(self.seeds).count(s) > 1})
        if twice:
            raise ValueError(
                f"seeds {twice} are given twice: each seed is one run of the fleet, list it once"
            )
        if any(s < 0 for s in self.seeds):
            raise ValueError(f"seeds must be >= 0, got {list(self.seeds)}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")

    @property
    def resolved_oneshot_steps(self) -> int:
        return self.oneshot_steps or self.rounds * self.local_steps

    @property
    def resolved_joint_steps(self) -> int:
        return self.joint_steps or self.resolved_oneshot_steps * self.robots

    @property
    def round_train(self) -> TrainConfig:
        """The robots' optimiser in rounds of iterative merging: ``train`` with ``server``'s client
        settings (the other phases use ``train`` itself)."""
        return replace(
            self.train,
            optimizer=self.server.client_opt or self.train.optimizer,
            lr=self.server.client_lr or self.train.lr,
        )

    @property
    def round_align(self) -> AlignConfig:
        """The robots' alignment settings in each round: ``align`` with ``round_align_steps`` steps."""
        return replace(self.align, steps=self.round_align_steps)

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        data["options"] = dict(self.options)
        return data

    @staticmethod
    def from_json(data: Mapping[str, Any]) -> FleetConfig:
        values = dict(data)
        values["train"] = TrainConfig(**values.get("train", {}))
        values["align"] = AlignConfig(**values.get("align", {}))
        values["server"] = ServerOptConfig(**values.get("server", {}))
        for key in ("methods", "seeds"):
            if key in values:
                values[key] = tuple(values[key])
        known = {f.name for f in fields(FleetConfig)}
        return FleetConfig(**{k: v for k, v in values.items() if k in known})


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
        # what `fleetmerge run` runs with no arguments: five tasks, one robot each, 3 seeds, a few
        # minutes on 2 CPU cores (docs/benchmarks/metaworld.md has the measured time)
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
        # all of MT10 at a budget where merging every 50 local steps pays (docs/benchmarks/metaworld.md:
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
    "tools": {
        # one task, two tools, a handful of demonstrations: the whole run (collection included)
        # takes a few minutes on one CPU core (docs/benchmarks/tools.md)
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
        # (docs/benchmarks/tools.md)
        "large": _TOOLS_LARGE,
        # the large preset on DART demonstrations (the env executes the expert's actions plus a
        # correlated noise of 0.3 action limits) with 256 points per cloud, at 1.5-2x the large
        # preset's time per method (docs/benchmarks/tools.md, "Demonstrations with injected noise")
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
    return replace(base, **{**values, "options": options})
