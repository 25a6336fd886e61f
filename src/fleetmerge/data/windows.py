"""Fixed-length sequence windows over demonstrations, for training recurrent policies.

As in robomimic's BC-RNN, one window of ``L`` steps starts at every timestep of every episode;
a window that runs past its episode's end is padded (``"edge"`` repeats the last frame,
``"zero"`` writes zeros) and its mask is False there. So ``len(windows) == num_samples`` and
episodes shorter than ``L`` are still used.

All episodes are stacked once, at construction, into one flat float32 buffer per key (plus a
zero row at the end used for zero padding). A batch is then a handful of tensor operations on
``(B, L)`` index arrays followed by one gather per key: no Python loop over the batch.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch

from fleetmerge.data.hdf5 import Episode, validate_episodes

__all__ = ["SequenceWindows", "WindowBatch", "concat_obs"]


@dataclass(frozen=True)
class WindowBatch:
    """A batch of ``B`` windows of ``L`` steps."""

    obs: dict[str, torch.Tensor]
    """``(B, L, ...)`` float32 per observation key."""
    actions: torch.Tensor
    """``(B, L, action_dim)`` float32."""
    mask: torch.Tensor
    """``(B, L)`` bool; False on padding past an episode's end. ``mask[:, 0]`` is all True."""

    def to(self, device: torch.device | str, *, non_blocking: bool = False) -> WindowBatch:
        """The same batch on ``device``."""
        return WindowBatch(
            obs={k: v.to(device, non_blocking=non_blocking) for k, v in self.obs.items()},
            actions=self.actions.to(device, non_blocking=non_blocking),
            mask=self.mask.to(device, non_blocking=non_blocking),
        )


class SequenceWindows:
    """Every length-``window`` window of ``episodes``, sampled or iterated as ``WindowBatch``.

    Window ``w`` starts at flat step ``w`` (episodes laid end to end in the given order), so
    ``iterate`` yields episode 0's windows first, each starting one step after the previous.
    Observations and actions are cast to float32 as they are (no scaling: normalisation is part
    of the policy). ``device`` places the buffers, so batches are gathered where they are used.
    """

    def __init__(
        self,
        episodes: Sequence[Episode],
        *,
        window: int,
        obs_keys: Sequence[str] | None = None,
        pad: Literal["zero", "edge"] = "edge",
        device: torch.device | str = "cpu",
    ) -> None:
        validate_episodes(episodes)
        self.obs_keys: tuple[str, ...] = _resolve_keys(episodes[0], window, pad, obs_keys)
        self.window = window
        self.pad = pad
        self.device = torch.device(device)
        self.num_samples = sum(ep.num_samples for ep in episodes)
        self._obs = {k: self._flat([ep.obs[k] for ep in episodes]) for k in self.obs_keys}
        self._actions = self._flat([ep.actions for ep in episodes])
        ends = np.cumsum([ep.num_samples for ep in episodes])
        lengths = [ep.num_samples for ep in episodes]
        self._last = torch.as_tensor(np.repeat(ends - 1, lengths), device=self.device)
        self._offsets = torch.arange(window, device=self.device)

    def _flat(self, arrays: list[np.ndarray]) -> torch.Tensor:
        """``(num_samples + 1, ...)`` float32: the arrays end to end, then one zero row."""
        zero = np.zeros((1, *arrays[0].shape[1:]), dtype=np.float32)
        flat = np.concatenate([*(a.astype(np.float32, copy=False) for a in arrays), zero])
        return torch.from_numpy(flat).to(self.device)

    def __len__(self) -> int:
        """Number of windows (one per transition)."""
        return self.num_samples

    def __repr__(self) -> str:
        return (
            f"SequenceWindows(num_samples={self.num_samples}, window={self.window}, "
            f"obs_keys={self.obs_keys}, pad={self.pad!r})"
        )

    def sample(self, batch_size: int, generator: torch.Generator) -> WindowBatch:
        """``batch_size`` windows drawn uniformly with replacement, reproducible per seed."""
        _check_batch_size(batch_size)
        starts = torch.randint(self.num_samples, (batch_size,), generator=generator, device=generator.device)
        return self.gather(starts.to(self.device))

    def iterate(self, batch_size: int) -> Iterator[WindowBatch]:
        """Every window exactly once, in order; the last batch may be smaller."""
        _check_batch_size(batch_size)
        for first in range(0, self.num_samples, batch_size):
            stop = min(first + batch_size, self.num_samples)
            yield self.gather(torch.arange(first, stop, device=self.device))

    def gather(self, starts: torch.Tensor) -> WindowBatch:
        """The windows starting at flat steps ``starts`` ``(B,)`` int64 in ``[0, len)``."""
        steps = starts[:, None] + self._offsets  # (B, L)
        last = self._last.index_select(0, starts)[:, None]  # (B, 1)
        mask = steps <= last
        if self.pad == "edge":
            index = torch.minimum(steps, last)
        else:
            index = torch.where(mask, steps, self.num_samples)  # the zero row
        return WindowBatch(
            obs={k: _rows(v, index) for k, v in self._obs.items()},
            actions=_rows(self._actions, index),
            mask=mask,
        )


def _rows(flat: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``flat[index]`` for ``flat (N, ...)`` and ``index (B, L)``, as one ``index_select``.

    ``index_select`` on the flattened index is several times faster on the CPU than advanced
    indexing with a 2-D index tensor.
    """
    return flat.index_select(0, index.reshape(-1)).view(*index.shape, *flat.shape[1:])


def _resolve_keys(first: Episode, window: int, pad: str, obs_keys: Sequence[str] | None) -> tuple[str, ...]:
    if window < 1:
        raise ValueError(f"window must be >= 1 step, got {window}")
    if pad not in ("zero", "edge"):
        raise ValueError(f"pad must be 'zero' or 'edge', got {pad!r}")
    keys = tuple(sorted(first.obs)) if obs_keys is None else tuple(obs_keys)
    missing = [k for k in keys if k not in first.obs]
    if missing or not keys:
        raise ValueError(f"obs_keys {list(keys)} must be a non-empty subset of {sorted(first.obs)}")
    return keys


def _check_batch_size(batch_size: int) -> None:
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")


def concat_obs(obs: Mapping[str, torch.Tensor], keys: Sequence[str], *, batch_dims: int = 2) -> torch.Tensor:
    """Concatenate ``obs[k]`` for ``k`` in ``keys`` into one feature vector per step.

    Each ``obs[k]`` is ``(*lead, *shape_k)`` with ``len(lead) == batch_dims`` (2 for a window
    batch ``(B, L)``, 1 for one step ``(B,)``); ``shape_k`` is flattened (a scalar per step
    becomes one feature). Returns ``(*lead, sum_k prod(shape_k))`` in the order of ``keys``.
    """
    if not keys:
        raise ValueError("keys is empty: name at least one observation key")
    missing = [k for k in keys if k not in obs]
    if missing:
        raise KeyError(f"observation keys {missing} not in batch; available: {sorted(obs)}")
    lead = obs[keys[0]].shape[:batch_dims]
    parts = []
    for key in keys:
        value = obs[key]
        if value.ndim < batch_dims or value.shape[:batch_dims] != lead:
            raise ValueError(
                f"obs[{key!r}] has shape {tuple(value.shape)}; expected leading dims "
                f"{tuple(lead)} (batch_dims={batch_dims}) like obs[{keys[0]!r}]"
            )
        parts.append(value.reshape(*lead, -1))
    return torch.cat(parts, dim=-1)
