"""The fleet run's configuration: frozen dataclasses (the run, local training, the server optimiser)
and their validation, importable without torch (the presets per
benchmark are :mod:`fleetmerge.benchmarks.presets`)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Literal

from fleetmerge.comm.settings import Compression
from fleetmerge.merge.settings import AGGREGATION_RULES, AlignConfig

MERGE_METHODS = ("fedavg", "git_rebasin", "fleet_merge")
METHODS = (
    "local",
    *MERGE_METHODS,
    *(f"oneshot_{m}" for m in MERGE_METHODS),
    "joint",
)
"""The methods a run compares by default: local-only, iterative merging, one-shot merging, pooled data."""

PROBE_MERGERS = ("activation_match", "regmean", "fleet_merge_regmean", "zip_merge", "regmean_sequential")
"""Mergers that read each robot's data through a probe (``fleetmerge.merge.activations``); a fleet
runs them as one merge of policies trained apart (``oneshot_activation_match``, ...)."""

ROUND_PROBE_MERGERS = ("activation_match", "regmean", "zip_merge")
"""Probe mergers that also merge a round's updates (not in the RL fleet). In a round of activation
matching or RegMean each robot aligns its update to the broadcast on its own windows (and sends its
Gram matrices for RegMean); the zip's steps run over the robots' probes in process only.
``regmean_sequential`` is one-shot only (each of its steps is a round trip of its own).
``fleet_merge_regmean`` is one-shot only: in rounds its robots align their own updates, and the
server would only average them."""

FLOWER_METHODS = (*MERGE_METHODS, "activation_match", "regmean")
"""The iterative methods Flower runs: each robot's half of the round runs on its node."""

ITERATIVE_METHODS = (*MERGE_METHODS, *ROUND_PROBE_MERGERS)
"""Methods that merge in rounds."""

KNOWN_METHODS = (*METHODS[:-1], *ROUND_PROBE_MERGERS, *(f"oneshot_{m}" for m in PROBE_MERGERS), METHODS[-1])
"""Every method a run can compare (``--methods``): the defaults and the probe mergers, iterative and
one-shot."""

ROUND_ANCHORS = ("broadcast", "fresh")
"""What the server aligns a round's updates to (``FleetConfig.round_anchor``)."""

STARTS = ("shared", "independent")
"""Where the robots start iterative merging (``FleetConfig.start``)."""

RL_BENCHMARKS = ("cartpole", "metaworld-rl")
"""Benchmarks run by the online-RL fleet (``fleetmerge.fleet.rl``) instead of behaviour cloning."""

UPDATE_BOUND = 2.0
"""The default bound on an update's distance from the anchor, in multiples of the round's median
distance (``fleet.server.screen_updates`` scales a farther update back to it). Chosen on validation
seeds, never on reported ones (``docs/robustness-plan.md``, 'The update bound';
``docs/results/robustness-validation.md``): the largest candidate that kept a digits fleet at 0.9 x
its clean score with one robot of five sending random weights, above the farthest honest update
seen on digits and Meta-World (1.13 and 1.10 x the round's median)."""

DIRECTION_RULES = ("median", "agreement", "holders")
"""How the direction screen judges an update (``--direction-rule``; ``fleet.direction``)."""


@dataclass(frozen=True)
class MergeSettings:
    """How the server merges a round's updates, the same in process and on Flower
    (``fleet.rounds.server_merge``; ``FleetConfig.merge_settings`` gives a run's)."""

    align: AlignConfig = AlignConfig()
    """The server's alignment settings (Git Re-Basin, and FLEET-MERGE when the robots do not align)."""
    align_on_robot: bool = True
    """FLEET-MERGE's robots aligned their own updates on their data: the server averages them."""
    anchor_mode: Literal["anchor", "leave_one_out"] = "anchor"
    """Align each update to the broadcast model, or to the mean of the round's other updates."""
    aggregate: str = "mean"
    """How the aligned updates are combined (``merge.robust``)."""
    screen: bool = True
    """The default screens of updates (``fleet.server.screen_updates``)."""
    bound: float = UPDATE_BOUND
    """The screens' bound on an update's distance, in round medians (0: off)."""
    direction: bool = False
    """Also refuse an update whose change points away from the round's coordinate-wise median change
    (``fleet.server.screen_updates``)."""


@dataclass(frozen=True)
class TrainConfig:
    """Local optimisation settings (a fresh optimiser every local phase, as in FedAvg)."""

    batch_size: int = 64
    """Windows per gradient step."""
    lr: float = 1e-3
    """Learning rate."""
    weight_decay: float = 0.0
    """Weight decay (decoupled for AdamW, L2 for SGD)."""
    grad_clip: float = 1.0
    """Gradient norm clip (0 disables)."""
    optimizer: str = "adamw"
    """``adamw``, or ``sgd`` (plain, the client side of a server optimiser: docs/fleet.md)."""

    def __post_init__(self) -> None:
        if self.optimizer not in ("adamw", "sgd"):
            raise ValueError(f"unknown optimizer {self.optimizer!r}; choose adamw or sgd")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr must be a positive number, got {self.lr}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")


