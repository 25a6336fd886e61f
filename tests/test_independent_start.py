"""Iterative merging from independent starts (``FleetConfig.start = "independent"``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from faults import Interrupt, crash_at
from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.cli.main import build_parser, config_from_args
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.robot import Update
from fleetmerge.fleet.server import ServerOptConfig
from fleetmerge.flower.settings import FlowerSettings
from fleetmerge.merge import AlignConfig, fedavg
from fleetmerge.policies import RecurrentCore
from fleetmerge.runs.run import run_fleet
from tiny import TINY_FLEET

TINY = {**TINY_FLEET, "round_align_steps": 3}


def _config(**kw: object) -> FleetConfig:
    return resolve_config("digits", "smoke", {**TINY, **kw})


def _round(run: Path, method: str, r: int) -> tuple[dict[str, torch.Tensor], dict[str, object]]:
    """Round ``r``'s weights (kept for the last and the evaluated rounds) and record."""
    base = run / "state" / "seed_0" / method / f"round_{r:04d}"
    return load_file(f"{base}.safetensors"), _record(run, method, r)


def _record(run: Path, method: str, r: int) -> dict[str, object]:
    record: dict[str, object] = json.loads(
        (run / "state" / "seed_0" / method / f"round_{r:04d}.json").read_text()
    )
    return record


def _spread(updates: list[Update]) -> float:
    """Mean distance of the robots' weights from their average."""
    keys = [k for k, v in updates[0].params.items() if v.is_floating_point()]
    flat = torch.stack([torch.cat([u.params[k].flatten() for k in keys]) for u in updates])
    return float((flat - flat.mean(0)).norm(dim=1).mean())


def _capture(store: dict[str, list[Update]]):  # type: ignore[no-untyped-def]
    def hook(method: str, r: int, updates: list[Update]) -> list[Update]:
        if r == 0:
            store[method] = list(updates)
        return updates

    return hook


def test_round_zero_trains_each_robot_from_its_own_initialisation_and_fedavg_averages_it(
    tmp_path: Path,
) -> None:
    cache = tmp_path / "cache"
    seen: dict[str, dict[str, list[Update]]] = {"shared": {}, "independent": {}}
    for start in seen:
        config = _config(start=start, methods=("fedavg",), eval_every=1)  # every round's weights kept
        run_fleet(
            config,
            make_benchmark(config),
            tmp_path / start,
            cache_dir=cache,
            update_hook=_capture(seen[start]),
        )
    shared, apart = seen["shared"]["fedavg"], seen["independent"]["fedavg"]
    # 5 steps from one initialisation leave the robots close; from three they stay far apart
    assert _spread(apart) > 5 * _spread(shared)
    config = _config(start="independent")
    spec = RecurrentCore(make_benchmark(config).policy_config()).permutation_spec()
    expected = fedavg(spec, [u.params for u in apart], [float(u.num_samples) for u in apart]).params
    stored, record = _round(tmp_path / "independent", "fedavg", 0)
    assert all(torch.allclose(stored[k], expected[k]) for k in expected)
    assert record["comm/bytes_up"] == record["comm/bytes_down"]  # FedAvg: one policy each way per robot
    assert record.get("align/moved_fraction", 0.0) == 0.0  # averaging permutes nothing


def test_fleet_merge_and_git_rebasin_align_the_independent_round_zero_and_pay_for_it(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    config = _config(
        start="independent", methods=("fedavg", "git_rebasin", "fleet_merge"), align=AlignConfig(steps=40)
    )
    summary = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=cache)
    plain = _record(tmp_path / "run", "fedavg", 0)
    aligned = _record(tmp_path / "run", "fleet_merge", 0)
    matched = _record(tmp_path / "run", "git_rebasin", 0)
    # independently initialised robots: the alignment moves units (from a shared start it does not)
    assert float(aligned["align/moved_fraction"]) > 0.1
    assert float(matched["align/moved_fraction"]) > 0.1
    # FLEET-MERGE on the robots: the anchor goes down and the aligned policies come up once more
    assert aligned["comm/bytes_up"] == 2 * plain["comm/bytes_up"]
    assert aligned["comm/bytes_down"] == 2 * plain["comm/bytes_down"]
    later = _record(tmp_path / "run", "fleet_merge", 1)
    assert later["comm/bytes_up"] == plain["comm/bytes_up"]  # round 1 starts shared: as before
    assert set(summary["methods"]) == {"fedavg", "git_rebasin", "fleet_merge"}


