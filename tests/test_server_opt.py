"""Server optimisers (FedAvgM, FedAdam) on the merge: the update rule, its state, resume, options."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from faults import Interrupt, crash_at
from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.cli.main import build_parser, config_from_args
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.robot import TrainConfig
from fleetmerge.fleet.server import ServerOptConfig, ServerOptimiser, ServerResult, server_step
from fleetmerge.fleet.store import RunStore
from fleetmerge.merge import AlignConfig
from fleetmerge.runs.run import run_fleet


def _params(seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"w": torch.randn(4, 3, generator=g), "b": torch.randn(3, generator=g), "n": torch.tensor(seed)}


def test_momentum_with_lr_one_and_no_momentum_is_the_merge() -> None:
    anchor, merged = _params(0), _params(1)
    out, _ = server_step(ServerOptConfig("momentum", lr=1.0, momentum=0.0), anchor, merged, None)
    for k in merged:
        torch.testing.assert_close(out[k], merged[k], rtol=0, atol=1e-6)


def test_momentum_accumulates_the_merges_moves() -> None:
    config = ServerOptConfig("momentum", lr=2.0, momentum=0.5)
    a0, m0, m1 = _params(0), _params(1), _params(2)
    a1, state = server_step(config, a0, m0, None)
    a2, _ = server_step(config, a1, m1, state)
    d0, d1 = m0["w"] - a0["w"], m1["w"] - a1["w"]
    torch.testing.assert_close(a1["w"], a0["w"] + 2.0 * d0)
    torch.testing.assert_close(a2["w"], a1["w"] + 2.0 * (0.5 * d0 + d1))
    assert torch.equal(a2["n"], m1["n"])  # an integer entry takes the merge's value


def test_cosine_schedule_decays_the_step_from_lr_towards_zero(tmp_path: Path) -> None:
    cosine = ServerOptConfig("momentum", lr=2.0, momentum=0.0, schedule="cosine")
    scales = [cosine.lr_scale(r, 4) for r in range(4)]
    assert scales == pytest.approx([1.0, 0.8535534, 0.5, 0.1464466])
    assert ServerOptConfig("momentum").lr_scale(3, 4) == 1.0  # constant
    with pytest.raises(ValueError, match="outside a 4-round schedule"):
        cosine.lr_scale(4, 4)
    with pytest.raises(ValueError, match="unknown server lr schedule 'linear'"):
        ServerOptConfig("adam", schedule="linear")  # type: ignore[arg-type]
    # the optimiser takes round r's scaled step: momentum 0, lr 2 moves by 2 * scale * d
    store = RunStore(tmp_path)
    server = ServerOptimiser(cosine, store, lambda r: f"server_{r}", rounds=4)
    anchor, merged = _params(0), _params(1)
    out = server.step(2, anchor, ServerResult(merged, [0], []))
    torch.testing.assert_close(out["w"], anchor["w"] + 2.0 * 0.5 * (merged["w"] - anchor["w"]))
    with pytest.raises(ValueError, match="needs the run's rounds"):
        ServerOptimiser(cosine, store, lambda r: f"server_{r}", rounds=0)


def test_adam_is_torch_adam_on_the_pseudo_gradient() -> None:
    config = ServerOptConfig("adam", lr=1e-2, momentum=0.9, beta2=0.99, eps=1e-8)
    anchor, state = _params(0), None
    ref = {k: torch.nn.Parameter(v.clone()) for k, v in anchor.items() if v.is_floating_point()}
    adam = torch.optim.Adam(list(ref.values()), lr=1e-2, betas=(0.9, 0.99), eps=1e-8)
    for r in range(4):
        merged = {k: v + 0.1 * _params(10 + r)[k] if v.is_floating_point() else v for k, v in anchor.items()}
        given = state
        before = {k: v.clone() for k, v in (given or {}).items()}
        next_anchor, state = server_step(config, anchor, merged, given)
        assert all(torch.equal(given[k], before[k]) for k in before)  # pure: the given state is kept
        for k, p in ref.items():
            p.grad = anchor[k] - merged[k]
        adam.step()
        for k, p in ref.items():
            torch.testing.assert_close(next_anchor[k], p.detach(), rtol=1e-5, atol=1e-6)
        anchor = next_anchor
    assert int(state["step"]) == 4


def test_none_returns_the_merge_and_keeps_no_state() -> None:
    merged = _params(1)
    out, state = server_step(ServerOptConfig(), _params(0), merged, None)
    assert state == {} and all(torch.equal(out[k], merged[k]) for k in merged)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"name": "sgd"}, "unknown server optimiser 'sgd'"),
        ({"name": "adam", "lr": 0.0}, "server lr must be a positive"),
        ({"name": "momentum", "momentum": 1.0}, r"must lie in \[0, 1\)"),
        ({"name": "adam", "eps": 0.0}, "eps must be positive"),
        ({"name": "adam", "lr_after": ((5, 1e-3), (3, 1e-4))}, "rounds must be >= 0 and increasing"),
        ({"name": "adam", "lr_after": ((5, 0.0),)}, "steps must be positive numbers"),
        ({"name": "adam", "lr_after": ((5, 1e-4),), "schedule": "cosine"}, "steps the constant schedule"),
    ],
)
def test_a_bad_server_optimiser_is_refused_with_the_choices(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ServerOptConfig(**kwargs)  # type: ignore[arg-type]


def test_lr_after_steps_the_constant_schedule_from_its_rounds_on() -> None:
    stepped = ServerOptConfig("adam", lr=4e-3, lr_after=((2, 1e-3), (4, 4e-4)))
    assert [stepped.step_size * stepped.lr_scale(r, 6) for r in range(6)] == pytest.approx(
        [4e-3, 4e-3, 1e-3, 1e-3, 4e-4, 4e-4]
    )
    assert [stepped.lr_scale(r, 100) for r in range(6)] == [stepped.lr_scale(r, 6) for r in range(6)]
    assert ServerOptConfig("adam", lr=3e-3).lr_scale(7, 8) == 1.0  # exactly: no steps, no change
    assert FleetConfig.from_json(FleetConfig(server=stepped).to_json()).server == stepped  # lists → tuples


def test_each_server_optimiser_defaults_to_its_own_step() -> None:
    assert ServerOptConfig("adam").lr == 1e-3 and ServerOptConfig("momentum").lr == 1.0
    assert ServerOptConfig("adam", lr=3e-3).lr == 3e-3
    assert FleetConfig.from_json(FleetConfig(server=ServerOptConfig("adam")).to_json()).server.lr == 1e-3


def test_a_bad_client_optimiser_is_refused() -> None:
    with pytest.raises(ValueError, match="choose adamw or sgd"):
        TrainConfig(optimizer="lion")
    with pytest.raises(ValueError, match="unknown client optimiser 'lion'"):
        ServerOptConfig(client_opt="lion")
    with pytest.raises(ValueError, match="apply to behaviour cloning"):
        FleetConfig(benchmark="cartpole", server=ServerOptConfig(client_opt="sgd"))


def test_the_server_optimiser_survives_the_run_config_round_trip() -> None:
    config = FleetConfig(server=ServerOptConfig("adam", lr=3e-3, client_opt="sgd", client_lr=0.1))
    assert FleetConfig.from_json(config.to_json()) == config
    assert config.round_train == TrainConfig(optimizer="sgd", lr=0.1) and config.train == TrainConfig()


def test_flower_refuses_server_side_dp_with_a_server_optimiser() -> None:
    from fleetmerge.flower.settings import FlowerSettings

    config = FleetConfig(seeds=(0,), server=ServerOptConfig("adam", lr=1e-3))
    with pytest.raises(ValueError, match="run DP with --server-opt none"):
        FlowerSettings(config, 0, "fedavg", "out", "cache", dp_noise=0.5)
    assert FlowerSettings(config, 0, "fedavg", "out", "cache").config.server.active


def _args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(["run", "--benchmark", "digits", "--preset", "smoke", *argv])


def test_the_command_line_sets_both_optimisers_with_adam_s_default_step() -> None:
    config = config_from_args(_args("--server-opt", "adam", "--client-opt", "sgd", "--client-lr", "0.1"))
    assert config.server == ServerOptConfig("adam", lr=1e-3, client_opt="sgd", client_lr=0.1)
    assert config.round_train.optimizer == "sgd" and config.round_train.lr == 0.1
    assert config.train == resolve_config("digits", "smoke", {}).train  # local and joint: unchanged
    assert config_from_args(_args("--server-opt", "momentum")).server.lr == 1.0
    with pytest.raises(SystemExit, match="need --server-opt momentum or adam"):
        config_from_args(_args("--server-lr", "0.5"))
    with pytest.raises(SystemExit, match="need --server-opt momentum or adam"):
        config_from_args(_args("--server-schedule", "cosine"))
    with pytest.raises(SystemExit, match="need --server-opt momentum or adam"):
        config_from_args(_args("--server-lr-after", "5:1e-4"))
    with pytest.raises(SystemExit):  # argparse: not ROUND:LR
        _args("--server-opt", "adam", "--server-lr-after", "5=1e-4")
    stepped = config_from_args(_args("--server-opt", "adam", "--server-lr-after", "5:1e-4,9:1e-5"))
    assert stepped.server.lr_after == ((5, 1e-4), (9, 1e-5))
    cosine = config_from_args(_args("--server-opt", "adam", "--server-schedule", "cosine"))
    assert cosine.server == ServerOptConfig("adam", schedule="cosine")
    assert FleetConfig.from_json(cosine.to_json()) == cosine


TINY = {
    "robots": 3,
    "rounds": 3,
    "local_steps": 2,
    "seeds": (0,),
    "methods": ("fedavg", "fleet_merge"),
    "align": AlignConfig(steps=5),
    "round_align_steps": 3,
    "barrier_points": 3,
    "train": TrainConfig(batch_size=16),
    "server": ServerOptConfig("adam", lr=1e-2, client_opt="sgd", client_lr=0.5),
}


def _final(run: Path, method: str) -> dict[str, torch.Tensor]:
    return load_file(str(run / "state" / "seed_0" / method / "round_0002.safetensors"))


def test_a_run_with_fedadam_resumes_to_the_same_weights(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    config = resolve_config("digits", "smoke", TINY)
    straight = run_fleet(config, make_benchmark(config), tmp_path / "a", cache_dir=cache)

    with pytest.raises(Interrupt):
        run_fleet(
            config, make_benchmark(config), tmp_path / "b", cache_dir=cache, update_hook=crash_at("fedavg", 2)
        )
    assert (tmp_path / "b" / "state" / "seed_0" / "fedavg" / "server_0001.safetensors").exists()
    kept = sorted(p.name for p in (tmp_path / "a" / "state" / "seed_0" / "fedavg").glob("server_*"))
    assert kept == [f"server_000{r}.{x}" for r in (1, 2) for x in ("json", "safetensors")]  # the last two
    resumed = run_fleet(config, make_benchmark(config), tmp_path / "b", cache_dir=cache, resume=True)
    for method in ("fedavg", "fleet_merge"):
        a, b = _final(tmp_path / "a", method), _final(tmp_path / "b", method)
        assert all(torch.equal(a[k], b[k]) for k in a), method
        assert resumed["methods"][method]["per_task"] == straight["methods"][method]["per_task"]
    # the optimiser acted: plain FedAvg from the same robots lands elsewhere
    plain = resolve_config("digits", "smoke", {**TINY, "server": ServerOptConfig(), "methods": ("fedavg",)})
    run_fleet(plain, make_benchmark(plain), tmp_path / "c", cache_dir=cache)
    merged, adam = _final(tmp_path / "c", "fedavg"), _final(tmp_path / "a", "fedavg")
    assert any(not torch.allclose(merged[k], adam[k]) for k in merged if merged[k].is_floating_point())


def test_a_skipped_round_does_not_move_the_anchor_and_keeps_the_state(tmp_path: Path) -> None:
    store = RunStore(tmp_path)
    server = ServerOptimiser(
        ServerOptConfig("momentum", lr=1.0, momentum=0.9), store, lambda r: f"server_{r}", rounds=3
    )
    anchor = _params(0)
    server.step(0, anchor, ServerResult(_params(1), [0], []))  # one real step: momentum is non-zero
    state = {k: v.clone() for k, v in (server.state or {}).items()}
    skipped = ServerResult({k: v.clone() for k, v in anchor.items()}, [], [], {"skipped": True})
    out = server.step(1, anchor, skipped)
    assert all(torch.equal(out[k], anchor[k]) for k in anchor)
    saved = store.params("server_1")
    assert set(saved) == set(state) and all(torch.equal(saved[k], state[k]) for k in state)
    resumed = ServerOptimiser(server.config, store, lambda r: f"server_{r}", rounds=3)
    resumed.resume(2)
    assert resumed.state is not None and torch.equal(resumed.state["m/w"], state["m/w"])


def test_a_saved_configuration_with_an_unknown_key_is_refused_not_dropped() -> None:
    saved = FleetConfig().to_json()
    assert FleetConfig.from_json(saved) == FleetConfig()
    saved["no_such_setting"] = 1  # a newer fleetmerge's, or a typo in a hand-edited file
    with pytest.raises(ValueError, match=r"unknown settings \['no_such_setting'\] in a saved configuration"):
        FleetConfig.from_json(saved)