SERVER_OPTIMISERS = ("none", "momentum", "adam")
SERVER_SCHEDULES = ("constant", "cosine")


@dataclass(frozen=True)
class ServerOptConfig:
    """The server optimiser applied to each round's merge (docs/fleet.md, "Server optimisers").

    The merge's move ``d = merged - anchor`` is a pseudo-gradient step ``-d`` (Reddi et al. 2021,
    "Adaptive Federated Optimization"):

    - ``none``: the next anchor is the merge (FedAvg, and every merger as published);
    - ``momentum``: ``m <- momentum * m + d``, ``anchor + lr * m`` (FedAvgM, Hsu et al. 2019;
      ``lr = 1, momentum = 0`` is ``none``);
    - ``adam``: Adam on ``-d`` with step ``lr`` and ``(momentum, beta2, eps)`` (FedAdam). With
      robots that take one plain SGD step per round (``client_opt="sgd"``), this is Adam on the
      fleet's pooled, sample-weighted gradient (each robot's clipped first): joint training
      without pooling data.

    ``client_opt`` / ``client_lr`` set the robots' optimiser in the rounds of iterative merging
    only (``None``: the run's ``train`` settings); local, one-shot, joint and fine-tuning training
    keep ``train``, so the references stay what they were.
    """

    name: Literal["none", "momentum", "adam"] = "none"
    lr: float | None = None
    """Server step size (``momentum``: a multiple of the merge's move, default 1; ``adam``: Adam's
    lr, default 1e-3). ``None`` resolves to the optimiser's default at construction."""
    momentum: float = 0.9
    """``momentum``'s decay, or Adam's beta1."""
    beta2: float = 0.99
    """Adam's second-moment decay."""
    eps: float = 1e-8
    """Adam's denominator floor."""
    client_opt: str | None = None
    """The robots' optimiser in rounds (``adamw`` or ``sgd``; ``None``: ``train.optimizer``)."""
    client_lr: float | None = None
    """The robots' learning rate in rounds (``None``: ``train.lr``)."""
    schedule: Literal["constant", "cosine"] = "constant"
    """The server step over the run: ``constant``, or ``cosine`` decay from ``lr`` in round 0 towards
    0 after the last round (``lr * (1 + cos(pi * r / rounds)) / 2`` in round ``r``)."""
    lr_after: tuple[tuple[int, float], ...] = ()
    """Steps down (or up) of the constant schedule: ``((r1, lr1), (r2, lr2), ...)``, from round
    ``r1`` (0-based) on the step is ``lr1``, from ``r2`` on ``lr2``; rounds increasing. A round's step
    does not depend on the run's length, so a run given more rounds with a new entry at or after its
    last round (``fleetmerge run --extend``) is the longer run a fresh start gives."""

    def __post_init__(self) -> None:
        if self.name not in SERVER_OPTIMISERS:
            raise ValueError(
                f"unknown server optimiser {self.name!r}; choose one of {list(SERVER_OPTIMISERS)}"
            )
        if self.lr is None:
            object.__setattr__(self, "lr", 1e-3 if self.name == "adam" else 1.0)
        if not (math.isfinite(self.step_size) and self.step_size > 0):
            raise ValueError(f"server lr must be a positive number, got {self.lr}")
        if not (0.0 <= self.momentum < 1.0 and 0.0 <= self.beta2 < 1.0):
            raise ValueError(
                f"server momentum and beta2 must lie in [0, 1), got {self.momentum}, {self.beta2}"
            )
        if not self.eps > 0:
            raise ValueError(f"server eps must be positive, got {self.eps}")
        if self.schedule not in SERVER_SCHEDULES:
            raise ValueError(
                f"unknown server lr schedule {self.schedule!r}; choose one of {list(SERVER_SCHEDULES)}"
            )
        steps = tuple((int(r), float(lr)) for r, lr in self.lr_after)  # from JSON: lists
        object.__setattr__(self, "lr_after", steps)
        starts = [r for r, _ in steps]
        if any(r < 0 for r in starts) or starts != sorted(set(starts)):
            raise ValueError(f"server lr_after rounds must be >= 0 and increasing, got {starts}")
        if any(not (math.isfinite(lr) and lr > 0) for _, lr in steps):
            raise ValueError(f"server lr_after steps must be positive numbers, got {[lr for _, lr in steps]}")
        if steps and self.schedule != "constant":
            raise ValueError(f"server lr_after steps the constant schedule, not {self.schedule}")
        if self.client_opt not in (None, "adamw", "sgd"):
            raise ValueError(f"unknown client optimiser {self.client_opt!r}; choose adamw or sgd")
        if self.client_lr is not None and not (math.isfinite(self.client_lr) and self.client_lr > 0):
            raise ValueError(f"client lr must be a positive number, got {self.client_lr}")

    @property
    def active(self) -> bool:
        return self.name != "none"

    @property
    def step_size(self) -> float:
        """``lr``, resolved (never ``None`` after construction)."""
        assert self.lr is not None
        return self.lr

    def lr_scale(self, r: int, rounds: int) -> float:
        """The multiple of ``lr`` that round ``r`` (0-based) of ``rounds`` uses under ``schedule``
        (and ``lr_after``)."""
        if self.schedule == "constant":
            stepped = next((lr for start, lr in reversed(self.lr_after) if r >= start), None)
            return 1.0 if stepped is None else stepped / self.step_size
        if not 0 <= r < rounds:
            raise ValueError(f"round {r} lies outside a {rounds}-round schedule")
        return 0.5 * (1.0 + math.cos(math.pi * r / rounds))


