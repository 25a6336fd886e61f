"""What one Flower run of the fleet needs, carried as Flower user config (flat str/int/float/bool)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from fleetmerge.fleet.config import MERGE_METHODS, FleetConfig


@dataclass(frozen=True)
class FlowerSettings:
    """One seed and one iterative method of a fleet run, on Flower."""

    config: FleetConfig
    """The fleet run's resolved configuration (the same as ``fleetmerge run`` would use)."""
    seed: int
    """Which of ``config.seeds`` this Flower run computes."""
    method: str
    """Iterative merge method: fedavg, git_rebasin or fleet_merge."""
    out: str
    """Run directory on the server (checkpoints under ``out/state``)."""
    cache: str
    """Dataset cache for nodes that hold a benchmark partition (``partition-id``) and for evaluation."""
    min_robots: int = 1
    """A round merges when at least this many valid updates arrive; otherwise the anchor is kept."""
    round_timeout: float = 600.0
    """Seconds the server waits for a round's replies (a robot that never answers is dropped)."""
    connect_timeout: float = 300.0
    """Seconds the server waits for every robot of the fleet to connect before round 1."""
    fraction_evaluate: float = 0.0
    """Fraction of nodes asked to run the evaluate handler every round (0: central evaluation only)."""
    central_eval: bool = True
    """Evaluate the global model on the benchmark's held-out split on the server."""
    dp_noise: float = -1.0
    """Server-side fixed-clipping DP noise multiplier (negative: DP off)."""
    dp_clip: float = 10.0
    """Server-side DP clipping norm of each update ``params - anchor``."""

    def __post_init__(self) -> None:
        if self.method not in MERGE_METHODS:
            raise ValueError(f"Flower runs iterative methods {list(MERGE_METHODS)}, got {self.method!r}")
        if self.seed not in self.config.seeds:
            raise ValueError(f"seed {self.seed} is not one of the run's seeds {list(self.config.seeds)}")
        if self.config.round_anchor != "broadcast":
            raise ValueError(
                "the Flower strategy aligns each update to the broadcast model; --round-anchor fresh "
                "runs in-process (fleetmerge run)"
            )
        if self.config.start != "shared":
            raise ValueError(
                "Flower rounds start every robot from the server's global policy; --start independent "
                "runs in-process (fleetmerge run)"
            )
        if self.min_robots < 1:
            raise ValueError(f"min_robots must be >= 1, got {self.min_robots}")
        if self.connect_timeout <= 0 or self.round_timeout <= 0:
            raise ValueError(
                f"connect_timeout and round_timeout must be positive seconds, got {self.connect_timeout} "
                f"and {self.round_timeout}"
            )
        if self.dp_noise >= 0 and self.config.compress.active:
            raise ValueError(
                "server-side DP clips and noises float32 updates, and compressed replies carry encoded "
                "deltas: run DP with --compress none"
            )
        if self.dp_noise >= 0 and self.config.server.active:
            raise ValueError(
                "server-side DP noises the merged weights, and a server optimiser would act on the "
                "un-noised merge before it: run DP with --server-opt none"
            )

    def key(self, *parts: object) -> str:
        """A :class:`RunStore` name, the same layout as the in-process fleet (``seed_0/fedavg/...``)."""
        return "/".join([f"seed_{self.seed}", *map(str, parts)])

    def to_user_config(self) -> dict[str, str | int | float | bool]:
        """Flat Flower run config (``--run-config`` / ``[tool.flwr.app.config]``)."""
        values: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "config"}
        values["config"] = json.dumps(self.config.to_json(), sort_keys=True)
        return {k.replace("_", "-"): v for k, v in values.items()}

    @staticmethod
    def from_user_config(user: Mapping[str, Any]) -> FlowerSettings:
        """The inverse of :meth:`to_user_config`; unknown keys raise with the known ones listed."""
        known = {f.name for f in fields(FlowerSettings)}
        values = {k.replace("-", "_"): v for k, v in user.items()}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown fleetmerge run config keys {unknown}; known: {sorted(known)}")
        values["config"] = FleetConfig.from_json(json.loads(str(values["config"])))
        values["seed"] = int(values["seed"])
        return FlowerSettings(**values)

    def with_(self, **changes: Any) -> FlowerSettings:
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)
