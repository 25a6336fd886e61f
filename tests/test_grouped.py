"""Grouped training (``--grouped-robots``): many robots' local steps as one batched computation,
equal to robot-by-robot training up to floating-point rounding."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from fleetmerge.data import Episode
from fleetmerge.fleet.config import TrainConfig
from fleetmerge.fleet.grouped import grouped_forward, supported, train_grouped
from fleetmerge.fleet.robot import Robot, make_robot, train
from fleetmerge.policies import PolicyConfig, RecurrentCore


def _robots(count: int, loss_kind: str = "mse", classes: int = 0) -> list[Robot]:
    rng = np.random.default_rng(0)
    robots = []
    for r in range(count):
        episodes = []
        for _ in range(3):
            obs = rng.normal(size=(12 + r, 3)).astype(np.float32)  # robots of other lengths
            actions = (obs[:, :1] > 0).astype(np.float32) if classes else obs[:, :2] * (r + 1.0)
            episodes.append(Episode(obs={"state": obs}, actions=actions))
        robots.append(make_robot(r, episodes, window=5, window_starts="all", loss_kind=loss_kind))  # type: ignore[arg-type]
    return robots


CASES = [
    (PolicyConfig(obs_dim=3, action_dim=2, hidden=8), TrainConfig(batch_size=4, lr=1e-2)),
    (
        PolicyConfig(
            obs_dim=3,
            action_dim=2,
            hidden=8,
            core="gru",
            layers=2,
            encoder=(6, 5),
            head=(7,),
            activation="tanh",
        ),
        TrainConfig(batch_size=4, lr=0.1, optimizer="sgd", weight_decay=1e-2),
    ),
    (
        PolicyConfig(obs_dim=3, action_dim=2, hidden=8, layers=2, encoder=()),
        TrainConfig(batch_size=3, lr=3e-3, weight_decay=0.1, grad_clip=0.05),
    ),
    (
        PolicyConfig(obs_dim=3, action_dim=2, hidden=8, gaussian=True),
        TrainConfig(batch_size=4, lr=1e-2, weight_decay=0.1),
    ),
]


@pytest.mark.parametrize(("config", "train_config"), CASES)
def test_grouped_training_is_each_robots_own_training(
    config: PolicyConfig, train_config: TrainConfig
) -> None:
    robots = _robots(3)
    starts = []
    for r in range(3):
        torch.manual_seed(r)
        starts.append({k: v.clone() for k, v in RecurrentCore(config).state_dict().items()})
    grouped = train_grouped(
        config, starts, robots, 7, train_config, [torch.Generator().manual_seed(10 + r) for r in range(3)]
    )
    for r, robot in enumerate(robots):
        core = RecurrentCore(config)
        core.load_state_dict(starts[r])
        metrics = train(core, robot, 7, train_config, torch.Generator().manual_seed(10 + r))
        params, grouped_metrics = grouped[r]
        for k, v in core.state_dict().items():
            torch.testing.assert_close(params[k], v, rtol=1e-4, atol=1e-5, msg=f"robot {r} {k}")
        assert grouped_metrics == pytest.approx(metrics, rel=1e-4)
        if config.gaussian:  # unused by the loss: untouched, weight decay included, as torch leaves it
            assert torch.equal(params["log_std"], starts[r]["log_std"])
    # the starts are not modified
    torch.manual_seed(0)
    assert all(torch.equal(v, starts[0][k]) for k, v in RecurrentCore(config).state_dict().items())


def test_the_batched_forward_is_each_cores_forward() -> None:
    config = PolicyConfig(obs_dim=3, action_dim=4, hidden=6, layers=2, encoder=(5,), head=(3,))
    cores = [RecurrentCore(config) for _ in range(4)]
    obs = torch.randn(4, 2, 9, 3)
    stacked = {k: torch.stack([c.state_dict()[k] for c in cores]) for k in cores[0].state_dict()}
    out = grouped_forward(config, stacked, obs)
    for r, core in enumerate(cores):
        torch.testing.assert_close(out[r], core(obs[r])[0], rtol=1e-5, atol=1e-6)


def test_classification_and_zero_steps() -> None:
    config = PolicyConfig(obs_dim=3, action_dim=2, hidden=8)
    robots = _robots(2, loss_kind="ce_last", classes=2)
    start = dict(RecurrentCore(config).state_dict())
    out = train_grouped(config, [start, start], robots, 3, TrainConfig(batch_size=4), [torch.Generator()] * 2)
    assert all(set(m) == {"train/loss_first", "train/loss"} for _, m in out)
    none = train_grouped(config, [start], robots[:1], 0, TrainConfig(), [torch.Generator()])
    assert none[0][1] == {} and all(torch.equal(v, start[k]) for k, v in none[0][0].items())


def test_what_it_does_not_cover_is_refused() -> None:
    cloud = PolicyConfig(obs_dim=9, action_dim=2, encoder=(4,), encoder_type="pointnet", points=2)
    assert not supported(cloud) and supported(PolicyConfig(obs_dim=3, action_dim=2))
    with pytest.raises(ValueError, match="MLP encoders"):
        grouped_forward(cloud, {}, torch.zeros(1, 1, 1, 9))
    with pytest.raises(ValueError, match="one start and generator per robot"):
        train_grouped(PolicyConfig(obs_dim=3, action_dim=2), [], _robots(1), 1, TrainConfig(), [])


def test_a_fleet_trained_grouped_is_the_fleet_trained_robot_by_robot(tmp_path: Path) -> None:
    from dataclasses import replace

    from safetensors.torch import load_file

    from fleetmerge.benchmarks.presets import resolve_config
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.runs.run import read_run_config, run_fleet
    from tiny import TINY_FLEET

    methods = ("local", "fedavg", "fleet_merge")
    config = resolve_config("linear", "smoke", {**TINY_FLEET, "methods": methods, "start": "independent"})
    runs = {}
    for grouped in (False, True):
        c = replace(config, grouped_robots=grouped)
        runs[grouped] = run_fleet(c, make_benchmark(c), tmp_path / str(grouped), cache_dir=tmp_path / "cache")
    assert read_run_config(tmp_path / "True").grouped_robots  # recorded with the run
    assert not read_run_config(tmp_path / "False").grouped_robots
    state = [tmp_path / str(g) / "state" / "seed_0" for g in (False, True)]
    for path in sorted(state[0].rglob("*.safetensors")):
        plain, grouped = load_file(path), load_file(state[1] / path.relative_to(state[0]))
        for k, v in plain.items():
            torch.testing.assert_close(grouped[k], v, rtol=1e-3, atol=1e-4, msg=f"{path.name} {k}")
    for m in methods:
        assert runs[True]["methods"][m]["score_mean"] == pytest.approx(
            runs[False]["methods"][m]["score_mean"], abs=0.05
        )


def test_flower_refuses_grouped_robots_a_node_is_one_robot(tmp_path: Path) -> None:
    pytest.importorskip("flwr")
    from fleetmerge.cli.main import main

    argv = ["flower", "simulate", "--benchmark", "linear", "--preset", "smoke", "--grouped-robots"]
    with pytest.raises(SystemExit, match="a Flower node is one robot"):
        main([*argv, "--out", str(tmp_path / "run")])
    assert not (tmp_path / "run").exists()


def test_the_run_command_takes_the_option() -> None:
    from fleetmerge.cli.main import build_parser, config_from_args

    args = build_parser().parse_args(
        ["run", "--benchmark", "linear", "--preset", "smoke", "--grouped-robots"]
    )
    assert config_from_args(args).grouped_robots
    plain = build_parser().parse_args(["run", "--benchmark", "linear", "--preset", "smoke"])
    assert not config_from_args(plain).grouped_robots
