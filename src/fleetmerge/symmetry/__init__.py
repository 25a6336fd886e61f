"""What may be permuted: permutation specs of recurrent and feed-forward policies."""

from fleetmerge.symmetry.derive import check_invariance, spec_for
from fleetmerge.symmetry.soft import apply_soft_permutation, perm_to_matrix
from fleetmerge.symmetry.spec import (
    AxisPerm,
    PermutationSpec,
    SpecError,
    apply_permutation,
    compose_perms,
    identity_perms,
    inverse_perms,
    is_identity,
    moved_fraction,
    random_perms,
    validate_spec,
)

__all__ = [
    "AxisPerm",
    "PermutationSpec",
    "SpecError",
    "apply_permutation",
    "apply_soft_permutation",
    "check_invariance",
    "compose_perms",
    "identity_perms",
    "inverse_perms",
    "is_identity",
    "moved_fraction",
    "perm_to_matrix",
    "random_perms",
    "spec_for",
    "validate_spec",
]
