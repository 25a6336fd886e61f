"""A robot: its own data, local training, and (for FLEET-MERGE) alignment on that same data.

The robot step is a plain function of serialisable inputs (global weights, a round config, a
seed) and returns a serialisable :class:`Update`, so the in-process fleet and the Flower
``ClientApp`` run exactly the same code.
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch.func import functional_call

from fleetmerge.data import (
    DatasetError,
    Episode,
    SequenceWindows,
    WindowBatch,
    dataset_info,
    demo_names,
    raw_nbytes,
    read_episodes,
)
from fleetmerge.fleet.benchmark import Benchmark, LossKind, RobotDataset, bc_loss
from fleetmerge.fleet.config import TrainConfig
from fleetmerge.fleet.methods import aligns_on_robot, fleet_method
from fleetmerge.merge import AlignConfig, Probe, aligned_model, soft_align
from fleetmerge.merge.activations import align_to_anchor
from fleetmerge.policies import Normalizer, PolicyConfig, RecurrentCore
from fleetmerge.policies.normalizer import OUTLIER_RATIO, out_of_scale
from fleetmerge.symmetry import PermutationSpec, moved_fraction
from fleetmerge.symmetry.spec import Params

log = logging.getLogger(__name__)


def derive_seed(*parts: Any) -> int:
    """A 63-bit seed from any parts (run seed, phase, robot, round): stable across processes."""
    digest = hashlib.sha256(repr(parts).encode()).digest()
    return int.from_bytes(digest[:8], "little") >> 1


@dataclass(frozen=True)
class RoundConfig:
    """What the server asks of a robot in one round."""

    method: str
    """Merger name; ``fleet_merge`` with ``align_on_robot`` aligns here, on local data."""
    local_steps: int
    """Gradient steps of local training."""
    train: TrainConfig = TrainConfig()
    align: AlignConfig = AlignConfig()
    align_on_robot: bool = True
    """FLEET-MERGE only: align to the broadcast anchor on the robot (data objective)."""


@dataclass
class Update:
    """What a robot sends back: weights (aligned if asked), its sample count, metrics."""

    robot: int
    params: Params
    num_samples: int
    metrics: dict[str, float] = field(default_factory=dict)
    grams: dict[str, torch.Tensor] = field(default_factory=dict)
    """A least-squares merger's round (RegMean): 2-D weight key -> the Gram matrix of its inputs on
    this robot's data, in the aligned order (``fleetmerge.merge.activations.input_grams``)."""


@dataclass
class Robot:
    """One robot's local state: its normalised training windows and sampling rule."""

    robot: int
    windows: SequenceWindows
    starts: torch.Tensor
    loss_kind: LossKind
    raw_bytes: int
    num_episodes: int

    @property
    def num_samples(self) -> int:
        return self.windows.num_samples

    def sample(self, batch_size: int, generator: torch.Generator) -> WindowBatch:
        """``batch_size`` windows from allowed starts, reproducible through ``generator``."""
        pick = torch.randint(len(self.starts), (batch_size,), generator=generator)
        return self.windows.gather(self.starts[pick.to(self.starts.device)])

    def loss(
        self, core: RecurrentCore, params: Mapping[str, torch.Tensor], batch: WindowBatch
    ) -> torch.Tensor:
        """BC loss of ``core`` evaluated with ``params`` (functional) on ``batch``."""
        outputs, _ = functional_call(core, dict(params), (batch.obs["state"],))
        return bc_loss(outputs, batch.actions, batch.mask, self.loss_kind)


