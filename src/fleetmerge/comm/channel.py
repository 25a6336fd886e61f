"""Both directions of a run's rounds under a :class:`Compression`: what the robots hold, what each
message costs, and the residuals that error feedback keeps (docs/compression.md).

Down: the server keeps the broadcast ``b`` the robots hold. Round ``r`` sends the encoded delta
``Q(θ - b)`` of its model ``θ``, and ``b <- b + Q(θ - b)``; what ``Q`` lost stays in ``θ - b`` and
goes out with a later round (the server's error feedback). A robot that holds the last broadcast
gets the delta; any other (it missed a round, or holds nothing yet) gets the float32 broadcast.

Up: robot ``i`` sends ``Q(w_i - b + e_i)`` and keeps ``e_i <- (w_i - b + e_i) - Q(...)``; the server
decodes ``b + Q(...)``. The server's merge is taken around ``b``, the model the robots started from,
and moved onto ``θ`` (``fleet.rounds.server_merge``'s ``base``), so that FedAvg's next model is
``θ`` plus the mean decoded delta.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import torch

from fleetmerge.comm.codec import Payload, decode, encode, payload_bytes
from fleetmerge.comm.settings import Compression
from fleetmerge.symmetry.spec import Params


def difference(a: Mapping[str, torch.Tensor], b: Mapping[str, torch.Tensor]) -> Params:
    """``a - b`` on float entries; ``a``'s values elsewhere (counters travel as they are)."""
    return {k: a[k] - b[k] if torch.is_floating_point(v) else a[k] for k, v in b.items()}


def applied(base: Mapping[str, torch.Tensor], delta: Mapping[str, torch.Tensor]) -> Params:
    """``base + delta`` on float entries; ``delta``'s values elsewhere."""
    return {
        k: v + delta[k].to(v.device) if torch.is_floating_point(v) else delta[k].to(v.device)
        for k, v in base.items()
    }


def robot_encode(
    params: Mapping[str, torch.Tensor],
    reference: Mapping[str, torch.Tensor],
    residual: Mapping[str, torch.Tensor] | None,
    compression: Compression,
) -> tuple[Payload, Params | None]:
    """A robot's side: its weights' delta against ``reference`` (plus its ``residual``) as a
    payload, and the residual it keeps (``None`` without error feedback)."""
    delta = difference(params, reference)
    if compression.feedback and residual is not None:
        delta = {
            k: v + residual[k].to(v.device) if torch.is_floating_point(v) else v for k, v in delta.items()
        }
    payload = encode(delta, compression)
    if not compression.feedback:
        return payload, None
    sent = decode(payload, compression, delta)
    return payload, {k: delta[k] - sent[k] for k, v in delta.items() if torch.is_floating_point(v)}


def server_decode(
    payload: Mapping[str, torch.Tensor], reference: Mapping[str, torch.Tensor], compression: Compression
) -> Params:
    """The server's side: the weights a payload carries (``MalformedPayload`` if it does not decode)."""
    return applied(reference, decode(payload, compression, reference))


def compact_grams(grams: Mapping[str, torch.Tensor]) -> Params:
    """A robot's Gram matrices (RegMean's round) as they travel in a compressed round: float32, half
    the float64 bytes; the server solves in float64 all the same. Uncompressed rounds send them in
    float64, so that a round equals the merger run on the robots' probes bit for bit."""
    return {k: v.float() for k, v in grams.items()}


