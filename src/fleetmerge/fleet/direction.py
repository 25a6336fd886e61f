"""The direction screens: a sign-flipped update (``anchor - delta``) is as far from the anchor as an
honest one, so no distance screen sees it; these judge where an update's change points.

Two rules (``--direction-rule``; the screen is off by default, ``--direction-screen``):

- ``median``: an update whose change has a negative cosine with the round's coordinate-wise median
  change is refused; with ``--direction-memory β`` each robot's running mean of its changes is judged
  instead (:class:`DirectionMemory`).
- ``agreement``: the robots judge each other. For every pair of robots the server keeps the running
  mean of the cosine between their changes (:class:`AgreementMemory`, ``β`` from
  ``--direction-memory``), and refuses, worst first, a robot whose mean of those with the robots it
  still keeps is negative. Robots that share tasks move together from round to round (each robot's
  highest mean cosine with another's one-step changes +0.44 to +0.50 on the pairs fleet,
  ``docs/results/robustness-agreement-probe.md``); a flipped one moves against exactly those, which
  no median of five robots of different tasks shows (``docs/robustness-plan.md``).
- ``holders``: the agreement rule, each robot judged only by the robots that hold one of its tasks
  (``AgreementMemory.holders``), and only when two or more of them are kept. A robot whose tasks
  no other robot holds is not judged: its changes may point away from every other robot's
  honestly (Meta-World's reach robot), and nothing in the fleet can tell that from a flip.

What each measured, and where they fail, is in ``docs/robustness-plan.md``; a robot whose own task is
unlike every other robot's may point away from all of them honestly, so neither ``median`` nor
``agreement`` is a default.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import torch

from fleetmerge.fleet.robot import Update
from fleetmerge.fleet.store import RunStore

Refusal: TypeAlias = tuple[int, str]
"""A robot refused by a direction screen, and why (``fleet.server`` makes it a ``Rejection``)."""


def _load_state(
    store: RunStore | None, key: Callable[[int], str] | None, rounds_done: int
) -> tuple[dict[str, Any] | None, dict[str, torch.Tensor]]:
    """A memory's record and tensors after round ``rounds_done - 1`` (none before the first round)."""
    if store is None or key is None or not rounds_done:
        return None, {}
    record = store.record(key(rounds_done - 1))
    if record is None:
        return None, {}
    return record, store.params(key(rounds_done - 1))


def _save_state(
    store: RunStore | None,
    key: Callable[[int], str] | None,
    r: int,
    tensors: dict[str, torch.Tensor],
    record: dict[str, object],
) -> None:
    """Checkpoint a memory after round ``r``; the last two rounds' states are kept."""
    if store is None or key is None:
        return
    store.save(key(r), tensors, record)
    if r >= 2:
        store.remove(key(r - 2))


@dataclass
class DirectionMemory:
    """Each robot's running mean of the changes it sent, which the direction screen judges instead
    of the round's change alone (``--direction-memory``), checkpointed in ``store`` under
    ``key(round)``.

    ``m_i ← β m_i + (1 − β) Δ_i`` over the rounds robot ``i`` took part in, bias-corrected by
    ``1 − β^n_i`` (``n_i`` its updates so far), so a robot's first rounds are judged by the mean of
    what it has sent. Every update that passed the distance screens is remembered, the refused ones
    too (the memory is of what the robot sends, not of what was merged). Saved before the round's
    record, as the server optimiser's state, so a resumed run judges as an uninterrupted one would;
    the last two rounds' states are kept.
    """

    beta: float
    store: RunStore | None = None
    key: Callable[[int], str] | None = None
    means: dict[int, torch.Tensor] = field(default_factory=dict)
    counts: dict[int, int] = field(default_factory=dict)

    def resume(self, rounds_done: int) -> None:
        """Load the memory after round ``rounds_done - 1`` (none before the first round)."""
        record, tensors = _load_state(self.store, self.key, rounds_done)
        counts = record["counts"] if record is not None else {}
        self.counts = {int(i): int(n) for i, n in counts.items()}
        self.means = {i: tensors[f"robot_{i}"] for i in self.counts}

    def remember(self, robot: int, change: torch.Tensor) -> torch.Tensor:
        """Add ``robot``'s change of this round; its bias-corrected running mean."""
        past = self.means.get(robot)
        change = change.to(torch.float32)
        mean = (
            (1 - self.beta) * change
            if past is None
            else self.beta * past.to(change.device) + (1 - self.beta) * change
        )
        self.means[robot], self.counts[robot] = mean, self.counts.get(robot, 0) + 1
        return mean.double() / (1 - self.beta ** self.counts[robot])

    def save(self, r: int) -> None:
        """Checkpoint the memory after round ``r``."""
        tensors = {f"robot_{i}": m.cpu() for i, m in sorted(self.means.items())}
        record: dict[str, object] = {"round": r, "counts": {str(i): n for i, n in self.counts.items()}}
        _save_state(self.store, self.key, r, tensors, record)


