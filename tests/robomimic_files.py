"""robomimic-layout HDF5 files as robomimic writes them (no fleetmerge attributes, ``mask/<filter>``
keys, an image key), for the tests of ``--benchmark hdf5`` in process and on Flower."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np


def robomimic_file(path: Path, robot: int, demos: int = 8, steps: int = 24) -> None:
    """A robomimic-layout file: data/demo_i/{obs/<key>, actions}, mask/train and mask/valid."""
    rng = np.random.default_rng(robot)
    weight = rng.normal(size=(5, 2))
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": f"Lift{robot}"})
        for d in range(demos):
            eef = rng.normal(size=(steps, 3)).astype(np.float32)
            obj = rng.normal(size=(steps, 2)).astype(np.float32)
            group = data.create_group(f"demo_{d}")
            group.attrs["num_samples"] = steps
            group.create_dataset("obs/robot0_eef_pos", data=eef)
            group.create_dataset("obs/object", data=obj)
            group.create_dataset("obs/agentview_image", data=np.zeros((steps, 8, 8, 3), dtype=np.uint8))
            group.create_dataset("actions", data=np.tanh(np.concatenate([eef, obj], 1) @ weight))
        f.create_dataset("mask/train", data=np.array([f"demo_{d}".encode() for d in range(6)]))
        f.create_dataset("mask/valid", data=np.array([b"demo_6", b"demo_7"]))
