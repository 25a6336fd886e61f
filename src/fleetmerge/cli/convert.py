"""``fleetmerge convert``: a robomimic-layout HDF5 file to a LeRobot dataset, or back."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

__all__ = ["add_convert_parser", "command_convert"]

CONVERT_HELP = "convert demonstrations: a robomimic-layout HDF5 file <-> a LeRobot (v3.0) dataset folder"


def add_convert_parser(sub: Any) -> None:
    convert = sub.add_parser("convert", help=CONVERT_HELP, description=CONVERT_HELP + " (needs pyarrow)")
    convert.add_argument(
        "source", type=Path, help="an .hdf5 file, or a LeRobot dataset folder (meta/info.json)"
    )
    convert.add_argument(
        "--out", type=Path, required=True, help="the LeRobot folder, or the .hdf5 file, to write"
    )
    convert.add_argument(
        "--fps", type=int, default=10, help="frames per second recorded in a LeRobot dataset"
    )
    convert.add_argument("--obs-keys", help="from LeRobot: observation features, comma-separated")


def command_convert(args: argparse.Namespace) -> int:
    from fleetmerge.data.lerobot import hdf5_to_lerobot, is_lerobot, lerobot_to_hdf5

    if args.out.exists() and (args.out.is_file() or any(args.out.iterdir())):
        raise SystemExit(f"fleetmerge convert: {args.out} exists; choose another --out")
    if is_lerobot(args.source):
        keys = [k.strip() for k in args.obs_keys.split(",")] if args.obs_keys else None
        lerobot_to_hdf5(args.source, args.out, obs_keys=keys)
    else:
        hdf5_to_lerobot(args.source, args.out, fps=args.fps)
    print(f"wrote {args.out}")
    return 0
