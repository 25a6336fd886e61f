"""Paired comparisons of two methods over seeds, and what alignment cost a run (results pages).

Every method of a seed trains on the same robots and batches, so two methods' scores pair seed by
seed. A difference is reported as its mean over seeds with a 95 % confidence interval from
Student's t with ``n - 1`` degrees of freedom (the sample standard deviation, ``ddof = 1``); with
one seed there is no interval.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file
from scipy import stats

from fleetmerge.eval.report import markdown_table

PAIRS: tuple[tuple[str, str], ...] = (
    ("fleet_merge", "fedavg"),
    ("fleet_merge", "git_rebasin"),
    ("git_rebasin", "fedavg"),
    ("oneshot_fleet_merge", "oneshot_fedavg"),
    ("oneshot_fleet_merge", "oneshot_git_rebasin"),
    ("oneshot_git_rebasin", "oneshot_fedavg"),
    ("oneshot_activation_match", "oneshot_fedavg"),
    ("oneshot_activation_match", "oneshot_fleet_merge"),
    ("oneshot_regmean", "oneshot_fedavg"),
    ("oneshot_regmean", "oneshot_git_rebasin"),
    ("oneshot_regmean", "oneshot_fleet_merge"),
    ("oneshot_regmean", "oneshot_activation_match"),
    ("oneshot_fleet_merge_regmean", "oneshot_fedavg"),
    ("oneshot_fleet_merge_regmean", "oneshot_fleet_merge"),
    ("oneshot_fleet_merge_regmean", "oneshot_regmean"),
    ("oneshot_zip_merge", "oneshot_fedavg"),
    ("oneshot_zip_merge", "oneshot_activation_match"),
    ("oneshot_zip_merge", "oneshot_fleet_merge"),
    ("oneshot_zip_merge", "oneshot_regmean"),
    ("oneshot_regmean_sequential", "oneshot_fedavg"),
    ("oneshot_regmean_sequential", "oneshot_regmean"),
    ("oneshot_regmean_sequential", "oneshot_fleet_merge_regmean"),
    ("activation_match", "fedavg"),
    ("regmean", "fedavg"),
    ("regmean", "fleet_merge"),
    ("zip_merge", "fedavg"),
    ("zip_merge", "activation_match"),
)
"""The comparisons a results page makes wherever a run has both methods."""

FEDAVG_KEYS = (
    "benchmark", "preset", "options", "robots", "rounds", "local_steps", "fraction", "start", "seeds",
    "train", "server", "eval_every",
)  # fmt: skip
"""The settings FedAvg's result depends on: two runs that agree on them have the same FedAvg, seed by
seed (every method of a seed trains on the same robots and batches; alignment settings do not enter)."""


def same_fleet(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether two runs' ``config.json`` agree on :data:`FEDAVG_KEYS` (the same robots, batches and
    local models seed by seed, so their methods pair across the runs)."""
    c, o = a.get("config", {}), b.get("config", {})
    return all(k in c and k in o and c[k] == o[k] for k in FEDAVG_KEYS)


POPULATION_STD = "± after a mean is the population standard deviation over seeds (numpy's default, ddof = 0)"
"""What a page's ± is (every generated page says it)."""

STD_NOTE = (
    f"{POPULATION_STD}; the paired differences below give the sample standard deviation (ddof = 1) "
    "and a 95 % confidence interval from Student's t."
)
"""The sentence every generated page states about its spreads."""


@dataclass(frozen=True)
class Paired:
    """``a − b`` over ``n`` seeds: mean, sample std and the 95 % interval (NaN for one seed)."""

    n: int
    mean: float
    std: float
    low: float
    high: float

    @property
    def verdict(self) -> str:
        """``higher`` / ``lower`` when the interval excludes zero, ``equal on every seed`` when every
        difference is exactly zero, else ``not resolved``."""
        if self.n < 2 or math.isnan(self.low):
            return "one seed: no interval"
        if self.mean == 0 and self.std == 0:
            return "equal on every seed"
        if self.low > 0:
            return "higher"
        if self.high < 0:
            return "lower"
        return "not resolved"