def check_fleet_data(datasets: Sequence[RobotDataset], policy: PolicyConfig, loss_kind: LossKind) -> None:
    """Refuse, naming the file, a robot file that is another robot's or does not fit the policy.

    A file that records another robot (``env_meta["robot"]``, as every built-in benchmark writes)
    was copied or moved into this robot's place: training on it would silently give this robot
    another's skills (files that record no robot are taken as they are). Every robot's flattened
    observation must be ``policy.obs_dim`` wide; actions ``policy.action_dim`` wide (one class
    label for a classification fleet). Reads each file's metadata only.
    """
    actions = 1 if loss_kind == "ce_last" else policy.action_dim
    for d in datasets:
        info = dataset_info(d.path)
        recorded = info.env_meta.get("robot")
        if recorded is not None and recorded != d.robot:
            raise DatasetError(
                f"{d.path} records robot {recorded}, but it is read as robot {d.robot}'s data: it was "
                f"copied or moved from robot {recorded}'s place; put robot {d.robot}'s own file there, "
                "or delete it so that the run generates it again"
            )
        width = sum(math.prod(shape) for shape in info.obs_shapes.values())
        if (width, info.action_dim) != (policy.obs_dim, actions):
            raise DatasetError(
                f"{d.path} (robot {d.robot}) holds observations {width} wide and actions {info.action_dim} "
                f"wide, but the fleet's policy reads observations {policy.obs_dim} wide and actions "
                f"{actions} wide: every robot's data must have the benchmark's widths; regenerate "
                "this file (delete it and run again) or give the benchmark options that fit it"
            )


def local_moments(dataset: RobotDataset) -> tuple[Normalizer, Normalizer]:
    """A robot's observation and action moments (what it shares for fleet-wide normalisation)."""
    episodes = read_episodes(dataset.path)
    obs = np.concatenate([_flat_obs(ep) for ep in episodes])
    actions = np.concatenate([ep.actions for ep in episodes])
    return Normalizer.fit(obs), Normalizer.fit(actions)


def _flat_obs(ep: Episode) -> np.ndarray:
    return np.concatenate([ep.obs[k].reshape(ep.num_samples, -1) for k in sorted(ep.obs)], axis=1)


SHOWN_EPISODES = 5
"""How many left-out episodes a note names (then a count)."""


def read_normalised(
    dataset: RobotDataset,
    obs_norm: Normalizer,
    act_norm: Normalizer | None,
    *,
    screen: bool = True,
    warn: bool = True,
) -> tuple[list[Episode], list[str]]:
    """A robot's episodes with observations (and regression actions) normalised fleet-wide, and a
    note if any were left out.

    With ``screen`` (the default defences), an episode holding an observation (or a regressed
    action) out of all scale with the fleet's, over ``OUTLIER_RATIO`` times the pooled
    root-mean-square of its feature (:func:`fleetmerge.policies.normalizer.out_of_scale`), is left
    out of the robot's training: normalised, one such value would dominate every batch it falls in.
    The note names the file, the demos, the key, the feature and the value, and is logged as a
    warning unless ``warn`` is off (a second read of the same file). A file whose every episode is
    out of scale is refused (its units, most likely, are not the fleet's).
    """

    def norm(x: np.ndarray, n: Normalizer) -> np.ndarray:
        return n.normalize(torch.as_tensor(x, dtype=torch.float32)).numpy()

    episodes = read_episodes(dataset.path)
    kept, odd = [], []
    for i, ep in enumerate(episodes):
        obs = _flat_obs(ep)
        found = _first_out_of_scale(ep, obs, obs_norm, act_norm) if screen else None
        if found is not None:
            odd.append((i, *found))
            continue
        actions = ep.actions if act_norm is None else norm(ep.actions, act_norm)
        kept.append(Episode(obs={"state": norm(obs, obs_norm)}, actions=actions))
    if not odd:
        return kept, []
    names = demo_names(dataset.path)
    shown = ", ".join(
        f"data/{names[i]} ({key}[{step}, {feature}] = {value:.3g})"
        for i, key, step, feature, value in odd[:SHOWN_EPISODES]
    )
    if len(odd) > SHOWN_EPISODES:
        shown += f" and {len(odd) - SHOWN_EPISODES} more"
    scale = f"over {OUTLIER_RATIO:g}x the fleet's root-mean-square of that feature"
    if not kept:
        raise DatasetError(
            f"{dataset.path} (robot {dataset.robot}): every episode holds values out of scale with the "
            f"other robots' data ({scale}; {shown}): check the file's units against the fleet's, or "
            "replace the file; --no-screen trains on it as it is"
        )
    note = (
        f"robot {dataset.robot} ({dataset.path}): {len(odd)} of {len(episodes)} episodes left out of its "
        f"training, each holding a value out of scale with the fleet's data ({scale}): {shown}"
    )
    if warn:
        log.warning(note)
    return kept, [note]


