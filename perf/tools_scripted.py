"""Success of trivial scripted policies on FLEET-TOOLS, with the fleet benchmark's evaluation.

    python perf/tools_scripted.py --tasks wrench --episodes 10 --seeds 0,1,2

A floor for reading learned success rates: ``zero`` (no motion), ``random`` (uniform actions
within the limits), ``down`` (the hand moves straight along its approach axis, +z of the hand
frame, at the action limit), and two blind policies from the cached demonstrations of each tool
and seed (``fleetmerge collect``): ``mean`` (their mean action at every step) and ``open-loop``
(their mean action at each step index, the average expert replayed without looking). Episodes
are those of ``ToolsFleet.evaluate``: every tool instance, evaluation seeds ``eval_seed(seed, e)``,
horizon ``--max-steps``. Prints a table; ``--json`` writes every figure, ``--write-md`` a Markdown
section (appended to ``docs/results/tools.md``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from fleetmerge.benchmarks.tools import rollout
from fleetmerge.envs.tools import ACTION_LIMITS, NUM_INSTANCES, ToolsEnv
from fleetmerge.envs.tools.demos import eval_seed


class Scripted:
    """A scripted policy behind the numpy actor protocol (``initial_state`` / ``act``)."""

    def __init__(self, kind: str, seed: int = 0, demo_actions: list[np.ndarray] | None = None) -> None:
        self.kind, self.rng = kind, np.random.default_rng(seed)
        self.step = 0
        if kind in ("mean", "open-loop"):
            if not demo_actions:
                raise ValueError(f"the {kind!r} policy needs the tool's demonstrations")
            self.mean = np.concatenate(demo_actions).mean(axis=0)
            horizon = max(len(a) for a in demo_actions)
            padded = np.zeros((len(demo_actions), horizon, 6))
            for i, a in enumerate(demo_actions):
                padded[i, : len(a)] = a  # an expert that has finished stands still
            self.per_step = padded.mean(axis=0)

    def initial_state(self, batch_size: int) -> None:
        self.step = 0
        return None

    def act(self, obs: np.ndarray, state: None) -> tuple[np.ndarray, None]:
        if self.kind == "zero":
            action = np.zeros(6)
        elif self.kind == "random":
            action = self.rng.uniform(-1.0, 1.0, 6) * ACTION_LIMITS
        elif self.kind == "mean":
            action = self.mean
        elif self.kind == "open-loop":
            action = self.per_step[self.step] if self.step < len(self.per_step) else np.zeros(6)
        else:
            action = np.array([0.0, 0.0, ACTION_LIMITS[2], 0.0, 0.0, 0.0])
        self.step += 1
        return action[None].astype(np.float32), state


def _demo_actions(task: str, tool: int, seed: int) -> list[np.ndarray]:
    """The cached demonstrations' actions of (task, tool) for a run seed (as a robot gets them)."""
    from fleetmerge.benchmarks.tools import demo_dir
    from fleetmerge.data import read_episodes
    from fleetmerge.data.cache import default_cache

    path = demo_dir(default_cache(), "sampled", 512, seed) / f"{task}-tool{tool}.hdf5"
    if not path.exists():
        raise SystemExit(
            f"{path} is missing: run `fleetmerge collect --benchmark tools --task {task} "
            f"--tool-instance {tool} --episodes 20 --seed {seed}` first"
        )
    return [ep.actions for ep in read_episodes(path)]


def measure(
    task: str, kind: str, episodes: int, seeds: list[int], max_steps: int, tools: list[int]
) -> dict[str, Any]:
    per_tool = {}
    for tool in tools:
        env = ToolsEnv(task, tool, num_points=64)
        demos = {s: _demo_actions(task, tool, s) if kind in ("mean", "open-loop") else None for s in seeds}
        wins = [rollout(env, Scripted(kind, s * 1000 + e, demos[s]), eval_seed(s, e), max_steps)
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
    parser.add_argument(
        "--policies",
        nargs="+",
        default=["zero", "random", "down", "mean", "open-loop"],
        choices=["zero", "random", "down", "mean", "open-loop"],
    )
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes per tool and seed")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--max-steps", type=int, default=160)
    parser.add_argument("--tools", default="all", help="tool instances, e.g. 0,1 (default: all)")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--write-md", type=Path, help="write the table as a Markdown section here")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    tools = list(range(NUM_INSTANCES)) if args.tools == "all" else [int(t) for t in args.tools.split(",")]
    rows = [
        measure(t, k, args.episodes, seeds, args.max_steps, tools) for t in args.tasks for k in args.policies
    ]
    names = "every tool" if args.tools == "all" else f"tools {args.tools}"
    header = f"| task | policy | success ({names}) | per tool {', '.join(map(str, tools))} |"
    table = [header, "|---|---|---|---|"]
    for r in rows:
        cells = " ".join(f"{v:.2f}" for v in r["per_tool"].values())
        table.append(f"| {r['task']} | {r['policy']} | {r['success']:.2f} | {cells} |")
    print("\n".join(table))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    if args.write_md:
        command = f"python perf/tools_scripted.py --tasks {' '.join(args.tasks)} --episodes {args.episodes} "
        command += f"--seeds {args.seeds} --max-steps {args.max_steps}"
        command += (f" --tools {args.tools}" if args.tools != "all" else "") + f" --write-md {args.write_md}"
        intro = [
            "## Scripted floor",
            "",
            f"Success of trivial scripted policies with the same evaluation ({names}, seeds {args.seeds}, "
            f"{args.episodes} episodes per tool and seed, {args.max_steps} steps), from `{command}`: "
            "`zero` does not move, `random` draws uniform actions within the limits, `down` moves the hand "
            "straight along its approach axis; `mean` repeats the mean action of the tool's cached "
            "demonstrations for that seed (the demonstrations its robot trains on), `open-loop` replays "
            "their mean action at each step index without looking. Learned success rates are to be read "
            "against these.",
            "",
        ]
        args.write_md.write_text("\n".join([*intro, *table, ""]))


if __name__ == "__main__":
    main()
