"""How a run compresses what its robots and server send (:class:`Compression`), importable without
torch (the command line and :class:`fleetmerge.fleet.config.FleetConfig` read it)."""

from __future__ import annotations

import math
from dataclasses import dataclass

CODECS = ("none", "fp16", "int8", "int4", "topk")
"""``none``: float32 weights, as without compression; ``fp16``: the delta in half precision;
``int8`` / ``int4``: the delta quantised to 8 or 4 bits with one float32 scale per block;
``topk``: the largest entries of the delta (int32 index and float32 value each)."""


@dataclass(frozen=True)
class Compression:
    """The codec of a run's rounds (``--compress``; docs/compression.md).

    A robot sends the delta of its weights against the broadcast it started from, encoded with
    ``codec``; with ``feedback`` it adds what its earlier encodings lost (its residual) before
    encoding and keeps what this one loses. With ``down`` the broadcast travels the same way: the
    server sends the encoded delta of its model against the broadcast the robots hold, which keeps
    the server's own residual (the model less that broadcast)."""

    codec: str = "none"
    topk: float = 0.01
    """``topk``: the fraction of each tensor's entries kept (at least one)."""
    block: int = 256
    """``int8`` / ``int4``: entries per float32 scale."""
    down: bool = True
    """Compress the broadcast too (off: the robots get the server's float32 model each round)."""
    feedback: bool = True
    """The robots' error feedback (off: what an encoding loses is lost)."""

    def __post_init__(self) -> None:
        if self.codec not in CODECS:
            raise ValueError(f"unknown codec {self.codec!r} (--compress); choose one of {list(CODECS)}")
        if not (math.isfinite(self.topk) and 0 < self.topk <= 1):
            raise ValueError(f"--compress-topk must be a fraction in (0, 1], got {self.topk}")
        if self.block < 1:
            raise ValueError(f"--compress-block must be >= 1 entries per scale, got {self.block}")

    @property
    def active(self) -> bool:
        """Whether anything is compressed (``none`` sends what an uncompressed run sends)."""
        return self.codec != "none"

    @property
    def label(self) -> str:
        """The codec in a method's name and a page's rows: ``int8``, ``topk0.01``, ``int8-up``."""
        name = f"topk{self.topk:g}" if self.codec == "topk" else self.codec
        return name + ("" if self.down else "-up") + ("" if self.feedback else "-noef")
