"""A run directory's state: checkpoints (safetensors) and records (JSON), written atomically."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file

from fleetmerge.policies import save_tensors_atomic, write_json_atomic
from fleetmerge.symmetry.spec import Params


class RunStore:
    """Checkpoints under ``root/state``; a name like ``seed_0/fedavg/round_003`` maps to two files."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root) / "state"

    def _path(self, name: str, suffix: str) -> Path:
        return self.root / f"{name}{suffix}"

    def save(self, name: str, params: Params | None, record: dict[str, Any]) -> None:
        """Write the params (if any) first, then the record: a record means the step is complete."""
        if params is not None:
            cpu = {k: v.detach().cpu().contiguous() for k, v in params.items()}
            save_tensors_atomic(cpu, self._path(name, ".safetensors"))
        write_json_atomic(record, self._path(name, ".json"))

    def computed(
        self, name: str, compute: Callable[[], dict[str, Any]], redo: bool = False
    ) -> dict[str, Any]:
        """The stored record ``name`` (a step without params, such as an evaluation), or else
        ``compute()``'s, stored first; ``redo`` ignores a stored one."""
        done = None if redo else self.record(name)
        if done is None:
            done = compute()
            self.save(name, None, done)
        return done

    def remove(self, name: str) -> None:
        """Delete step ``name`` if stored: its record first, so a half-removed step reads as unfinished."""
        for suffix in (".json", ".safetensors"):
            self._path(name, suffix).unlink(missing_ok=True)

    def drop_params(self, name: str) -> None:
        """Delete step ``name``'s weights and keep its record (a round the next one superseded)."""
        self._path(name, ".safetensors").unlink(missing_ok=True)

    def supersede_round(self, previous: str) -> None:
        """After a round is saved, drop the weights of the round before it, unless it was evaluated.

        Resuming needs only the last round's weights, so a 2 000-round run keeps a handful of
        checkpoints instead of 2 000; an evaluated round (``eval/score_mean`` in its record) keeps its
        weights, so every point of the evaluation curve can be inspected or re-scored later.
        """
        record = self.record(previous)
        if record is not None and "eval/score_mean" not in record:
            self.drop_params(previous)

    def record(self, name: str) -> dict[str, Any] | None:
        """The record of a completed step, or ``None``."""
        path = self._path(name, ".json")
        if not path.exists():
            return None
        try:
            data: dict[str, Any] = json.loads(path.read_text())
        except ValueError as err:
            raise ValueError(f"{path} is corrupt ({err}); delete it to redo that step") from err
        return data

    def params(self, name: str, device: torch.device | str = "cpu") -> Params:
        path = self._path(name, ".safetensors")
        if not path.exists() and self._path(name, ".json").exists():
            raise ValueError(
                f"{path} was not kept: a run keeps the weights of its last and its evaluated rounds only "
                "(RunStore.supersede_round); evaluate more often (--eval-every) to keep more"
            )
        try:
            return {k: v.to(device) for k, v in load_file(str(path)).items()}
        except (OSError, SafetensorError) as err:
            raise ValueError(
                f"checkpoint {path} is unreadable ({err}); delete it and its .json to redo"
            ) from err


def fingerprint(params: Mapping[str, torch.Tensor], *parts: Any) -> str:
    """A short content hash of ``params`` (names, dtypes, shapes, values) and ``parts`` (JSON)."""
    digest = hashlib.sha256()
    for name in sorted(params):
        value = params[name].detach().cpu().contiguous()
        digest.update(f"{name}:{value.dtype}:{tuple(value.shape)}".encode())
        digest.update(value.view(torch.uint8).numpy().tobytes() if value.numel() else b"")
    digest.update(json.dumps(parts, sort_keys=True, default=str).encode())
    return digest.hexdigest()[:24]


def evaluation_settings(benchmark: Any) -> dict[str, Any]:
    """What decides a benchmark's scores besides the policy: its dataclass settings (a re-scoring with
    more or other episodes is another evaluation)."""
    if dataclasses.is_dataclass(benchmark):
        return {
            f.name: getattr(benchmark, f.name)
            for f in dataclasses.fields(benchmark)
            if f.init and not f.name.startswith("_")
        }
    return {"benchmark": type(benchmark).__name__}
