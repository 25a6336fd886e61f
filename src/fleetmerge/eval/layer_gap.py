"""Where a merge loses a robot's policy: every linear map compared on the robot's own data.

For one robot, its own policy (aligned to the merge's unit order, so both compute in the same
coordinates) and the merged policy are run over the same windows of the robot's data
(:func:`fleetmerge.fleet.probes.robot_probe`). For every 2-D weight of the policy and its bias
(encoder layers, each recurrent layer's ``weight_ih`` on ``x_t`` and ``weight_hh`` on ``h_{t-1}``,
the head), the share of that map's output variance on the robot's data which the merge does not
reproduce is measured twice:

- **one layer**: the merged map fed the inputs the robot's own policy gives it. This is what a
  least-squares merge (RegMean) minimises; zero means one map serves this robot as its own did.
- **propagated**: the merged map fed the inputs the merged policy itself gives it. At the head this
  is the action error; its excess over the one-layer share is the error handed on by the layers
  (and, in a recurrent layer, the time steps) before it.

Both are ``‖ŷ − y‖² / ‖y − ȳ‖²`` summed over the map's outputs, with ``y`` the robot's own map on its
own inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

from fleetmerge.merge import Probe
from fleetmerge.merge.sequential import map_output
from fleetmerge.symmetry.spec import Params

__all__ = ["LayerGap", "layer_gaps"]


@dataclass(frozen=True)
class LayerGap:
    """One linear map's unreproduced share of its output variance on one robot's data."""

    one_layer: float
    propagated: float


def layer_gaps(own: Params, merged: Params, probe: Probe) -> dict[str, LayerGap]:
    """Every linear map's :class:`LayerGap` (in the order the policy applies them) between a robot's
    ``own`` policy, already in ``merged``'s unit order, and ``merged``, on the windows ``probe`` runs
    (the robot's own data)."""
    own_trace, merged_trace = probe(own), probe(merged)
    if set(own_trace.inputs) != set(merged_trace.inputs):
        raise ValueError("the two policies' probes saw different maps: they are not the same architecture")
    out = {}
    for key, x_own in own_trace.inputs.items():
        y = map_output(own, key, x_own)
        spread = float(((y - y.mean(dim=0)) ** 2).sum())
        if spread == 0.0:
            continue  # a map whose output does not vary on this data: no share to measure
        one = float(((map_output(merged, key, x_own) - y) ** 2).sum()) / spread
        prop = float(((map_output(merged, key, merged_trace.inputs[key]) - y) ** 2).sum()) / spread
        out[key] = LayerGap(one, prop)
    return out
