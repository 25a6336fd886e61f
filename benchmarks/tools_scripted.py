"""Success of trivial scripted policies on FLEET-TOOLS, with the fleet benchmark's evaluation.

    python benchmarks/tools_scripted.py --tasks wrench --episodes 10 --seeds 0,1,2

A floor for reading learned success rates: ``zero`` (no motion), ``random`` (uniform actions
within the limits) and ``down`` (the hand moves straight along its approach axis, +z of the hand
frame, at the action limit). Episodes are those of ``ToolsFleet.evaluate``: every tool instance,
evaluation seeds ``eval_seed(seed, e)``, horizon ``--max-steps``. Prints a table; ``--json``
writes every figure, ``--write-md`` a Markdown section (appended to ``docs/results/tools.md``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from fleetmerge.envs.tools import ACTION_LIMITS, NUM_INSTANCES, ToolsEnv
from fleetmerge.envs.tools.demos import eval_seed
from fleetmerge.fleet.benchmarks.tools import rollout


class Scripted:
    """A scripted policy behind the numpy actor protocol (``initial_state`` / ``act``)."""

    def __init__(self, kind: str, seed: int = 0) -> None:
        self.kind, self.rng = kind, np.random.default_rng(seed)

    def initial_state(self, batch_size: int) -> None:
        return None

    def act(self, obs: np.ndarray, state: None) -> tuple[np.ndarray, None]:
        if self.kind == "zero":
            action = np.zeros(6)
        elif self.kind == "random":
            action = self.rng.uniform(-1.0, 1.0, 6) * ACTION_LIMITS
        else:
            action = np.array([0.0, 0.0, ACTION_LIMITS[2], 0.0, 0.0, 0.0])
        return action[None].astype(np.float32), state


def measure(task: str, kind: str, episodes: int, seeds: list[int], max_steps: int) -> dict[str, Any]:
    per_tool = {}
    for tool in range(NUM_INSTANCES):
        env = ToolsEnv(task, tool, num_points=64)
        wins = [rollout(env, Scripted(kind, s * 1000 + e), eval_seed(s, e), max_steps)
                for s in seeds for e in range(episodes)]  # fmt: skip
        per_tool[tool] = float(np.mean(wins))
    return {
        "task": task,
        "policy": kind,
        "per_tool": per_tool,
        "success": float(np.mean(list(per_tool.values()))),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["wrench"])
    parser.add_argument("--policies", nargs="+", default=["zero", "random", "down"])
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per tool and seed")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--max-steps", type=int, default=160)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--write-md", type=Path, help="write the table as a Markdown section here")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = [measure(t, k, args.episodes, seeds, args.max_steps) for t in args.tasks for k in args.policies]
    table = ["| task | policy | success (all tools) | per tool 0-4 |", "|---|---|---|---|"]
    for r in rows:
        tools = " ".join(f"{v:.2f}" for v in r["per_tool"].values())
        table.append(f"| {r['task']} | {r['policy']} | {r['success']:.2f} | {tools} |")
    print("\n".join(table))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    if args.write_md:
        command = (
            f"python benchmarks/tools_scripted.py --tasks {' '.join(args.tasks)} --episodes {args.episodes} "
        )
        command += f"--seeds {args.seeds} --max-steps {args.max_steps} --write-md {args.write_md}"
        intro = [
            "## Scripted floor",
            "",
            f"Success of trivial scripted policies with the same evaluation (every tool, seeds {args.seeds}, "
            f"{args.episodes} episodes per tool and seed, {args.max_steps} steps), from `{command}`: "
            "`zero` does not move, `random` draws uniform actions within the limits, `down` moves the hand "
            "straight along its approach axis. Learned success rates are to be read against these.",
            "",
        ]
        args.write_md.write_text("\n".join([*intro, *table, ""]))


if __name__ == "__main__":
    main()
