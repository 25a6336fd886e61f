"""What one Flower run of the fleet needs, carried as Flower user config (flat str/int/float/bool)."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from fleetmerge.fleet.config import FLOWER_METHODS, FleetConfig


@dataclass(frozen=True)
class FlowerSettings:
    """One seed and one iterative method of a fleet run, on Flower."""

    config: FleetConfig
    """The fleet run's resolved configuration (the same as ``fleetmerge run`` would use)."""
    seed: int
    """Which of ``config.seeds`` this Flower run computes."""
    method: str
    """Iterative merge method: one of :data:`fleetmerge.fleet.config.FLOWER_METHODS`."""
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
    reply_poll: float = 0.0
    """Seconds between the server's looks for a round's replies (0: fleetmerge's default, 5 ms on
    the simulation engine and 0.1 s deployed; Flower's own grids wait 0.1 s and 3 s)."""

    def __post_init__(self) -> None:
        if self.method not in FLOWER_METHODS:
            hint = (
                ": the zip's steps move models between the server and the robots within a round; it "
                "runs in-process (fleetmerge run)"
                if self.method == "zip_merge"
                else ""
            )
            raise ValueError(
                f"Flower runs iterative methods {list(FLOWER_METHODS)}, got {self.method!r}{hint}"
            )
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
        if not (math.isfinite(self.reply_poll) and self.reply_poll >= 0):
            raise ValueError(f"reply_poll must be >= 0 seconds (0: the default), got {self.reply_poll}")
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
        """Flat Flower run config (``--run-config`` / ``[tool.flwr.app.config]``): the Flower settings
        as ``min-robots = 1``, the fleet's configuration as ``fleet.rounds = 10``,
        ``fleet.local-steps = 50``, ``fleet.train.lr = 0.001``, ``fleet.options.alpha = 0.3``
        (docs/flower.md, "Run config"), so that ``flwr run . --run-config 'fleet.rounds=5'`` changes
        one setting."""
        values: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "config"}
        flat = {k.replace("_", "-"): v for k, v in values.items()}
        return flat | {f"fleet.{k.replace('_', '-')}": v for k, v in flatten(self.config.to_json()).items()}

    @staticmethod
    def from_user_config(user: Mapping[str, Any]) -> FlowerSettings:
        """The inverse of :meth:`to_user_config`; unknown keys raise with the known ones listed.
        (A run config of an earlier fleetmerge, with the whole configuration as one JSON string under
        ``config``, is read too; flat ``fleet.*`` keys then override it.)"""
        known = {f.name for f in fields(FlowerSettings)}
        values = {k.replace("-", "_"): v for k, v in user.items() if not k.startswith("fleet.")}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown fleetmerge run config keys {unknown}; known: {sorted(known)}")
        base = json.loads(str(values["config"])) if "config" in values else FleetConfig().to_json()
        fleet = {
            k.removeprefix("fleet.").replace("-", "_"): v for k, v in user.items() if k.startswith("fleet.")
        }
        values["config"] = FleetConfig.from_json(unflatten(fleet, base))
        values["seed"] = int(values["seed"])
        return FlowerSettings(**values)

    def with_(self, **changes: Any) -> FlowerSettings:
        return replace(self, **changes)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


NONE = "none"
"""A Flower run config has no null: a setting that is ``None`` travels as this string."""


def flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, str | int | float | bool]:
    """A configuration's JSON as flat keys (``train.lr``); lists as comma-joined strings where
    their items are plain (``methods = "fedavg,fleet_merge"``), else as JSON; ``None`` as ``"none"``."""
    out: dict[str, str | int | float | bool] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out |= flatten(value, name + ".")
        elif isinstance(value, list | tuple):
            plain = all(isinstance(x, str | int | float) and not isinstance(x, bool) for x in value)
            out[name] = ",".join(map(str, value)) if plain and value else json.dumps(list(value))
        else:
            out[name] = NONE if value is None else value
    return out


def unflatten(flat: Mapping[str, Any], base: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` (a configuration's JSON) with the flat keys of :func:`flatten` applied; a value is
    read back as the type ``base`` holds at its place (a list from its comma-joined or JSON string, an
    int from ``"3"``), and an unknown key raises naming the known ones."""
    out: dict[str, Any] = json.loads(json.dumps(base))
    for key, value in flat.items():
        *parents, leaf = key.split(".")
        node = out
        for part in parents:
            if not isinstance(node.get(part), dict):
                raise ValueError(
                    f"unknown run config key fleet.{key.replace('_', '-')}: {part} is not a section"
                )
            node = node[part]
        if parents == ["options"]:
            node[leaf] = None if value == NONE else value
            continue
        if leaf not in node:
            known = sorted(k.replace("_", "-") for k in flatten(out))
            raise ValueError(
                f"unknown run config key fleet.{key.replace('_', '-')}; the fleet's settings are {known}"
            )
        node[leaf] = parsed(value, node[leaf])
    return out


def parsed(value: Any, like: Any) -> Any:
    """A flat run-config ``value`` as the type of ``like`` (the setting's value in the base)."""
    if value == NONE and not isinstance(like, str):
        return None
    if isinstance(like, list):
        if isinstance(value, str) and value.startswith("["):
            return json.loads(value)
        items = [x for x in str(value).split(",") if x != ""]
        kind = type(like[0]) if like else str
        return [kind(x) for x in items]
    if isinstance(like, bool) or isinstance(value, bool):
        return value if isinstance(value, bool) else str(value).lower() in ("1", "true")
    if isinstance(like, int) and isinstance(value, str):
        return int(value)
    if isinstance(like, float) and isinstance(value, str | int):
        return float(value)
    return value
