"""Recurrent behaviour-cloning policies (MLP or PointNet encoder): a pure core that is merged, and a thin
wrapper around it."""

from fleetmerge.policies.core import PolicyConfig, RecurrentCore, State
from fleetmerge.policies.normalizer import Normalizer, pool_normalizers
from fleetmerge.policies.numpy_actor import NumpyPolicyActor, UnsupportedPolicy, try_numpy_actor
from fleetmerge.policies.pointnet import PointNetEncoder
from fleetmerge.policies.policy import (
    NumpyActor,
    RecurrentPolicy,
    load_policy,
    save_policy,
    save_tensors_atomic,
    unfinished_writes,
    write_atomic,
    write_json_atomic,
    write_text_atomic,
)

__all__ = [
    "Normalizer",
    "NumpyActor",
    "NumpyPolicyActor",
    "PointNetEncoder",
    "PolicyConfig",
    "RecurrentCore",
    "RecurrentPolicy",
    "State",
    "UnsupportedPolicy",
    "load_policy",
    "pool_normalizers",
    "save_policy",
    "save_tensors_atomic",
    "try_numpy_actor",
    "unfinished_writes",
    "write_atomic",
    "write_json_atomic",
    "write_text_atomic",
]