@dataclass
class AgreementMemory:
    """The agreement rule's memory (``--direction-rule agreement``): for every pair of robots, the
    running mean of the cosine between their changes over the rounds both took part in,
    ``a_ij ← β a_ij + (1 − β) cos(Δ_i, Δ_j)``, bias-corrected by ``1 − β^n_ij``; ``β = 0`` is the
    round's cosines alone. Checkpointed as :class:`DirectionMemory` is (the last two rounds kept), as
    a matrix over the robots' indices, so a resumed run judges as an uninterrupted one would.
    """

    beta: float
    store: RunStore | None = None
    key: Callable[[int], str] | None = None
    holders: Mapping[int, frozenset[str]] | None = None
    """Robot -> its tasks, for the ``holders`` rule: a robot is judged only by those that share one
    (a robot missing here shares none); ``None``: every robot judges every other (``agreement``)."""
    means: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 0, dtype=torch.float64))
    counts: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 0, dtype=torch.int64))

    def resume(self, rounds_done: int) -> None:
        """Load the memory after round ``rounds_done - 1`` (none before the first round)."""
        record, tensors = _load_state(self.store, self.key, rounds_done)
        if record is None:
            self.means = torch.zeros(0, 0, dtype=torch.float64)
            self.counts = torch.zeros(0, 0, dtype=torch.int64)
            return
        self.means, self.counts = tensors["means"].double(), tensors["counts"].long()

    def remember(self, robots: Sequence[int], cosines: torch.Tensor) -> torch.Tensor:
        """Add the round's pairwise cosines among ``robots`` (distinct); their bias-corrected
        running means, the same shape (the diagonal is not used)."""
        size = max(robots) + 1
        if size > len(self.means):  # a robot not seen before: grow the matrices
            means = torch.zeros(size, size, dtype=torch.float64)
            counts = torch.zeros(size, size, dtype=torch.int64)
            old = len(self.means)
            means[:old, :old], counts[:old, :old] = self.means, self.counts
            self.means, self.counts = means, counts
        at = torch.tensor(list(robots))
        rows, cols = at.unsqueeze(1), at.unsqueeze(0)
        mean = self.beta * self.means[rows, cols] + (1 - self.beta) * cosines.double()
        count = self.counts[rows, cols] + 1
        self.means[rows, cols], self.counts[rows, cols] = mean, count
        return mean / (1 - torch.pow(torch.tensor(self.beta, dtype=torch.float64), count))

    def save(self, r: int) -> None:
        """Checkpoint the memory after round ``r``."""
        tensors = {"means": self.means, "counts": self.counts}
        _save_state(self.store, self.key, r, tensors, {"round": r, "robots": len(self.means)})


ScreenMemory: TypeAlias = DirectionMemory | AgreementMemory
"""What a direction screen keeps between rounds (``fleet.rounds.direction_memory`` makes it)."""


def _float_keys(anchor: Mapping[str, torch.Tensor]) -> list[str]:
    return sorted(k for k, v in anchor.items() if torch.is_floating_point(v))  # one order, resumed or not


def direction_screen(
    anchor: Mapping[str, torch.Tensor], updates: list[Update], memory: ScreenMemory | None = None
) -> tuple[list[Update], list[Refusal], float | None]:
    """The updates a direction screen keeps, those it refuses, and its closest call: the smallest
    cosine (``median``) or mean running cosine with the kept others (``agreement``, when ``memory`` is
    an :class:`AgreementMemory`); ``None`` with fewer than three updates."""
    if isinstance(memory, AgreementMemory):
        return _agreement_screen(anchor, updates, memory)
    return _median_screen(anchor, updates, memory)


def _median_screen(
    anchor: Mapping[str, torch.Tensor], updates: list[Update], memory: DirectionMemory | None = None
) -> tuple[list[Update], list[Refusal], float | None]:
    """With three updates or more, those whose change from ``anchor`` has a non-negative cosine with
    the round's coordinate-wise median change (the others refused), and the smallest cosine. The
    median of the changes follows the honest majority coordinate by coordinate, so a sign-flipped
    update (``anchor - delta``) points away from it while an honest one does not. With a
    ``memory`` every update's change is remembered first (fewer than three too), and each robot's
    running mean stands for its change."""
    keys = _float_keys(anchor)
    flat = [torch.cat([(u.params[k].double() - anchor[k].double()).flatten() for k in keys]) for u in updates]
    if memory is not None:
        flat = [memory.remember(u.robot, change) for u, change in zip(updates, flat, strict=True)]
    if len(updates) < 3:
        return updates, [], None
    changes = torch.stack(flat)
    median = changes.median(dim=0).values
    norms = changes.norm(dim=1) * median.norm()
    cosines = [float(c @ median / n) if n > 0 else 0.0 for c, n in zip(changes, norms, strict=True)]
    kept, away = [], []
    what = "its running mean of changes" if memory is not None else "its change"
    for update, cos in zip(updates, cosines, strict=True):
        if cos < 0:
            reason = (
                f"robot {update.robot}: {what} points away from the round's median change (cosine {cos:.3f})"
            )
            away.append((update.robot, reason))
        else:
            kept.append(update)
    return kept, away, min(cosines)


