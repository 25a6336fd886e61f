"""A delta of weights as the tensors that travel (:func:`encode`), and back (:func:`decode`).

Every codec is deterministic and its decoding exact: the robot decodes what it sent to keep its
residual, the server decodes the same payload, and both get the same float32 tensors bit for bit.
A payload is a flat ``{name: tensor}`` (CPU, contiguous) that an ``ArrayRecord`` or a safetensors
file carries as it is; its size on the wire is :func:`payload_bytes`.

Layout per entry ``k`` of the state dict (non-float entries always travel as they are, under ``k``):

- ``fp16``: ``k`` (float16, the entry's shape);
- ``int8``: ``k|q`` (int8, flat, ``round(x / s)`` in [-127, 127]) and ``k|s`` (float32, one scale
  ``s = max |x| / 127`` per ``block`` entries);
- ``int4``: ``k|q`` (uint8, two 4-bit codes ``round(x / s) + 8`` in [1, 15] a byte, low nibble
  first) and ``k|s`` (``s = max |x| / 7``);
- ``topk``: ``k|i`` (int32, flat indices, increasing) and ``k|v`` (float32, their values).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch

from fleetmerge.comm.settings import Compression
from fleetmerge.symmetry.spec import Params

Payload = dict[str, torch.Tensor]

LEVELS = {"int8": 127, "int4": 7}


class MalformedPayload(ValueError):
    """A payload that does not decode against the model it claims to update; the message says which
    entry and why."""


def payload_bytes(payload: Mapping[str, torch.Tensor]) -> int:
    """The bytes of a payload's tensors (what an array transport carries, names and headers aside)."""
    return sum(t.numel() * t.element_size() for t in payload.values())


def encode(delta: Mapping[str, torch.Tensor], compression: Compression) -> Payload:
    """``delta`` (float entries: a change of weights; others: their values) as a payload."""
    out: Payload = {}
    for key, x in delta.items():
        if not torch.is_floating_point(x) or compression.codec == "none":
            out[key] = x.detach().cpu().contiguous()
            continue
        flat = x.detach().reshape(-1).to(torch.float32)
        if compression.codec == "fp16":
            out[key] = flat.to(torch.float16).reshape(x.shape).cpu().contiguous()
        elif compression.codec == "topk":
            k = min(flat.numel(), max(1, math.ceil(compression.topk * flat.numel())))
            index = torch.sort(torch.topk(flat.abs(), k, sorted=False).indices).values
            out[f"{key}|i"] = index.to(torch.int32).cpu().contiguous()
            out[f"{key}|v"] = flat[index].cpu().contiguous()
        else:
            q, scale = quantise(flat, compression.block, LEVELS[compression.codec])
            out[f"{key}|q"] = (pack4(q) if compression.codec == "int4" else q.to(torch.int8)).cpu()
            out[f"{key}|s"] = scale.cpu().contiguous()
    return out


