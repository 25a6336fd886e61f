"""The compression options of a fleet run (``--compress`` and its settings; docs/compression.md)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

from fleetmerge.comm.settings import CODECS
from fleetmerge.fleet.config import FleetConfig

__all__ = ["add_compress_options", "with_compression"]


def add_compress_options(group: argparse._ArgumentGroup) -> None:
    """``--compress CODEC`` and its settings."""
    group.add_argument(
        "--compress",
        choices=CODECS,
        help="how the rounds' updates and broadcasts travel: none (float32 weights, the default), fp16, "
        "int8 or int4 (quantised deltas, one scale per block) or topk (the largest entries of the delta), "
        "with error feedback on the robots and the server",
    )
    group.add_argument("--compress-topk", type=float, metavar="FRACTION",
                       help="topk: the fraction of each tensor's entries sent (default 0.01)")  # fmt: skip
    group.add_argument("--compress-block", type=int, metavar="N",
                       help="int8 / int4: entries per float32 scale (default 256)")  # fmt: skip
    group.add_argument("--no-compress-down", action="store_true",
                       help="send the broadcast as float32 weights (compress the updates only)")  # fmt: skip
    group.add_argument("--no-error-feedback", action="store_true",
                       help="the robots drop what an encoding loses instead of sending it later")  # fmt: skip


def with_compression(config: FleetConfig, args: argparse.Namespace) -> FleetConfig:
    """``config`` with the compression flags given (the others keep the preset's)."""
    given: dict[str, Any] = {
        "codec": getattr(args, "compress", None),
        "topk": getattr(args, "compress_topk", None),
        "block": getattr(args, "compress_block", None),
        "down": False if getattr(args, "no_compress_down", False) else None,
        "feedback": False if getattr(args, "no_error_feedback", False) else None,
    }
    values = {k: v for k, v in given.items() if v is not None}
    if not values:
        return config
    compress = replace(config.compress, **values)
    if not compress.active and set(values) != {"codec"}:
        raise ValueError("--compress-topk, --compress-block, --no-compress-down and --no-error-feedback "
                         "set a codec's settings: add --compress fp16, int8, int4 or topk")  # fmt: skip
    return replace(config, compress=compress)