@dataclass
class Channel:
    """A run's messages under ``compression``: the server's side (the broadcast, who holds it) and,
    in process, the robots' residuals; its state is stored with each round."""

    compression: Compression
    param_bytes: int
    """The bytes of the float32 model (a robot that holds no broadcast gets it whole)."""
    broadcast: Params | None = None
    """What the robots hold (``None``: nothing yet, or an independent round trained from their own)."""
    round: int | None = None
    """The round of ``broadcast``."""
    residuals: dict[int, Params] = field(default_factory=dict)
    synced: dict[int, int] = field(default_factory=dict)
    """Robot -> the round whose broadcast it holds."""

    def advance(self, r: int, model: Mapping[str, torch.Tensor]) -> tuple[Payload | None, int | None]:
        """Round ``r``'s broadcast of ``model``: the payload of its delta against the last broadcast
        and that broadcast's round (``None, None``: there is none, the robots get the float32 model)."""
        previous = self.round
        if self.broadcast is None or not self.compression.down:
            self.broadcast, self.round = {k: v.detach().clone() for k, v in model.items()}, r
            return None, None
        payload = encode(difference(model, self.broadcast), self.compression)
        self.broadcast, self.round = server_decode(payload, self.broadcast, self.compression), r
        return payload, previous

    def holds(self, robot: int, r: int | None) -> bool:
        """Whether ``robot`` holds the broadcast of round ``r`` (it can apply the next delta)."""
        return r is not None and self.synced.get(robot) == r

    def send(self, robot: int, r: int, payload: Payload | None, previous: int | None) -> int:
        """Which form of round ``r``'s broadcast goes to ``robot``: the round the delta ``payload`` is
        against when the robot holds it, ``-1`` for the float32 broadcast (any other robot); the robot
        holds round ``r``'s from now on."""
        base = (
            previous if payload is not None and previous is not None and self.holds(robot, previous) else -1
        )
        self.synced[robot] = r
        return base

    def down(self, r: int, model: Mapping[str, torch.Tensor], chosen: Sequence[int]) -> tuple[Params, int]:
        """Round ``r``'s broadcast of ``model`` and the bytes that bring every ``chosen`` robot to it
        (:meth:`send`: the delta, or the float32 broadcast)."""
        payload, previous = self.advance(r, model)
        total = 0
        for i in chosen:
            delta = self.send(i, r, payload, previous) >= 0
            total += payload_bytes(payload) if delta and payload is not None else self.param_bytes
        assert self.broadcast is not None
        return self.broadcast, total

    def up(self, updates: Sequence[Any], reference: Mapping[str, torch.Tensor]) -> tuple[list[Any], int]:
        """The robots' ``updates`` as the server decodes them, and the bytes they took. An update
        is a ``fleetmerge.fleet.robot.Update``: its ``robot``, its ``params`` and its ``grams`` (RegMean's
        Gram matrices, empty for every other merger), which travel as float32."""
        out, total = [], 0
        for update in updates:
            payload, residual = robot_encode(
                update.params, reference, self.residuals.get(update.robot), self.compression
            )
            if residual is not None:
                self.residuals[update.robot] = residual
            total += payload_bytes(payload)
            decoded = server_decode(payload, reference, self.compression)
            out.append(replace(update, params=decoded, grams=compact_grams(update.grams)))
        return out, total

    def forget(self) -> None:
        """The robots trained from their own weights (an independent round): no broadcast is common."""
        self.broadcast, self.round = None, None
        self.synced.clear()

    def state(self) -> tuple[Params, dict[str, Any]]:
        """Tensors and a JSON record that :meth:`load` restores exactly."""
        tensors: Params = {f"broadcast/{k}": v for k, v in (self.broadcast or {}).items()}
        for i, residual in self.residuals.items():
            tensors |= {f"residual/{i}/{k}": v for k, v in residual.items()}
        record = {
            "codec": self.compression.label,
            "broadcast": self.round,
            "synced": {str(i): s for i, s in self.synced.items()},
        }
        return tensors, record

    def load(self, tensors: Mapping[str, torch.Tensor], record: Mapping[str, Any]) -> None:
        """The state :meth:`state` gave."""
        self.broadcast = (
            {k.split("/", 1)[1]: v for k, v in tensors.items() if k.startswith("broadcast/")}
            if record["broadcast"] is not None
            else None
        )
        self.round = record["broadcast"]
        self.residuals = {}
        for name, v in tensors.items():
            if name.startswith("residual/"):
                _, robot, key = name.split("/", 2)
                self.residuals.setdefault(int(robot), {})[key] = v
        self.synced = {int(i): int(s) for i, s in record["synced"].items()}