def paired_difference(a: Sequence[float], b: Sequence[float], level: float = 0.95) -> Paired:
    """``a − b`` seed by seed (both in the same seed order)."""
    if len(a) != len(b) or not a:
        raise ValueError(f"paired scores need the same seeds, got {len(a)} and {len(b)} values")
    return mean_interval(list(np.subtract(a, b, dtype=float)), level)


def mean_interval(values: Sequence[float], level: float = 0.95) -> Paired:
    """The mean of ``values`` (one per seed), their sample std and the mean's Student-t interval."""
    if not len(values):
        raise ValueError("an interval needs at least one value")
    gains = np.asarray(values, dtype=float)
    n, mean = len(gains), float(gains.mean())
    if n < 2:
        return Paired(n, mean, math.nan, math.nan, math.nan)
    std = float(gains.std(ddof=1))
    half = float(stats.t.ppf(0.5 + level / 2, n - 1)) * std / math.sqrt(n)
    return Paired(n, mean, std, mean - half, mean + half)


def signed(value: float) -> str:
    """``value`` to 3 decimals with its sign; a rounding error's -1e-18 reads +0.000, not -0.000."""
    return f"{round(value, 3) + 0.0:+.3f}"


@dataclass(frozen=True)
class Comparison:
    """Method ``a`` of run ``run`` against method ``b`` of run ``other`` (``None``: the same run)."""

    run: str
    a: str
    b: str
    other: str | None
    paired: Paired

    @property
    def label(self) -> str:
        return f"{self.a} − {self.b}" + (f" of `{self.other}`" if self.other else "")


def comparisons(runs: Sequence[tuple[str, dict[str, Any], dict[str, Any]]]) -> list[Comparison]:
    """Every comparison a page makes: each run's own :data:`PAIRS`; for a variant run (one without
    FedAvg), its FLEET-MERGE against a same-fleet run's FedAvg and against that run's FLEET-MERGE
    (the variant's settings against the other's), seed by seed."""
    out = []
    for name, summary, config in runs:
        own = {m: v["per_seed"] for m, v in summary["methods"].items() if "per_seed" in v}
        for a, b in PAIRS:
            if a in own and b in own:
                out.append(Comparison(name, a, b, None, paired_difference(own[a], own[b])))
        if "fedavg" in own or "oneshot_fedavg" in own:
            continue
        for other, other_summary, other_config in runs:
            theirs = {m: v["per_seed"] for m, v in other_summary["methods"].items() if "per_seed" in v}
            base = "fedavg" in theirs or "oneshot_fedavg" in theirs  # a base run, not another variant
            if other == name or not base or not same_fleet(config, other_config):
                continue
            for a in ("fleet_merge", "oneshot_fleet_merge"):
                for b in (a.replace("fleet_merge", "fedavg"), a):
                    if a in own and b in theirs and len(own[a]) == len(theirs[b]):
                        out.append(Comparison(name, a, b, other, paired_difference(own[a], theirs[b])))
    return out


def paired_rows(runs: Sequence[tuple[str, dict[str, Any], dict[str, Any]]]) -> list[list[str]]:
    """One row per comparison of :func:`comparisons` (with per-seed scores)."""
    rows = []
    for c in comparisons(runs):
        d = c.paired
        interval = "–" if d.n < 2 else f"[{signed(d.low)}, {signed(d.high)}]"
        spread = "–" if d.n < 2 else f"{d.std:.3f}"
        rows.append([f"`{c.run}`", c.label, str(d.n), signed(d.mean), spread, interval, d.verdict])
    return rows


def paired_table(runs: Sequence[tuple[str, dict[str, Any], dict[str, Any]]]) -> list[str]:
    """Markdown lines of :func:`paired_rows` (empty when no run has a pair)."""
    rows = paired_rows(runs)
    if not rows:
        return []
    header = ["run", "difference", "seeds", "mean", "sample std", "95 % CI", "verdict"]
    return [
        "Paired differences (seed by seed; the verdict says whether the 95 % interval excludes zero):",
        "",
        markdown_table(header, rows),
        "",
    ]