def _first_out_of_scale(
    ep: Episode, obs: np.ndarray, obs_norm: Normalizer, act_norm: Normalizer | None
) -> tuple[str, int, int, float] | None:
    """``(key, step, index, value)`` of an episode's first observation (then regressed action) out of
    scale with the fleet's moments, or ``None``; ``obs`` is ``ep``'s flattened observation, and the
    key and index name the value in the episode's own arrays (``obs['state']``, ``actions``)."""
    for name, x, pooled in (("obs", obs, obs_norm), ("actions", ep.actions, act_norm)):
        where = None if pooled is None else out_of_scale(x, pooled)
        if where is None:
            continue
        step, feature = where
        value = float(x[step, feature])
        if name == "actions":
            return "actions", step, feature, value
        for key in sorted(ep.obs):  # the flattened columns, key by key (as ``_flat_obs`` lays them)
            width = math.prod(ep.obs[key].shape[1:])
            if feature < width:
                return f"obs[{key!r}]", step, feature, value
            feature -= width
    return None


def benchmark_robot(
    benchmark: Benchmark, robot: int, episodes: list[Episode], device: torch.device | str = "cpu"
) -> Robot:
    """:func:`make_robot` with ``benchmark``'s windows, window starts and loss."""
    return make_robot(
        robot,
        episodes,
        window=benchmark.window,
        window_starts=benchmark.window_starts,
        loss_kind=benchmark.loss_kind,
        device=device,
    )


def make_robot(
    robot: int,
    episodes: list[Episode],
    *,
    window: int,
    window_starts: Literal["all", "episode"],
    loss_kind: LossKind,
    device: torch.device | str = "cpu",
) -> Robot:
    """A robot over already normalised episodes (one robot's, or all of them for joint training)."""
    windows = SequenceWindows(episodes, window=window, pad="edge", device=device)
    if window_starts == "episode":
        lengths = np.array([ep.num_samples for ep in episodes])
        starts = torch.as_tensor(np.concatenate([[0], np.cumsum(lengths)[:-1]]), device=device)
    else:
        starts = torch.arange(windows.num_samples, device=device)
    return Robot(robot, windows, starts, loss_kind, raw_nbytes(episodes), len(episodes))


def optimiser_for(params: Iterable[torch.Tensor], config: TrainConfig) -> torch.optim.Optimizer:
    """The local optimiser of :class:`TrainConfig` (a fresh one per local phase): plain SGD with L2
    weight decay, or AdamW with torch's defaults."""
    if config.optimizer == "sgd":
        return torch.optim.SGD(params, lr=config.lr, weight_decay=config.weight_decay)
    return torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)


