"""A thin policy around a pure :class:`RecurrentCore`: normalisation, one-step acting, save/load.

Only the core's ``state_dict`` is merged by the merge algorithms; the normalisers are merged as
pooled moments (:func:`fleetmerge.policies.normalizer.pool_normalizers`).
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from fleetmerge.policies.core import PolicyConfig, RecurrentCore, State
from fleetmerge.policies.normalizer import Normalizer
from fleetmerge.policies.numpy_actor import NumpyPolicyActor, try_numpy_actor

FORMAT = "fleetmerge-policy/1"


@dataclass
class RecurrentPolicy:
    """``act(obs, state) -> (action, state)`` with normalisation around a recurrent core.

    Attributes:
        core: the merged module.
        obs_norm: observation normaliser (``(obs_dim,)`` moments).
        act_norm: action normaliser, or ``None`` for classification heads (outputs are logits).
    """

    core: RecurrentCore
    obs_norm: Normalizer
    act_norm: Normalizer | None

    @property
    def config(self) -> PolicyConfig:
        return self.core.config

    def initial_state(self, batch_size: int) -> State:
        return self.core.initial_state(batch_size, self.device)

    @property
    def device(self) -> torch.device:
        return next(self.core.parameters()).device

    def forward(self, obs: torch.Tensor, state: State | None = None) -> tuple[torch.Tensor, State]:
        """Raw observations ``(B, L, obs_dim)`` -> normalised outputs ``(B, L, action_dim)``."""
        return self.core(self.obs_norm.normalize(obs), state)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, state: State) -> tuple[torch.Tensor, State]:
        """One step: raw ``obs`` ``(B, obs_dim)`` -> raw action ``(B, action_dim)`` (the mean action,
        or a mixture head's most likely component's mean)."""
        out, state = self.forward(obs[:, None, :], state)
        action = self.core.action(out[:, 0])
        return (self.act_norm.denormalize(action) if self.act_norm is not None else action), state

    def actor(self, backend: Literal["auto", "numpy", "torch"] = "auto") -> NumpyPolicyActor | NumpyActor:
        """This policy behind the numpy :class:`fleetmerge.envs.actor.Actor` protocol.

        ``auto`` (the default): on the CPU, the pure-numpy :class:`NumpyPolicyActor` (weights copied
        once; 2.5-4x cheaper per call than torch for one step, ``docs/notes/metaworld.md``; a
        snapshot, so build a new actor after changing the weights), falling back to the torch
        :class:`NumpyActor` for a configuration the numpy path cannot run; on another device, the
        torch one. ``numpy`` / ``torch`` force
        one (``numpy`` raises :class:`~fleetmerge.policies.numpy_actor.UnsupportedPolicy` where it
        cannot run). Either actor's state is opaque to callers; both have the layout of
        :data:`State` (numpy float32 arrays for the numpy actor).
        """
        if backend == "torch" or (backend == "auto" and self.device.type != "cpu"):
            return NumpyActor(self)
        if backend == "numpy":
            return NumpyPolicyActor(self)
        if backend != "auto":
            raise ValueError(f"backend must be 'auto', 'numpy' or 'torch', got {backend!r}")
        fast = try_numpy_actor(self)
        return fast if fast is not None else NumpyActor(self)


class NumpyActor:
    """Adapter: numpy ``(E, obs_dim)`` in, numpy ``(E, action_dim)`` out, state kept by the caller;
    each step is a torch call on the policy's device (its live weights). On the CPU
    :class:`NumpyPolicyActor` computes the same in numpy, with less overhead per call."""

    def __init__(self, policy: RecurrentPolicy) -> None:
        self.policy = policy

    def initial_state(self, batch_size: int) -> State:
        return self.policy.initial_state(batch_size)

    def act(self, obs: np.ndarray, state: Any) -> tuple[np.ndarray, Any]:
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.policy.device)
        action, state = self.policy.act(x, state)
        return action.cpu().numpy(), state


def save_policy(
    policy: RecurrentPolicy, directory: str | Path, metadata: dict[str, Any] | None = None
) -> Path:
    """Write ``config.json`` and ``model.safetensors`` into ``directory``, atomically each."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {f"core.{k}": v.detach().cpu().contiguous() for k, v in policy.core.state_dict().items()}
    tensors.update(policy.obs_norm.state("obs_norm"))
    if policy.act_norm is not None:
        tensors.update(policy.act_norm.state("act_norm"))
    config = {"format": FORMAT, "policy": policy.config.to_json(), "metadata": metadata or {}}
    save_tensors_atomic(tensors, out / "model.safetensors")
    write_json_atomic(config, out / "config.json")
    return out


def load_policy(directory: str | Path, device: torch.device | str = "cpu") -> RecurrentPolicy:
    """Load a policy saved by :func:`save_policy` (no pickle: JSON + safetensors)."""
    root = Path(directory)
    try:
        config = json.loads((root / "config.json").read_text())
        tensors = load_file(str(root / "model.safetensors"))
    except (OSError, ValueError, SafetensorError) as err:
        raise ValueError(f"{root} is not a readable fleetmerge policy ({err}); re-save it") from err
    if config.get("format") != FORMAT:
        raise ValueError(f"{root}/config.json has format {config.get('format')!r}, expected {FORMAT!r}")
    core = RecurrentCore(PolicyConfig.from_json(config["policy"]))
    core.load_state_dict({k[5:]: v for k, v in tensors.items() if k.startswith("core.")})
    act_norm = Normalizer.from_state(tensors, "act_norm") if "act_norm.mean" in tensors else None
    return RecurrentPolicy(core.to(device), Normalizer.from_state(tensors, "obs_norm"), act_norm)


def write_atomic(path: str | Path, write: Any) -> None:
    """``write(tmp)`` fills a temporary file beside ``path``; it is fsynced, then renamed into place.

    A reader sees the old file or the new one, never half of one, and a hard link to the old file
    (a run directory copied with ``cp -al``) keeps the old content. The file gets the mode a plain
    ``open`` would give it (``0o666`` less the umask; a temporary file alone would be ``0o600``).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # the names unfinished_writes looks for
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # after: a writer may replace the file (safetensors does)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def unfinished_writes(path: str | Path) -> list[Path]:
    """The temporary files :func:`write_atomic` left beside ``path`` when its process was killed
    before the rename (a write that fails otherwise removes its own)."""
    path = Path(path)
    return sorted(path.parent.glob(f".{path.name}.*.tmp")) if path.parent.is_dir() else []


def _umask() -> int:
    """The process's umask (read by setting it and setting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def save_tensors_atomic(tensors: dict[str, torch.Tensor], path: str | Path) -> None:
    """``safetensors`` file written to a temporary name, fsynced, then renamed into place."""
    write_atomic(path, lambda tmp: save_file(tensors, tmp))


def write_text_atomic(text: str, path: str | Path) -> None:
    """Text file written by :func:`write_atomic`."""
    write_atomic(path, lambda tmp: Path(tmp).write_text(text))


def write_json_atomic(data: Any, path: str | Path) -> None:
    """JSON file written to a temporary name, fsynced, then renamed into place."""
    write_atomic(path, lambda tmp: Path(tmp).write_text(json.dumps(data, indent=2, sort_keys=True) + "\n"))