def change_cosines(anchor: Mapping[str, torch.Tensor], updates: Sequence[Update]) -> torch.Tensor:
    """The matrix of cosines between the updates' changes from ``anchor`` (float64; a change of zero
    has cosine 0 with every other), accumulated tensor by tensor: no flat copy of every update."""
    gram = torch.zeros(len(updates), len(updates), dtype=torch.float64)
    for k in _float_keys(anchor):
        block = torch.stack([(u.params[k].double() - anchor[k].double()).flatten() for u in updates])
        gram += block @ block.T
    norms = gram.diagonal().clamp_min(0).sqrt()
    scale = torch.outer(norms, norms)
    return torch.where(scale > 0, gram / scale.clamp_min(1e-300), torch.zeros_like(gram))


def agreement_refusals(
    agree: torch.Tensor, peers: torch.Tensor | None = None
) -> tuple[list[int], list[tuple[int, float]], float | None]:
    """The agreement rule on a matrix of running mean cosines (indices into it): robots refused one
    at a time, the one whose mean with the robots still kept that judge it is lowest, while it is
    negative. A robot is judged by two kept robots or more: every other one, or with ``peers`` (a
    boolean matrix: ``peers[i, j]``, robot ``j`` holds one of robot ``i``'s tasks) those that share
    a task with it. A refused robot's cosines no longer count for the others, so the honest robot
    that shares tasks with a flipped one is kept once the flipped one is refused. Returns the kept
    indices, the refused ones with their means, and the closest call (the lowest mean of the first
    pass; ``None`` when no robot could be judged)."""
    kept = list(range(len(agree)))
    refused: list[tuple[int, float]] = []
    closest: float | None = None
    while len(kept) >= 3:
        block = agree[kept][:, kept]
        if peers is None:  # every other robot judges: the arithmetic the agreement rule's results had
            means = (block.sum(dim=1) - block.diagonal()) / (len(kept) - 1)
        else:
            judge = peers[kept][:, kept] & ~torch.eye(len(kept), dtype=torch.bool)
            judges = judge.sum(dim=1)
            if not bool((judges >= 2).any()):
                break
            means = torch.where(judge, block, 0.0).sum(dim=1) / judges.clamp_min(1)
            means = torch.where(judges >= 2, means, torch.inf)
        worst = int(means.argmin())
        low = float(means[worst])
        closest = low if closest is None else closest
        if low >= 0:
            break
        refused.append((kept.pop(worst), low))
    return kept, refused, closest


def _agreement_screen(
    anchor: Mapping[str, torch.Tensor], updates: list[Update], memory: AgreementMemory
) -> tuple[list[Update], list[Refusal], float | None]:
    """Every update's cosines with the round's others remembered (two updates or more); with three
    or more, :func:`agreement_refusals` on their running means."""
    if len(updates) < 2:
        return updates, [], None
    agree = memory.remember([u.robot for u in updates], change_cosines(anchor, updates))
    if len(updates) < 3:
        return updates, [], None
    peers = None if memory.holders is None else task_peers(memory.holders, [u.robot for u in updates])
    kept, refused, closest = agreement_refusals(agree, peers)
    others = len(updates) - 1
    away = []
    for n, (i, low) in enumerate(refused):
        robot = updates[i].robot
        if peers is None:
            whom = f"the other robots' (mean running cosine {low:.3f} with the {others} others kept)"
        else:  # those that judged it: the robots kept then, the ones refused after it too
            judges = sum(bool(peers[i, j]) for j in [*kept, *(k for k, _ in refused[n + 1 :])])
            whom = (
                f"those of the robots that hold its tasks (mean running cosine {low:.3f} with the "
                f"{judges} of them kept)"
            )
        away.append((robot, f"robot {robot}: its changes point away from {whom}"))
        others -= 1
    return [updates[i] for i in kept], away, closest


def task_peers(holders: Mapping[int, frozenset[str]], robots: Sequence[int]) -> torch.Tensor:
    """The ``holders`` rule's judges among ``robots``: ``[i, j]`` is true when robot ``robots[j]``
    holds one of robot ``robots[i]``'s tasks (never on the diagonal)."""
    tasks = [holders.get(r, frozenset()) for r in robots]
    return torch.tensor(
        [[a != b and bool(tasks[a] & tasks[b]) for b in range(len(robots))] for a in range(len(robots))],
        dtype=torch.bool,
    )
