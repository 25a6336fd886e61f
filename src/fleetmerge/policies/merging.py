"""Merge saved policies (``fleetmerge merge``): the files, their normalisers, any data-free merger.

Policies trained apart usually normalise with their own moments. Weights are comparable only in
one normalisation, so :func:`renormalised` first re-expresses every policy in the pooled moments
of all of them, exactly: an affine change of the observation normalisation folds into the first
layer (``W x_i + c`` with ``x_i = a ⊙ x + b`` is ``(W diag a) x + (W b + c)``) and one of the action
normalisation into the output layer, so the policy acts exactly as before. Then the cores are
merged by a merger of :data:`fleetmerge.merge.MERGERS` that needs no data (FedAvg, Git Re-Basin,
data-free FLEET-MERGE); the probe mergers need each robot's data and run in a fleet instead.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch

from fleetmerge.merge import MERGERS
from fleetmerge.policies.core import RecurrentCore
from fleetmerge.policies.normalizer import Normalizer, pool_normalizers
from fleetmerge.policies.policy import RecurrentPolicy

__all__ = ["DATA_FREE", "PolicyMergeError", "merge_policies", "renormalised"]

DATA_FREE = ("fedavg", "git_rebasin", "fleet_merge")
"""Mergers that merge saved policies without any robot's data."""


class PolicyMergeError(ValueError):
    """Saved policies that cannot be merged, and why."""


def _first_and_last(core: RecurrentCore) -> tuple[str, str]:
    """The state-dict keys of the first layer that reads the observation and of the output layer."""
    if core.config.encoder_type != "mlp":
        raise PolicyMergeError(
            f"a {core.config.encoder_type} encoder reads its observation per point: a change of "
            "normalisation does not fold into its first layer; merge policies saved with one normaliser"
        )
    if core.config.mixture:
        raise PolicyMergeError(
            "a mixture head's scales and logits do not fold an action normalisation; merge policies "
            "saved with one action normaliser"
        )
    keys = [k for k, v in core.state_dict().items() if k.endswith("weight") and v.dim() == 2]
    first = keys[0] if core.config.encoder else "rnn.weight_ih_l0"
    last = [k for k in keys if k.startswith("head.")][-1]
    return first, last


def renormalised(
    policy: RecurrentPolicy, obs_norm: Normalizer, act_norm: Normalizer | None
) -> RecurrentPolicy:
    """``policy`` re-expressed in ``obs_norm`` (and ``act_norm``): the same actions for the same
    observations, its first and output layers absorbing the change."""
    core = RecurrentCore(policy.config)
    params = {k: v.detach().clone().double() for k, v in policy.core.state_dict().items()}
    first, last = _first_and_last(core)
    scale = obs_norm.std.double() / policy.obs_norm.std.double()  # x_i = scale * x + shift
    shift = (obs_norm.mean.double() - policy.obs_norm.mean.double()) / policy.obs_norm.std.double()
    weight = params[first]
    bias_key = first.replace("weight", "bias")
    params[bias_key] = params[bias_key] + weight @ shift
    params[first] = weight * scale[None, :]
    if policy.act_norm is not None and act_norm is not None:
        old, new = policy.act_norm, act_norm  # y = (y_i * old.std + old.mean - new.mean) / new.std
        ratio = old.std.double() / new.std.double()
        offset = (old.mean.double() - new.mean.double()) / new.std.double()
        out_bias = last.replace("weight", "bias")
        params[last] = params[last] * ratio[:, None]
        params[out_bias] = params[out_bias] * ratio + offset
        if "log_std" in params:  # a Gaussian head's spread, in the new action units
            params["log_std"] = params["log_std"] + ratio.log()
    dtypes = {k: v.dtype for k, v in policy.core.state_dict().items()}
    core.load_state_dict({k: v.to(dtypes[k]) for k, v in params.items()})
    core.eval()
    return RecurrentPolicy(
        core.to(policy.device), obs_norm, act_norm if policy.act_norm is not None else None
    )


def _same(a: Normalizer | None, b: Normalizer | None) -> bool:
    if a is None or b is None:
        return a is b
    return torch.equal(a.mean, b.mean) and torch.equal(a.std, b.std)


@dataclass(frozen=True)
class MergedPolicy:
    """The merged policy and what the merge did."""

    policy: RecurrentPolicy
    info: dict[str, Any]


def merge_policies(
    policies: Sequence[RecurrentPolicy],
    method: str = "fleet_merge",
    weights: Sequence[float] | None = None,
    **options: Any,
) -> MergedPolicy:
    """One policy from ``policies`` (same architecture): re-expressed in their pooled moments,
    then merged by ``method`` with ``options``. ``weights`` default to each observation
    normaliser's sample count."""
    if len(policies) < 2:
        raise PolicyMergeError(f"merging needs at least two policies, got {len(policies)}")
    if method not in DATA_FREE:
        known = ", ".join(DATA_FREE)
        hint = " (it reads each robot's data: run it in a fleet, e.g. --methods oneshot_regmean)"
        raise PolicyMergeError(f"{method!r} cannot merge saved policies{hint if method in MERGERS else ''}; "
                               f"choose one of {known}")  # fmt: skip
    first = policies[0].config
    for i, p in enumerate(policies[1:], start=1):
        if p.config != first:
            raise PolicyMergeError(
                f"policy {i} has another architecture than policy 0 ({p.config} vs {first})"
            )
        if (p.act_norm is None) != (policies[0].act_norm is None):
            raise PolicyMergeError(f"policy {i} and policy 0 disagree on whether actions are normalised")
    obs_norm = pool_normalizers([p.obs_norm for p in policies])
    acts = [p.act_norm for p in policies if p.act_norm is not None]
    act_norm = pool_normalizers(acts) if len(acts) == len(policies) else None
    same = [_same(p.obs_norm, obs_norm) and _same(p.act_norm, act_norm) for p in policies]
    common = [p if ok else renormalised(p, obs_norm, act_norm) for p, ok in zip(policies, same, strict=True)]
    if weights is None:
        weights = [float(max(1, p.obs_norm.count)) for p in policies]
    if len(weights) != len(policies):
        raise PolicyMergeError(f"{len(weights)} weights for {len(policies)} policies")
    core = RecurrentCore(first)
    spec = core.permutation_spec()
    models = [{k: v.detach().cpu() for k, v in p.core.state_dict().items()} for p in common]
    result = MERGERS[method](spec, models, list(weights), **options)
    core.load_state_dict(result.params)
    core.eval()
    info = {
        "method": method,
        "weights": list(weights),
        "renormalised": sum(not ok for ok in same),
        **result.info,
    }
    return MergedPolicy(RecurrentPolicy(core, obs_norm, act_norm), info)