def train(
    core: RecurrentCore,
    robot: Robot,
    steps: int,
    config: TrainConfig,
    generator: torch.Generator,
) -> dict[str, float]:
    """``steps`` optimiser steps of behaviour cloning on the robot's windows; returns loss metrics."""
    optimiser = optimiser_for(core.parameters(), config)
    core.train()
    # One preallocated buffer, written in place: a new tensor kept per step (a list of losses)
    # interleaves tiny long-lived blocks with each step's freed activations, and the heap
    # fragments without bound (docs/fleet.md, "Heap fragmentation").
    device = next(core.parameters()).device
    losses = torch.empty(steps, device=device)
    for i in range(steps):
        batch = robot.sample(config.batch_size, generator)
        outputs, _ = core(batch.obs["state"])
        loss = bc_loss(outputs, batch.actions, batch.mask, robot.loss_kind)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(core.parameters(), config.grad_clip)
        optimiser.step()
        losses[i] = loss.detach()
    core.eval()
    if steps == 0:
        return {}
    tail = losses[-max(1, steps // 10) :]
    return {"train/loss_first": float(losses[0]), "train/loss": float(tail.mean())}


def robot_step(
    robot: Robot,
    core: RecurrentCore,
    spec: PermutationSpec,
    global_params: Mapping[str, torch.Tensor],
    config: RoundConfig,
    seed: int,
    probe: Probe | None = None,
    trained: tuple[Params, dict[str, float], float] | None = None,
) -> Update:
    """One round on a robot: start from the global weights, train locally, align if asked.

    ``core`` is this robot's working module (its weights are overwritten with ``global_params``).
    ``probe``: the robot's own windows behind ``probe(params) -> Trace``, for a probe merger's round
    (activation matching, RegMean): the robot matches its units to the global model's on them, and
    for RegMean adds the Gram matrices of its inputs to the update. ``trained``: this robot's local
    training already done (weights, metrics, seconds), as grouped training does it for a whole
    round (``fleet.grouped``); the rest of the round runs as after :func:`train`.
    """
    start = time.perf_counter()
    device = next(core.parameters()).device
    if trained is None:
        generator = torch.Generator().manual_seed(seed)
        core.load_state_dict({k: v.to(device) for k, v in global_params.items()})
        metrics = train(core, robot, config.local_steps, config.train, generator)
    else:
        core.load_state_dict({k: v.to(device) for k, v in trained[0].items()})
        metrics = dict(trained[1])
        start -= trained[2]
    params = {k: v.detach().clone() for k, v in core.state_dict().items()}
    grams: dict[str, torch.Tensor] = {}
    if aligns_on_robot(config.method, config.align_on_robot):
        params, align_metrics = align_on_robot(robot, core, spec, global_params, params, config.align, seed)
        metrics.update(align_metrics)
    elif (method := fleet_method(config.method)).robot_round:
        if probe is None:
            raise ValueError(f"a {config.method} round aligns on the robot's own windows: pass its probe")
        clock = time.perf_counter()
        found = align_to_anchor(
            spec, params, global_params, probe, grams=method.grams, margin=config.align.match_margin
        )
        device = next(iter(params.values())).device
        params, grams = {k: v.to(device) for k, v in found.params.items()}, found.grams
        metrics |= {
            "align/moved_fraction": moved_fraction(found.perms),
            "align/matched_correlation": found.correlation,
            "align/seconds": time.perf_counter() - clock,
        }
    metrics["robot/seconds"] = time.perf_counter() - start
    return Update(robot.robot, params, robot.num_samples, metrics, grams)


def fixed_batch_loss(
    robot: Robot, core: RecurrentCore, seed: int, batches: int = 4
) -> Callable[[Params], float]:
    """The robot's BC loss on ``batches`` fixed batches: a deterministic judge for alignments."""
    generator = torch.Generator().manual_seed(seed)
    fixed = [robot.sample(64, generator) for _ in range(batches)]

    @torch.no_grad()
    def judge(params: Params) -> float:
        return float(np.mean([float(robot.loss(core, params, batch)) for batch in fixed]))

    return judge


def align_on_robot(
    robot: Robot,
    core: RecurrentCore,
    spec: PermutationSpec,
    anchor: Mapping[str, torch.Tensor],
    params: Params,
    config: AlignConfig,
    seed: int,
) -> tuple[Params, dict[str, float]]:
    """FLEET-MERGE's robot-side alignment: permutations learned on this robot's own data."""
    generator = torch.Generator().manual_seed(derive_seed(seed, "align"))
    batch_size = 64

    def loss_fn(candidate: Params) -> torch.Tensor:
        return robot.loss(core, candidate, robot.sample(batch_size, generator))

    device_anchor = {k: v.to(params[k].device) for k, v in anchor.items()}
    alignment = soft_align(
        spec,
        device_anchor,
        params,
        loss_fn=loss_fn,
        config=config,
        generator=generator,
        guard_fn=fixed_batch_loss(robot, core, derive_seed(seed, "guard")),
    )
    metrics = {
        "align/moved_fraction": moved_fraction(alignment.perms),
        "align/seconds": float(alignment.info["seconds"]),
        "align/proposed_fraction": float(alignment.info["proposed_fraction"]),
        "align/guard_rejected": float(alignment.info["guard_rejected"]),
        "align/skipped": float(alignment.info["skipped"] is not None),
        "align/start_fraction": float(alignment.info["start_fraction"]),
    }
    if alignment.info["loss_last"] is not None and math.isfinite(alignment.info["loss_last"]):
        metrics["align/loss"] = float(alignment.info["loss_last"])
    return aligned_model(spec, alignment, params, config.hard), metrics
