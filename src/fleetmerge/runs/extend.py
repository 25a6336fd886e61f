"""More rounds for a run: ``fleetmerge run ... --rounds N --out DIR --extend``.

An iterative merge whose server step does not depend on the run's length (the constant schedule,
in steps or not) runs the same first R rounds whether it was asked for R or for more: every round's randomness
derives from the seed and the round, and resuming restores the server optimiser's state. So a
finished R-round run, given more rounds, continues from its last round, and the longer run it
becomes is the one a fresh run of that length would have been (tested against one, on the linear
fleet). ``prepare_extension`` checks that, rewrites ``config.json`` with the new round count, and
removes what the extra rounds make stale: the summary (the run is unfinished again until the new
last round), each iterative method's final result and its ``fleetmerge evaluate`` scores,
fine-tuning from the merged policy, and the barriers (they read the final merge). A budget that
grows with the rounds refuses it: the local and one-shot models' ``rounds × local_steps`` steps
(unless ``oneshot_steps`` fixed them), joint training's (unless ``--joint-steps`` did), and a
cosine server schedule, whose every step would change. The server's ``lr_after`` steps may gain
entries at or after the run's last round: the longer run then lowers (or raises) the step of its
new rounds only, as a fresh run with those steps would.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

from fleetmerge.fleet.config import ITERATIVE_METHODS, RL_BENCHMARKS, FleetConfig
from fleetmerge.fleet.store import RunStore
from fleetmerge.policies import write_json_atomic
from fleetmerge.runs.rundir import RunDirError, config_differences, read_run_config, versions


def _refusal(saved: FleetConfig, config: FleetConfig) -> str | None:
    """Why ``saved`` cannot be extended to ``config`` (``None``: it can)."""
    if config.benchmark in RL_BENCHMARKS:
        return f"{config.benchmark} is an online-RL fleet; --extend continues the data benchmarks' merges"
    if config.rounds < saved.rounds:
        return f"--rounds {config.rounds} is fewer than the run's {saved.rounds}"
    if config.server.schedule != "constant":
        return f"the {config.server.schedule} server schedule sets every round's step from --rounds"
    new, old, done = config.server, saved.server, saved.rounds
    if replace(new, lr_after=old.lr_after) != old:
        return "the server optimiser's settings changed: only --server-lr-after may gain new steps"
    changed = next((r for r in range(done) if new.lr_scale(r, done) != old.lr_scale(r, done)), None)
    if changed is not None:
        return (
            f"--server-lr-after changes the step of round {changed}, which the run has done: "
            f"a new step must start at round {done} or later"
        )
    alone = any(m == "local" or m.startswith("oneshot_") for m in config.methods)
    if alone and saved.resolved_oneshot_steps != config.resolved_oneshot_steps:
        return "the local and one-shot models train rounds × local_steps steps: start a new run"
    if "joint" in config.methods and saved.resolved_joint_steps != config.resolved_joint_steps:
        return "joint training's steps grow with the rounds (no --joint-steps fixed them): start a new run"
    return None


def prepare_extension(out: Path, config: FleetConfig) -> int:
    """Make run directory ``out`` the start of ``config``'s longer run; return its old round count.

    ``config`` must be the run's configuration with more ``rounds``: anything else raises
    :class:`RunDirError` saying what differs or which budget would change.
    """
    out = Path(out)
    saved = read_run_config(out)
    differ = config_differences(saved, config, ignore=("rounds", "server"))  # server: _refusal
    if differ:
        raise RunDirError(
            f"{out} was started with a different configuration (differs in {differ}): --extend changes "
            "--rounds alone (and may add --server-lr-after steps); repeat the run's other options"
        )
    why = _refusal(saved, config)
    if why is not None:
        raise RunDirError(f"cannot extend {out} from {saved.rounds} to {config.rounds} rounds: {why}")
    if config.rounds == saved.rounds:
        return saved.rounds
    spent = earlier_wall_s(out)  # an unfinished run's own seconds are not known: the earlier ones are
    if (out / "summary.json").exists():
        spent = json.loads((out / "summary.json").read_text()).get("wall_s_total") or spent
    (out / "summary.json").unlink(missing_ok=True)  # first: from here on the run reads as unfinished
    raw = json.loads((out / "config.json").read_text())
    earlier = {"rounds": saved.rounds, "versions": raw.get("versions", {}), "wall_s_total": spent}
    history = [*raw.get("extended", []), earlier]
    write_json_atomic(
        {"config": config.to_json(), "versions": versions(), "extended": history}, out / "config.json"
    )
    store = RunStore(out)
    stale = [m for m in ITERATIVE_METHODS if m in config.methods]
    stale += [f"{m}+finetune" for m in stale] + ["barriers"]
    for seed in config.seeds:
        for name in stale:
            store.remove(f"seed_{seed}/{name}/result")
            for scored in (out / "state" / f"seed_{seed}" / name).glob("eval_episodes_*.json"):
                scored.unlink()  # fleetmerge evaluate's scores of the old final policy
    for summary in (out / "evaluations").glob("episodes_*.json"):
        summary.unlink()
    return saved.rounds


def earlier_wall_s(out: Path) -> float:
    """Seconds the run in ``out`` spent before it was extended (0 for a run never extended).

    Each extension records the finished run's ``wall_s_total``, which already counts the
    extensions before it, so the last entry is the whole; an entry written before this was
    recorded counts as nothing.
    """
    history = json.loads((Path(out) / "config.json").read_text()).get("extended", [])
    return float(history[-1].get("wall_s_total") or 0.0) if history else 0.0