@dataclass(frozen=True)
class FleetConfig:
    """Everything a fleet run depends on; saved, resolved, beside every result."""

    benchmark: str = "digits"
    """Benchmark name (linear, digits, ...)."""
    preset: str = "default"
    """Budget preset the other fields were resolved from (smoke, default, paper)."""
    methods: tuple[str, ...] = METHODS
    """Methods to compare (``METHODS`` by default; any of ``KNOWN_METHODS``)."""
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
    rounds_after_merge: int = 0
    """After each one-shot merge, this many rounds of FedAvg from it (``local_steps`` each): the
    method ``oneshot_<merger>+fedavg<R>`` (0: off)."""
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
    aggregate: str = "mean"
    """How the server combines a round's (aligned) updates: ``mean`` (sample-weighted, every merger's
    own), ``median``, ``trimmed`` or ``clip`` (``fleetmerge.merge.robust``; docs/fleet.md)."""
    screen: bool = True
    """The default defences: the server's screens of a round's updates (a robot's second update, a
    sample count above what the robot holds, an update out of all scale;
    ``fleet.server.screen_updates``), the pooled normaliser's (a robot out of all scale is left
    out) and each robot's (an episode out of all scale is left out of its training;
    ``fleet.robot.read_normalised``). Off only to measure what they defend against; malformed and
    non-finite updates are refused always."""
    update_bound: float = UPDATE_BOUND
    """Part of the screens: an update that moved over this many times the round's median distance
    from the anchor is scaled back to it (0: no bound; ``fleet.server.screen_updates``)."""
    direction_screen: bool = False
    """Part of the screens when on (``--direction-screen``; off by default): an update whose change
    from the anchor has a negative cosine with the round's coordinate-wise median change is refused
    (a sign-flipped update, which the distance screens cannot see)."""
    direction_memory: float = 0.0
    """With the direction screen (``--direction-memory β``): each robot is judged by the running
    mean of the changes it has sent, ``m ← β m + (1 − β) Δ`` (bias-corrected), against the
    coordinate-wise median of the round's robots' means, instead of by this round's change alone.
    At one local step a round an honest change is one noisy gradient step whose cosine with the
    median scatters around zero; a robot that flips every round keeps pointing away on average
    (``fleet.direction.DirectionMemory``). 0 (the default): this round's change alone. Under the
    agreement rule, the weight on the past of each pair of robots' running mean cosine."""
    direction_rule: str = "median"
    """How the direction screen judges (``--direction-rule``): ``median``, the cosine of a robot's
    change (or running mean) with the round's median change; ``agreement``, the robots' running
    mean cosines with each other, a robot refused while its mean with the robots kept is negative
    (``fleet.direction``); ``holders``, the agreement rule with each robot judged only by the
    robots that hold one of its tasks (two or more of them; a robot whose tasks no other holds is
    not judged). ``agreement`` and ``holders`` need the direction screen on."""
    compress: Compression = Compression()
    """How the rounds' updates and broadcasts travel (``--compress``; docs/compression.md; default
    float32 weights)."""
    eval_every: int = 5
    """Evaluate the global model of iterative methods every this many rounds (and at the end)."""
    barrier_points: int = 11
    """Points on the linear path for loss barriers (score barriers use half as many); 0
    (``--barrier-points 0``): no barriers. A score barrier runs the policy's episodes at every point
    (on the wrench about half an hour of a loaded core per seed)."""
    options: Mapping[str, Any] = field(default_factory=dict)
    """Benchmark-specific settings (e.g. ``alpha`` for digits, ``spread`` for linear)."""
    device: str = "auto"
    """``auto`` (CUDA when available), ``cpu`` or ``cuda``."""
    grouped_robots: bool = False
    """Train the robots of a round (and the local policies) as one batched computation
    (``--grouped-robots``; ``fleet.grouped``): the same training up to floating-point rounding,
    1.2–1.8 × faster on a quiet core (more where processes share the cores; docs/fleet.md). In
    process only (a Flower node is one robot); off by default, so that a run's numbers stay bit for
    bit those of robot-by-robot training."""

    def __post_init__(self) -> None:
        unknown = [m for m in self.methods if m not in KNOWN_METHODS]
        if unknown:
            raise ValueError(f"unknown methods {unknown}; choose from {list(KNOWN_METHODS)}")
        probing = [m for m in self.methods if m.removeprefix("oneshot_") in PROBE_MERGERS]
        if probing and self.benchmark in RL_BENCHMARKS:
            raise ValueError(
                f"{probing} read the robots' demonstration windows; the RL fleet runs "
                f"{list(MERGE_METHODS)} and their one-shot merges"
            )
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
        for name in ("oneshot_steps", "joint_steps", "finetune_steps", "rounds_after_merge"):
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
        if self.aggregate not in AGGREGATION_RULES:
            raise ValueError(
                f"unknown aggregation {self.aggregate!r}; choose one of {list(AGGREGATION_RULES)}"
            )
        if self.aggregate != "mean" and any(m.removeprefix("oneshot_") == "zip_merge" for m in self.methods):
            raise ValueError(
                f"--aggregate {self.aggregate} combines aligned copies of the robots' policies unit by "
                "unit; a zip is no permutation of them: drop zip_merge or use --aggregate mean"
            )
        if self.aggregate != "mean" and not self.align.hard:
            raise ValueError(
                f"--aggregate {self.aggregate} combines hard-aligned models unit by unit: drop --soft-merge"
            )
        self._check_screens()
        if self.eval_every < 1:
            raise ValueError(f"eval_every must be >= 1, got {self.eval_every}")
        if self.barrier_points == 1 or self.barrier_points < 0:
            raise ValueError(
                f"--barrier-points is 0 (no barriers) or the points on the path, at least 2; got "
                f"{self.barrier_points}"
            )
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

    def _check_screens(self) -> None:
        """The screens' settings: the update bound, and the direction screen's memory and rule,
        which need the screen on."""
        if not 0 <= self.direction_memory < 1:
            raise ValueError(
                "direction_memory (--direction-memory) is the running mean's weight on the past, in "
                f"[0, 1), got {self.direction_memory}"
            )
        if self.direction_rule not in DIRECTION_RULES:
            raise ValueError(
                f"unknown direction rule {self.direction_rule!r}; choose one of {list(DIRECTION_RULES)}"
            )
        if self.direction_rule != "median" and not (self.direction_screen and self.screen):
            raise ValueError(
                f"--direction-rule {self.direction_rule} is the direction screen's rule: give "
                "--direction-screen too (and not --no-screen)"
            )
        if self.direction_memory and not (self.direction_screen and self.screen):
            raise ValueError(
                "--direction-memory is the direction screen's memory: give --direction-screen too "
                "(and not --no-screen)"
            )
        if not (self.update_bound == 0 or self.update_bound >= 1) or not math.isfinite(self.update_bound):
            raise ValueError(
                "update_bound (--update-bound) must be 0 (off) or a finite ratio >= 1 to the round's "
                f"median distance, got {self.update_bound}"
            )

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

    @property
    def merge_settings(self) -> MergeSettings:
        """How the server merges this run's rounds."""
        return MergeSettings(
            align=self.align,
            align_on_robot=self.align_on_robot,
            anchor_mode="leave_one_out" if self.round_anchor == "fresh" else "anchor",
            aggregate=self.aggregate,
            screen=self.screen,
            bound=self.update_bound,
            direction=self.direction_screen,
        )

    def to_json(self) -> dict[str, Any]:
        data = asdict(self)
        data["options"] = dict(self.options)
        return data

    @staticmethod
    def from_json(data: Mapping[str, Any]) -> FleetConfig:
        """The configuration ``to_json`` wrote; a key this version does not know is refused (a
        ``ValueError`` naming it), never dropped."""
        values = dict(data)
        unknown = sorted(set(values) - {f.name for f in fields(FleetConfig)})
        if unknown:
            raise ValueError(
                f"unknown settings {unknown} in a saved configuration; this fleetmerge knows "
                f"{sorted(f.name for f in fields(FleetConfig))}"
            )
        values["train"] = TrainConfig(**values.get("train", {}))
        values["align"] = AlignConfig(**values.get("align", {}))
        values["server"] = ServerOptConfig(**values.get("server", {}))
        values["compress"] = Compression(**values.get("compress", {}))
        for key in ("methods", "seeds"):
            if key in values:
                values[key] = tuple(values[key])
        return FleetConfig(**values)
