"""The Meta-World RL fleet through the real simulator: replayable episodes, the smoke preset, resume."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("metaworld")

from faults import Interrupt, crash_at
from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.cli.main import main
from fleetmerge.envs.metaworld.seeds import EVAL_SEED_OFFSET
from fleetmerge.fleet.rl.agent import RecurrentActorCritic
from fleetmerge.fleet.rl.learner import make_learner
from fleetmerge.fleet.rl.metaworld import MetaWorldTask, training_seed
from fleetmerge.fleet.rl.registry import resolve_rl
from fleetmerge.runs.rl import run_rl_fleet
from tiny import without_times

pytestmark = pytest.mark.metaworld


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _actions(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.5, 1.5, size=(n, 4)).astype(np.float32)


def test_replay_snapshot_continues_the_same_episode_and_seeds_avoid_evaluation() -> None:
    env = MetaWorldTask("window-open").make(30)
    env.reset(seed=7)
    for a in _actions(12, 0):
        env.step(a)
    snapshot = json.loads(json.dumps(env.snapshot()))
    after = [env.step(a)[0] for a in _actions(10, 1)]
    other = MetaWorldTask("window-open").make(30)
    other.reset(seed=123)  # another episode entirely, then restored
    other.restore(snapshot)
    np.testing.assert_array_equal(np.stack([other.step(a)[0] for a in _actions(10, 1)]), np.stack(after))
    first, _ = env.reset()  # the next episode of base 7: a new layout
    again, _ = MetaWorldTask("window-open").make(30).reset(seed=7)
    assert not np.array_equal(first, again)
    assert all(0 <= training_seed(b, k) < EVAL_SEED_OFFSET for b in (0, 7, 2**31 - 1) for k in range(50))


def test_ppo_rollout_on_metaworld_has_continuous_actions_and_success_flags() -> None:
    family, rl = resolve_rl(
        "metaworld-rl",
        {"tasks": "reach", "num_envs": 2, "rollout_steps": 30, "max_episode_steps": 20, "hidden": 8},
    )
    agent = RecurrentActorCritic(family.agent_config(rl))
    learner = make_learner(0, agent, tuple(family.variants(1, 0)) * 2, rl, seed=0)
    metrics = learner.train(1)
    assert metrics["train/env_steps"] == 60 and np.isfinite(metrics["train/policy"])
    assert metrics["train/success"] in (0.0, 0.5, 1.0)  # two finished episodes, success or not
    assert len(learner.runner.recent) == 2 and learner.runner.recent[0].shape == (20, 39)
    assert [len(h) for h in learner.runner.histories()] == [10, 10]


def test_metaworld_smoke_preset_runs_and_an_interrupted_run_resumes_to_the_same_numbers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``fleetmerge run --benchmark metaworld-rl --preset smoke`` (CI), then the same run interrupted
    in FLEET-MERGE's second round and resumed: the robots' episodes continue by replay."""
    assert (
        main(["run", "--benchmark", "metaworld-rl", "--preset", "smoke", "--out", str(tmp_path / "a")]) == 0
    )
    assert "fleet_merge" in capsys.readouterr().out
    whole = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert whole["benchmark"] == "metaworld-rl" and whole["env"]["tasks"] == ["reach-v3", "button-press-v3"]
    assert set(whole["methods"]) == {"local", "fedavg", "fleet_merge"}
    assert "| reach-v3 |" in (tmp_path / "a" / "returns.md").read_text()
    assert (tmp_path / "a" / "plots" / "returns.png").exists()
    for method in whole["methods"].values():
        assert set(method["per_task"]) == {"reach-v3", "button-press-v3"}
        assert all(v in (0.0, 0.5, 1.0) for v in method["per_task"].values())  # two episodes per task
        assert set(method["per_task_return"]) == set(method["per_task"])
        assert method["return_mean"] > 0.0  # dense rewards are positive

    config = resolve_config("metaworld-rl", "smoke", {})
    with pytest.raises(Interrupt):
        run_rl_fleet(config, tmp_path / "b", update_hook=crash_at("fleet_merge", 1))
    resumed = run_rl_fleet(config, tmp_path / "b", resume=True)
    for name, method in whole["methods"].items():
        for key in ("per_task", "per_task_return", "comm_bytes"):
            assert resumed["methods"][name][key] == method[key], (name, key)
    rows = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    again = [json.loads(line) for line in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]

    assert without_times(again) == without_times(rows)


@pytest.mark.slow
def test_ppo_learns_button_press() -> None:
    """Measured (seeds 0 and 1, 20 updates = 16 000 steps with the default preset's learner): greedy
    success on 10 evaluation episodes of 200 steps rose from 0.0 to 0.7 and 0.5 (mean return 79 -> 202,
    52 -> 243); about 25 s of CPU each."""
    options = dict(resolve_config("metaworld-rl", "default", {}).options)
    family, rl = resolve_rl("metaworld-rl", {**options, "tasks": "button-press"})
    torch.manual_seed(0)
    agent = RecurrentActorCritic(family.agent_config(rl))
    (variant,) = family.variants(1, 0)
    learner = make_learner(0, agent, (variant,) * rl.num_envs, rl, seed=0)
    before = family.evaluate(agent, variant, rl, seed=0)
    learner.train(20)
    after = family.evaluate(agent, variant, rl, seed=0)
    family.close()
    assert before.score == 0.0 and after.mean_return > before.mean_return
    assert after.score >= 0.3
