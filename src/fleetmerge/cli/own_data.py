"""``--data``, ``--obs-keys`` and ``--filter-key``: your own demonstrations (``--benchmark hdf5``)."""

from __future__ import annotations

import argparse

__all__ = ["add_own_data_options", "own_data"]


def add_own_data_options(what: argparse._ArgumentGroup) -> None:
    """The flags of ``--benchmark hdf5``'s options."""
    what.add_argument(
        "--data",
        help="--benchmark hdf5: your demonstrations, one robomimic-layout HDF5 file or LeRobot dataset "
        "folder per robot (a directory of them, or a,b,...); the same as --option data=...",
    )
    what.add_argument(
        "--obs-keys", help="--benchmark hdf5: observation keys, comma-separated (default: every key)"
    )
    what.add_argument("--filter-key", help="--benchmark hdf5: robomimic's mask/<key> of the training demos")


def own_data(args: argparse.Namespace, options: dict[str, object]) -> None:
    """The flags as the hdf5 benchmark's options (refused with any other benchmark)."""
    given = {key: getattr(args, key, None) for key in ("data", "obs_keys", "filter_key")}
    given = {k: v for k, v in given.items() if v is not None}
    if given and args.benchmark != "hdf5":
        flags = ", ".join("--" + k.replace("_", "-") for k in given)
        raise ValueError(f"{flags} read your own demonstrations: add --benchmark hdf5")
    options.update(given)