def test_data_free_fleet_merge_aligns_round_zero_on_the_server_without_the_extra_exchange(
    tmp_path: Path,
) -> None:
    """``--align-objective weights``: round 0's alignment is the weight distance, on the server."""
    config = _config(
        start="independent", methods=("fleet_merge",), align=AlignConfig(steps=40), align_on_robot=False
    )
    run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=tmp_path / "cache")
    first = _record(tmp_path / "run", "fleet_merge", 0)
    assert float(first["align/moved_fraction"]) > 0.1  # independent robots: the distance moves units too
    later = _record(tmp_path / "run", "fleet_merge", 1)
    assert first["comm/bytes_up"] == later["comm/bytes_up"]  # no anchor went down for the robots to align


def test_an_interrupted_independent_start_with_fedadam_resumes_to_the_same_weights(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    server = ServerOptConfig("adam", lr=1e-2, client_opt="sgd", client_lr=0.5)
    config = _config(start="independent", rounds=3, methods=("fleet_merge",), server=server)
    run_fleet(config, make_benchmark(config), tmp_path / "a", cache_dir=cache)
    for crash_round in (1, 2):
        run = tmp_path / f"b{crash_round}"
        with pytest.raises(Interrupt):
            run_fleet(
                config,
                make_benchmark(config),
                run,
                cache_dir=cache,
                update_hook=crash_at("fleet_merge", crash_round),
            )
        run_fleet(config, make_benchmark(config), run, cache_dir=cache, resume=True)
        a, _ = _round(tmp_path / "a", "fleet_merge", 2)
        b, _ = _round(run, "fleet_merge", 2)
        assert all(torch.equal(a[k], b[k]) for k in a), crash_round
    # round 0's merge is the global policy itself: the server optimiser starts in round 1
    assert not (tmp_path / "a" / "state" / "seed_0" / "fleet_merge" / "server_0000.safetensors").exists()


def test_the_start_is_an_option_refused_where_it_does_not_apply() -> None:
    parser = build_parser()
    args = parser.parse_args(["run", "--benchmark", "digits", "--preset", "smoke", "--start", "independent"])
    config = config_from_args(args)
    assert config.start == "independent"
    assert FleetConfig.from_json(config.to_json()) == config
    assert config_from_args(parser.parse_args(["run", "--benchmark", "digits"])).start == "shared"
    with pytest.raises(SystemExit):  # argparse lists the choices
        parser.parse_args(["run", "--start", "apart"])
    with pytest.raises(ValueError, match="unknown start 'apart'"):
        _config(start="apart")
    with pytest.raises(ValueError, match="RL robots start shared"):
        resolve_config("cartpole", "smoke", {"start": "independent"})
    with pytest.raises(ValueError, match="in-process"):
        FlowerSettings(config, seed=0, method="fedavg", out="/tmp/x", cache="/tmp/c")


def test_round_zero_of_an_independent_start_rejects_a_malformed_update_and_merges_the_rest(
    tmp_path: Path,
) -> None:
    def corrupt(method: str, r: int, updates: list[Update]) -> list[Update]:
        if r == 0:
            bad = updates[0]
            params = {k: v * float("nan") if v.is_floating_point() else v for k, v in bad.params.items()}
            updates[0] = Update(bad.robot, params, bad.num_samples, bad.metrics)
        return updates

    config = _config(
        start="independent", robots=4, fraction=0.75, rounds=1, methods=("fleet_merge",),
        align=AlignConfig(steps=10),
    )  # fmt: skip
    summary = run_fleet(
        config, make_benchmark(config), tmp_path / "run", cache_dir=tmp_path / "cache", update_hook=corrupt
    )
    params, record = _round(tmp_path / "run", "fleet_merge", 0)
    assert len(record["robots"]) == 3  # type: ignore[arg-type]
    assert len(record["accepted"]) == 2 and len(record["rejected"]) == 1  # type: ignore[arg-type]
    assert "non-finite" in record["rejected"][0]["reason"]  # type: ignore[index]
    assert all(torch.isfinite(v).all() for v in params.values() if v.is_floating_point())
    assert summary["methods"]["fleet_merge"]["per_seed"]