def alignment_cost(run_dir: Path, summary: dict[str, Any]) -> dict[str, Any] | None:
    """FLEET-MERGE's iterative cost against FedAvg's in one run: the wall-time ratio, the fraction of
    robot alignments skipped, and whether the final global weights equal FedAvg's bit for bit on
    every seed (``None`` when the run lacks either method)."""
    methods = summary["methods"]
    if "fleet_merge" not in methods or "fedavg" not in methods:
        return None
    skipped: list[float] = []
    rounds: dict[str, list[float]] = {"fedavg": [], "fleet_merge": []}
    metrics = Path(run_dir) / "metrics.jsonl"
    for line in metrics.read_text().splitlines() if metrics.exists() else []:
        record = json.loads(line)
        if record.get("method") == "fleet_merge" and "align/skipped" in record:
            skipped.append(float(record["align/skipped"]))
        if record.get("method") in rounds and "wall_s" in record:
            rounds[record["method"]].append(float(record["wall_s"]))
    medians = {m: float(np.median(v)) if v else math.nan for m, v in rounds.items()}
    return {
        "ratio": methods["fleet_merge"]["wall_s"] / max(methods["fedavg"]["wall_s"], 1e-9),
        "median_ratio": medians["fleet_merge"] / medians["fedavg"] if medians["fedavg"] > 0 else math.nan,
        "fedavg_s": methods["fedavg"]["wall_s"],
        "fleet_merge_s": methods["fleet_merge"]["wall_s"],
        "skipped": float(np.mean(skipped)) if skipped else None,
        "identical": _same_final_weights(Path(run_dir), summary),
    }