def quantise(flat: torch.Tensor, block: int, levels: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Codes in [-levels, levels] (int16, flat) and one float32 scale per ``block`` entries."""
    n = flat.numel()
    pad = (-n) % block
    blocks = torch.nn.functional.pad(flat, (0, pad)).reshape(-1, block)
    scale = blocks.abs().amax(dim=1) / levels
    safe = torch.where(scale > 0, scale, torch.ones_like(scale))
    q = torch.round(blocks / safe[:, None]).clamp(-levels, levels)
    q = torch.where(torch.isfinite(q), q, torch.zeros_like(q))  # a non-finite block keeps its scale
    return q.reshape(-1)[:n].to(torch.int16), scale


def pack4(q: torch.Tensor) -> torch.Tensor:
    """Codes in [-7, 7] as bytes, two a byte (low nibble first)."""
    u = (q + 8).to(torch.uint8)
    if u.numel() % 2:
        u = torch.cat([u, torch.full((1,), 8, dtype=torch.uint8, device=u.device)])
    pairs = u.reshape(-1, 2)
    return (pairs[:, 0] | (pairs[:, 1] << 4)).contiguous()


def unpack4(packed: torch.Tensor, n: int) -> torch.Tensor:
    """:func:`pack4`'s first ``n`` codes, in [-7, 7] (float32)."""
    pairs = torch.stack([packed & 15, packed >> 4], dim=1).reshape(-1)[:n]
    return pairs.to(torch.float32) - 8


def decode(
    payload: Mapping[str, torch.Tensor], compression: Compression, like: Mapping[str, torch.Tensor]
) -> Params:
    """The delta a payload carries, shaped and placed as ``like`` (the model it updates); a
    :class:`MalformedPayload` for a missing, extra or ill-formed entry."""
    expected = set()
    out: Params = {}
    for key, ref in like.items():
        names = entry_names(key, ref, compression)
        expected.update(names)
        missing = [n for n in names if n not in payload]
        if missing:
            raise MalformedPayload(f"entry {missing[0]!r} is missing ({compression.codec} payload)")
        parts = [payload[n] for n in names]
        out[key] = decode_entry(key, ref, parts, compression).to(ref.device)
    extra = sorted(set(payload) - expected)
    if extra:
        raise MalformedPayload(f"entries {extra[:3]} are not in the model ({compression.codec} payload)")
    return out


def entry_names(key: str, ref: torch.Tensor, compression: Compression) -> list[str]:
    """The payload's names for entry ``key``."""
    if not torch.is_floating_point(ref) or compression.codec in ("none", "fp16"):
        return [key]
    return [f"{key}|i", f"{key}|v"] if compression.codec == "topk" else [f"{key}|q", f"{key}|s"]


def decode_entry(
    key: str, ref: torch.Tensor, parts: list[torch.Tensor], compression: Compression
) -> torch.Tensor:
    """One entry's delta from its parts (checked against ``ref``'s shape)."""
    n, codec = ref.numel(), compression.codec

    def check(ok: bool, what: str) -> None:
        if not ok:
            raise MalformedPayload(
                f"entry {key!r}: {what} ({codec} payload, the model's entry is {tuple(ref.shape)})"
            )

    if not torch.is_floating_point(ref) or codec in ("none", "fp16"):
        (x,) = parts
        want = ref.dtype if codec == "none" or not torch.is_floating_point(ref) else torch.float16
        check(
            x.dtype == want and tuple(x.shape) == tuple(ref.shape),
            f"{x.dtype} {tuple(x.shape)}, expected {want}",
        )
        return (
            x.to(torch.float32).reshape(ref.shape)
            if codec == "fp16" and torch.is_floating_point(ref)
            else x.clone()
        )
    if codec == "topk":
        index, values = parts
        check(
            index.dtype == torch.int32 and values.dtype == torch.float32,
            "indices int32 and values float32 expected",
        )
        check(
            index.ndim == 1 and index.shape == values.shape and index.numel() <= n,
            "indices and values differ",
        )
        if index.numel():
            check(int(index.min()) >= 0 and int(index.max()) < n, "an index lies outside the entry")
            check(bool((index[1:] > index[:-1]).all()), "indices are not increasing")
        flat = torch.zeros(n, dtype=torch.float32)
        flat[index.long()] = values
        return flat.reshape(ref.shape)
    q, scale = parts
    blocks = math.ceil(n / compression.block)
    want = torch.uint8 if codec == "int4" else torch.int8
    size = (n + 1) // 2 if codec == "int4" else n
    check(
        q.dtype == want and tuple(q.shape) == (size,),
        f"codes {q.dtype} {tuple(q.shape)}, expected {want} ({size},)",
    )
    check(
        scale.dtype == torch.float32 and tuple(scale.shape) == (blocks,),
        f"scales {tuple(scale.shape)}, expected ({blocks},)",
    )
    codes = unpack4(q, n) if codec == "int4" else q.to(torch.float32)
    if codec == "int4":
        check(bool(((codes >= -7) & (codes <= 7)).all()), "a 4-bit code is 0 (outside [-7, 7])")
    per = scale.repeat_interleave(compression.block)[:n]
    return (codes * per).reshape(ref.shape)


def roundtrip(delta: Mapping[str, torch.Tensor], compression: Compression) -> tuple[Payload, Params]:
    """``delta``'s payload and what the server decodes from it (on ``delta``'s devices)."""
    payload = encode(delta, compression)
    return payload, decode(payload, compression, delta)
