"""How models are aligned and combined: plain functions over state dicts.

Every merger has the signature ``merger(spec, models, weights=None, **options) -> MergeResult``;
:data:`MERGERS` is the one registry of them.

Names are imported on first use (PEP 562), so that reading the settings
(``fleetmerge.merge.settings.AlignConfig``) does not import torch: the command line builds its
options from them, and ``fleetmerge --help`` stays fast.
"""

from __future__ import annotations

import importlib
import sys
import types
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fleetmerge.merge.activations import (  # noqa: F401
        Probe,
        Trace,
        activation_match,
        fleet_merge_regmean,
        regmean,
    )
    from fleetmerge.merge.alignment import Alignment, LossFn, aligned_model, soft_align, start_perms
    from fleetmerge.merge.average import fedavg, interpolate, weighted_average
    from fleetmerge.merge.barrier import BarrierCurve, barrier
    from fleetmerge.merge.fleet_merge import fleet_merge
    from fleetmerge.merge.matching import matching_objective, weight_matching
    from fleetmerge.merge.rebasin import git_rebasin
    from fleetmerge.merge.result import MergeInputError, MergeResult, check_models
    from fleetmerge.merge.robust import aligned_models, robust_average
    from fleetmerge.merge.sequential import regmean_sequential
    from fleetmerge.merge.settings import AlignConfig
    from fleetmerge.merge.sinkhorn import SinkhornWarmStart, sinkhorn, sinkhorn_unrolled
    from fleetmerge.merge.zipping import zip_merge

    Merger = Callable[..., MergeResult]
    MERGERS: Mapping[str, Merger]

HOMES = {
    "activations": ("Probe", "Trace", "activation_match", "fleet_merge_regmean", "regmean"),
    "alignment": ("Alignment", "LossFn", "aligned_model", "soft_align", "start_perms"),
    "average": ("fedavg", "interpolate", "weighted_average"),
    "barrier": ("BarrierCurve", "barrier"),
    "fleet_merge": ("fleet_merge",),
    "matching": ("matching_objective", "weight_matching"),
    "rebasin": ("git_rebasin",),
    "result": ("MergeInputError", "MergeResult", "check_models"),
    "robust": ("aligned_models", "robust_average"),
    "sequential": ("regmean_sequential",),
    "settings": ("AlignConfig",),
    "sinkhorn": ("SinkhornWarmStart", "sinkhorn", "sinkhorn_unrolled"),
    "zipping": ("zip_merge",),
}
"""Module (under ``fleetmerge.merge``) -> the public names it defines."""

_MODULE_OF = {name: module for module, names in HOMES.items() for name in names}

SHADOWED = frozenset(module for module, names in HOMES.items() if module in names)
"""Functions named as the module that defines them (``fleet_merge``, ``sinkhorn``, ``barrier``)."""


class _Package(types.ModuleType):
    """``fleetmerge.merge`` itself. Importing a submodule sets it as an attribute of its package, so
    once anything had imported ``fleetmerge.merge.sinkhorn``, ``from fleetmerge.merge import
    sinkhorn`` gave the module, not the function (the lazy names above are looked up only when
    missing). The package keeps the function under such a name, as its eager imports once did."""

    def __setattr__(self, name: str, value: Any) -> None:
        if name in SHADOWED and isinstance(value, types.ModuleType):
            value = getattr(value, name)  # the function the package exports, not its module
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


def __getattr__(name: str) -> Any:
    if name == "MERGERS":
        value: Any = {
            "fedavg": __getattr__("fedavg"),
            "git_rebasin": __getattr__("git_rebasin"),
            "fleet_merge": __getattr__("fleet_merge"),
            "activation_match": __getattr__("activation_match"),
            "regmean": __getattr__("regmean"),
            "fleet_merge_regmean": __getattr__("fleet_merge_regmean"),
            "zip_merge": __getattr__("zip_merge"),
            "regmean_sequential": __getattr__("regmean_sequential"),
        }
    elif name == "Merger":
        value = Callable[..., __getattr__("MergeResult")]
    elif name in _MODULE_OF:
        value = getattr(importlib.import_module(f"fleetmerge.merge.{_MODULE_OF[name]}"), name)
    else:
        raise AttributeError(f"module 'fleetmerge.merge' has no attribute {name!r}")
    globals()[name] = value
    return value


def get_merger(name: str) -> Merger:
    """The merger called ``name``; an unknown name lists the valid ones."""
    mergers: Mapping[str, Merger] = __getattr__("MERGERS")
    try:
        return mergers[name]
    except KeyError:
        raise ValueError(f"unknown merger {name!r}; choose one of {sorted(mergers)}") from None


__all__ = [
    "MERGERS",
    "AlignConfig",
    "Alignment",
    "BarrierCurve",
    "LossFn",
    "MergeInputError",
    "MergeResult",
    "Merger",
    "SinkhornWarmStart",
    "aligned_model",
    "aligned_models",
    "barrier",
    "check_models",
    "fedavg",
    "fleet_merge",
    "get_merger",
    "git_rebasin",
    "interpolate",
    "matching_objective",
    "regmean_sequential",
    "robust_average",
    "sinkhorn",
    "sinkhorn_unrolled",
    "soft_align",
    "start_perms",
    "weight_matching",
    "weighted_average",
    "zip_merge",
]