def final_fingerprint(run_dir: Path, summary: dict[str, Any], method: str) -> tuple[str, ...] | None:
    """A digest of ``method``'s last global model on each seed (key, dtype, shape and bytes of every
    tensor), or ``None`` when a seed kept no round of it: two methods whose fingerprints are equal
    returned the same weights, tensor by tensor, on every seed."""
    digests = []
    for seed in summary["seeds"]:
        last = sorted((Path(run_dir) / "state" / f"seed_{seed}" / method).glob("round_*.safetensors"))
        if not last:
            return None
        tensors = load_file(str(last[-1]))
        digest = hashlib.sha256()
        for key in sorted(tensors):
            tensor = tensors[key].contiguous()
            digest.update(f"{key}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
            digest.update(tensor.view(-1).view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
        digests.append(digest.hexdigest())
    return tuple(digests)


def _same_final_weights(run_dir: Path, summary: dict[str, Any]) -> bool | None:
    """Whether FLEET-MERGE's last global model equals FedAvg's, tensor by tensor, on every seed."""
    pair = [final_fingerprint(run_dir, summary, method) for method in ("fedavg", "fleet_merge")]
    return None if None in pair else pair[0] == pair[1]


def identical_groups(
    run_dirs: Sequence[Path], runs: Sequence[tuple[str, dict[str, Any], dict[str, Any]]]
) -> list[str]:
    """The iterative methods, across the page's runs of one fleet and seeds (:data:`FEDAVG_KEYS`),
    whose last global models are one another's bit for bit on every seed, each group as
    ``"`run` method = `run` method ..."`` (FedAvg, the same in every run of a fleet, named once)."""
    groups: dict[tuple[Any, ...], list[str]] = {}
    for run_dir, (name, summary, config) in zip(run_dirs, runs, strict=True):
        for method in summary["methods"]:
            found = final_fingerprint(Path(run_dir), summary, method)
            if found is None:
                continue
            fleet = json.dumps(
                {k: config.get("config", {}).get(k) for k in FEDAVG_KEYS}, sort_keys=True, default=str
            )
            members = groups.setdefault((fleet, tuple(summary["seeds"]), found), [])
            if method == "fedavg" and any(m.endswith(" fedavg") for m in members):
                continue  # FedAvg is the same in every run of one fleet: that is how runs pair
            members.append(f"`{name}` {method}")
    return [" = ".join(members) for members in groups.values() if len(members) > 1]


def identical_weights(same: Sequence[str]) -> list[str]:
    """Markdown lines listing :func:`identical_groups` (empty when no method returned another's)."""
    if not same:
        return []
    return [
        "Identical final weights (the last global model of each, tensor by tensor, on every seed: one "
        "merge under several names):",
        "",
        *(f"- {line}" for line in same),
        "",
    ]


Costs = Sequence[dict[str, Any] | None]
""":func:`alignment_cost` of each run on a page, in the page's order (read once per page)."""


def cost_table(runs: Sequence[tuple[str, dict[str, Any], dict[str, Any]]], costs: Costs) -> list[str]:
    """Markdown lines: per run with both methods, FLEET-MERGE's iterative wall time over FedAvg's."""
    rows = []
    for (name, _, _), cost in zip(runs, costs, strict=True):
        if cost is None:
            continue
        skipped = "–" if cost["skipped"] is None else f"{cost['skipped']:.0%}"
        same = {True: "yes", False: "no", None: "–"}[cost["identical"]]
        rows.append(
            [
                f"`{name}`",
                f"{cost['fedavg_s']:.1f}",
                f"{cost['fleet_merge_s']:.1f}",
                f"{cost['ratio']:.2f}",
                f"{cost['median_ratio']:.2f}",
                skipped,
                same,
            ]
        )
    if not rows:
        return []
    header = [
        "run",
        "FedAvg s",
        "FLEET-MERGE s",
        "ratio",
        "ratio of median rounds",
        "robot alignments skipped",
        "same weights as FedAvg",
    ]
    return [
        "Cost of iterative FLEET-MERGE against FedAvg in the same run (wall seconds of the rounds, mean "
        "over seeds, and the ratio of the two methods' median round, which a busy machine's spikes move "
        "less; skipped: the robots whose weight-matching start was the identity, so no soft step "
        "ran; same weights: the last global model equals FedAvg's bit for bit on every seed):",
        "",
        markdown_table(header, rows),
        "",
    ]


def plain_words(
    runs: Sequence[tuple[str, dict[str, Any], dict[str, Any]]], costs: Costs, identical: Sequence[str] = ()
) -> list[str]:
    """A page's opening paragraph, generated: where an aligning merger beats FedAvg with a 95 %
    interval above zero, where it falls below, where the seeds do not resolve it, and where
    FLEET-MERGE returned FedAvg's weights bit for bit (nothing to align: FedAvg is enough)."""
    groups: dict[str, list[str]] = {"higher": [], "lower": [], "not resolved": []}
    for c in comparisons(runs):
        d = c.paired
        if not c.b.endswith("fedavg") or d.verdict not in groups:  # with FedAvg; resolved or not
            continue
        interval = f"95 % CI [{signed(d.low)}, {signed(d.high)}]"
        where = f"`{c.run}`" + (f" against the FedAvg of `{c.other}`" if c.other else "")
        groups[d.verdict].append(f"{c.a} in {where} ({signed(d.mean)}, {interval}, {d.n} seeds)")
    same = [f"`{name}`" for (name, _, _), cost in zip(runs, costs, strict=True) if cost and cost["identical"]]
    lines = []
    wording = {
        "higher": "Alignment beats FedAvg (the interval lies above zero): ",
        "lower": "Alignment falls below FedAvg (the interval lies below zero): ",
        "not resolved": "No difference from FedAvg that the seeds resolve (the interval holds zero): ",
    }
    for verdict, text in wording.items():
        lines.append(text + ("; ".join(groups[verdict]) if groups[verdict] else "none") + ".")
    lines.append(
        "FedAvg is enough where the robots start each round from the broadcast model: FLEET-MERGE "
        "returned FedAvg's weights bit for bit in "
        + (", ".join(same) if same else "no run on this page")
        + "."
    )
    others = [group for group in identical if " fedavg" not in group]  # those with FedAvg: just above
    if others:
        lines.append(
            "One merge under several names (the same final weights on every seed): " + "; ".join(others) + "."
        )
    return [
        "In plain words (generated from the paired differences below):",
        "",
        *(f"- {x}" for x in lines),
        "",
    ]
