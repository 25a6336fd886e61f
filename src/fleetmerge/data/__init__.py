"""Demonstrations on disk (robomimic HDF5), sequence windows for recurrent BC, and partitions.

``hdf5`` reads and writes episodes atomically; ``windows`` turns episodes into padded, masked
training windows; ``partition`` decides which robot holds which items.
"""

from fleetmerge.data.hdf5 import (
    FORMAT_VERSION,
    DatasetError,
    DatasetInfo,
    Episode,
    dataset_info,
    demo_names,
    filter_keys,
    raw_nbytes,
    read_episodes,
    validate_episodes,
    write_episodes,
)
from fleetmerge.data.partition import partition_by_group, partition_dirichlet, partition_iid
from fleetmerge.data.windows import SequenceWindows, WindowBatch, concat_obs

__all__ = [
    "FORMAT_VERSION",
    "DatasetError",
    "DatasetInfo",
    "Episode",
    "SequenceWindows",
    "WindowBatch",
    "concat_obs",
    "dataset_info",
    "demo_names",
    "filter_keys",
    "partition_by_group",
    "partition_dirichlet",
    "partition_iid",
    "raw_nbytes",
    "read_episodes",
    "validate_episodes",
    "write_episodes",
]
