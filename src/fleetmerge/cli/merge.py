"""``fleetmerge merge``: one policy from saved policy directories, by any data-free merger."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

__all__ = ["add_merge_parser", "command_merge"]

MERGE_HELP = "merge saved policies (policy directories: config.json + model.safetensors) into one"


def add_merge_parser(sub: Any) -> None:
    merge = sub.add_parser("merge", help=MERGE_HELP, description=MERGE_HELP + (
        ". Policies normalised with different moments are first re-expressed, exactly, in their pooled "
        "moments. A run writes every method's final policy under <run>/policies/."))  # fmt: skip
    merge.add_argument("policies", type=Path, nargs="+", help="policy directories (two or more)")
    merge.add_argument(
        "--method", default="fleet_merge", choices=("fedavg", "git_rebasin", "fleet_merge"),
        help="the merger (default fleet_merge, data-free: saved policies come without their robots' data)",
    )  # fmt: skip
    merge.add_argument(
        "--weights", type=lambda text: [float(w) for w in text.split(",")],
        help="merge weights, one per policy, comma-separated (default: the sample count each policy "
        "records, as a run's local policies do, else its normaliser's)",
    )  # fmt: skip
    merge.add_argument("--seed", type=int, default=0, help="the merger's seed (default 0)")
    merge.add_argument("--out", type=Path, required=True, help="the merged policy's directory (new)")


def _sample_counts(paths: list[Path]) -> list[float] | None:
    """Each policy's ``num_samples`` from its ``config.json`` (a run's local policies record it), or
    ``None`` when any lacks it (the merge then weighs by the normalisers' counts)."""
    counts = []
    for path in paths:
        try:
            count = json.loads((path / "config.json").read_text()).get("metadata", {}).get("num_samples")
        except (OSError, ValueError):
            return None  # load_policy says what is wrong with the file
        if not isinstance(count, int | float) or count <= 0:
            return None
        counts.append(float(count))
    return counts


def command_merge(args: argparse.Namespace) -> int:
    from fleetmerge.policies import load_policy, save_policy
    from fleetmerge.policies.merging import PolicyMergeError, merge_policies

    if args.out.exists() and any(args.out.iterdir()):
        raise SystemExit(f"fleetmerge merge: {args.out} exists and is not empty; choose another --out")
    try:
        policies = [load_policy(path) for path in args.policies]
        options: dict[str, Any] = {} if args.method == "fedavg" else {"seed": args.seed}
        merged = merge_policies(
            policies, args.method, args.weights or _sample_counts(args.policies), **options
        )
    except (ValueError, PolicyMergeError) as err:
        raise SystemExit(f"fleetmerge merge: {err}") from err
    about = {"method": args.method, "merged_from": [str(p) for p in args.policies],
             "weights": merged.info["weights"], "renormalised": merged.info["renormalised"]}  # fmt: skip
    save_policy(merged.policy, args.out, about)
    print(f"merged {len(policies)} policies by {args.method} into {args.out}"
          + (f" ({merged.info['renormalised']} re-expressed in the pooled normalisation)"
             if merged.info["renormalised"] else ""))  # fmt: skip
    return 0
