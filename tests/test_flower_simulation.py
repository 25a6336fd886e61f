"""``fleetmerge flower simulate`` against ``fleetmerge run``: same schema, same merged weights."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

pytest.importorskip("flwr")

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.cli.main import main
from fleetmerge.fleet.store import RunStore
from fleetmerge.flower.settings import FlowerSettings
from fleetmerge.flower.simulation import check_methods
from fleetmerge.runs.run import run_fleet
from tiny import TINY_FLEET

pytestmark = pytest.mark.flower

TINY = {**TINY_FLEET, "methods": ("fleet_merge",), "device": "cpu"}


def test_settings_round_trip_through_flower_user_config(tmp_path: Path) -> None:
    config = resolve_config("digits", "smoke", TINY)
    settings = FlowerSettings(config, 0, "fleet_merge", str(tmp_path), str(tmp_path), dp_noise=0.5)
    user = settings.to_user_config()
    assert all(isinstance(v, str | int | float | bool) for v in user.values())
    assert FlowerSettings.from_user_config(user) == settings
    with pytest.raises(ValueError, match="unknown fleetmerge run config keys"):
        FlowerSettings.from_user_config({**user, "bogus": 1})
    assert FlowerSettings.from_user_config({**user, "reply-poll": 0.5}).reply_poll == 0.5
    for bad in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="reply_poll must be >= 0 seconds"):
            settings.with_(reply_poll=bad)


def test_non_iterative_methods_are_refused_with_advice() -> None:
    with pytest.raises(ValueError, match="fleetmerge run"):
        check_methods(resolve_config("digits", "smoke", {**TINY, "methods": ("local", "fedavg")}))


@pytest.mark.slow
def test_flower_simulate_matches_fleetmerge_run(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    argv = ["flower", "simulate", "--preset", "smoke", "--robots", "3", "--rounds", "2", "--local-steps", "5",
            "--seeds", "0,", "--methods", "fleet_merge", "--device", "cpu", "--out", str(tmp_path / "flower"),
            "--cache", str(cache)]  # fmt: skip
    assert main(argv) == 0
    overrides = {
        "robots": 3,
        "rounds": 2,
        "local_steps": 5,
        "seeds": (0,),
        "methods": ("fleet_merge",),
        "device": "cpu",
    }
    config = resolve_config("digits", "smoke", overrides)
    inproc = json.loads(
        json.dumps(run_fleet(config, make_benchmark(config), tmp_path / "inproc", cache_dir=cache))
    )
    flower = json.loads((tmp_path / "flower" / "summary.json").read_text())
    assert set(flower) >= set(inproc) and flower["methods"].keys() == inproc["methods"].keys()
    assert flower["methods"]["fleet_merge"].keys() == inproc["methods"]["fleet_merge"].keys()
    for key in ("score_mean", "score_std", "per_task", "per_seed"):
        assert flower["methods"]["fleet_merge"][key] == pytest.approx(
            inproc["methods"]["fleet_merge"][key]
        ), key
    # Flower's bytes are measured (its messages as serialised), in process the weights' bytes
    sent, weights = (
        flower["methods"]["fleet_merge"]["comm_bytes"],
        inproc["methods"]["fleet_merge"]["comm_bytes"],
    )
    assert weights < sent < 1.05 * weights
    for name in ("config.json", "metrics.jsonl", "report.md", "plots/scores.png", "plots/rounds.png"):
        assert (tmp_path / "flower" / name).exists(), name
    for engine in ("flower", "inproc"):  # each round records its robots' own seconds apart from its wall time
        record = RunStore(tmp_path / engine).record("seed_0/fleet_merge/round_0001")
        assert record is not None and 0 < record["time/robot_max_s"] <= record["time/robots_s"], engine
    merged = RunStore(tmp_path / "flower").params("seed_0/fleet_merge/round_0001")
    local = RunStore(tmp_path / "inproc").params("seed_0/fleet_merge/round_0001")
    assert merged.keys() == local.keys()
    assert max(float((merged[k] - local[k]).abs().max()) for k in local) < 1e-5


@pytest.mark.slow
def test_flower_simulate_runs_regmean_on_the_nodes_as_fleetmerge_run_does(tmp_path: Path) -> None:
    """Issue 28's probe mergers on Flower: each node aligns its update on its own windows and sends
    its Gram matrices; the rounds' weights are the in-process run's bit for bit, and the Gram
    matrices are in the bytes measured on the wire."""
    common = ["--benchmark", "digits", "--preset", "smoke", "--robots", "3", "--rounds", "2", "--local-steps", "5",
              "--seeds", "0,", "--methods", "regmean", "--device", "cpu", "--cache", str(tmp_path / "cache")]  # fmt: skip
    assert main(["flower", "simulate", *common, "--out", str(tmp_path / "flower")]) == 0
    assert main(["run", *common, "--out", str(tmp_path / "inproc")]) == 0
    merged = RunStore(tmp_path / "flower").params("seed_0/regmean/round_0001")
    local = RunStore(tmp_path / "inproc").params("seed_0/regmean/round_0001")
    assert all(torch.equal(merged[k], local[k]) for k in local)
    rows = [json.loads(line) for line in (tmp_path / "flower" / "metrics.jsonl").read_text().splitlines()]
    ours = [json.loads(line) for line in (tmp_path / "inproc" / "metrics.jsonl").read_text().splitlines()]
    for row, mine in zip(rows, ours, strict=True):
        assert row["align/matched_correlation"] == mine["align/matched_correlation"]
        assert mine["comm/bytes_up"] < row["comm/bytes_up"] < 1.05 * mine["comm/bytes_up"]


@pytest.mark.slow
def test_flower_simulate_with_fedadam_matches_fleetmerge_run(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    common = ["--benchmark", "digits", "--preset", "smoke", "--robots", "3", "--rounds", "3", "--local-steps", "2", "--seeds", "0,",
              "--methods", "fedavg", "--device", "cpu", "--cache", str(cache), "--server-opt", "adam",
              "--server-lr", "1e-2", "--client-opt", "sgd", "--client-lr", "0.5"]  # fmt: skip
    assert main(["flower", "simulate", *common, "--out", str(tmp_path / "flower")]) == 0
    assert main(["run", *common, "--out", str(tmp_path / "inproc")]) == 0
    for name in ("round_0002", "server_0002"):
        merged = RunStore(tmp_path / "flower").params(f"seed_0/fedavg/{name}")
        local = RunStore(tmp_path / "inproc").params(f"seed_0/fedavg/{name}")
        assert merged.keys() == local.keys() and "step" in RunStore(tmp_path / "inproc").params(
            "seed_0/fedavg/server_0002"
        )
        assert max(float((merged[k] - local[k]).abs().max()) for k in local) < 1e-5, name


@pytest.mark.slow
def test_flower_simulate_with_int8_updates_matches_fleetmerge_run_and_measures_its_bytes(
    tmp_path: Path,
) -> None:
    common = ["--benchmark", "digits", "--preset", "smoke", "--robots", "3", "--rounds", "3", "--local-steps", "2",
              "--seeds", "0,", "--methods", "fedavg", "--device", "cpu", "--cache", str(tmp_path / "cache"),
              "--compress", "int8"]  # fmt: skip
    assert main(["flower", "simulate", *common, "--out", str(tmp_path / "flower")]) == 0
    assert main(["run", *common, "--out", str(tmp_path / "inproc")]) == 0
    merged = RunStore(tmp_path / "flower").params("seed_0/fedavg/round_0002")
    local = RunStore(tmp_path / "inproc").params("seed_0/fedavg/round_0002")
    assert all(torch.equal(merged[k], local[k]) for k in local)  # the same codes, decoded the same way
    rows = [json.loads(line) for line in (tmp_path / "flower" / "metrics.jsonl").read_text().splitlines()]
    ours = [json.loads(line) for line in (tmp_path / "inproc" / "metrics.jsonl").read_text().splitlines()]
    for row, mine in zip(rows, ours, strict=True):
        assert row["comm/codec"] == mine["comm/codec"] == "int8"
        per_robot = row["comm/per_robot"]
        assert sorted(per_robot) == ["0", "1", "2"]
        assert row["comm/bytes_up"] == sum(x["up"] for x in per_robot.values())
        for way in ("down", "up"):  # the arrays' headers and the configuration on top of the codes
            assert mine[f"comm/bytes_{way}"] < row[f"comm/bytes_{way}"] < 1.15 * mine[f"comm/bytes_{way}"]


@pytest.mark.slow
def test_flower_simulate_judges_by_the_holders_rule_as_fleetmerge_run_does(tmp_path: Path) -> None:
    """``--direction-rule holders`` on Flower: the server takes each robot's tasks from the fleet's
    data and its memory judges every round as the in-process loop's (the same closest calls)."""
    common = ["--benchmark", "digits", "--preset", "smoke", "--robots", "3", "--rounds", "3", "--local-steps", "2",
              "--seeds", "0,", "--methods", "fedavg", "--device", "cpu", "--cache", str(tmp_path / "cache"),
              "--direction-screen", "--direction-rule", "holders", "--direction-memory", "0.9"]  # fmt: skip
    assert main(["flower", "simulate", *common, "--out", str(tmp_path / "flower")]) == 0
    assert main(["run", *common, "--out", str(tmp_path / "inproc")]) == 0
    rows = [json.loads(line) for line in (tmp_path / "flower" / "metrics.jsonl").read_text().splitlines()]
    ours = [json.loads(line) for line in (tmp_path / "inproc" / "metrics.jsonl").read_text().splitlines()]
    closest = [row["screen/min_cosine"] for row in rows]
    assert all(c is not None for c in closest[1:])  # every robot shares digits with the others: judged
    assert closest == pytest.approx([mine["screen/min_cosine"] for mine in ours], abs=1e-6)
    merged = RunStore(tmp_path / "flower").params("seed_0/fedavg/round_0002")
    local = RunStore(tmp_path / "inproc").params("seed_0/fedavg/round_0002")
    assert max(float((merged[k] - local[k]).abs().max()) for k in local) < 1e-5


def test_robot_resources_ray_cannot_give_are_refused_before_the_run_directory(tmp_path: Path) -> None:
    import torch

    out = tmp_path / "run"
    base = ["flower", "simulate", "--preset", "smoke", "--out", str(out), "--cache", str(tmp_path / "cache")]
    with pytest.raises(SystemExit, match="--cpus-per-robot must be > 0"):
        main([*base, "--cpus-per-robot", "0"])
    if not torch.cuda.is_available():
        with pytest.raises(SystemExit, match="torch sees no CUDA device on this machine: drop the option"):
            main([*base, "--gpus-per-robot", "0.5"])
    for option, value, message in (("--reply-poll", "-1", "reply_poll must be >= 0"),
                                   ("--min-robots", "0", "min_robots must be >= 1")):  # fmt: skip
        with pytest.raises(SystemExit, match=message):  # the Flower settings too, before the directory
            main([*base, option, value])
    assert not out.exists()


def test_the_run_config_is_flat_and_one_key_overrides_one_setting(tmp_path: Path) -> None:
    config = resolve_config("digits", "smoke", {**TINY, "seeds": (0, 2), "options": {"alpha": 0.3}})
    settings = FlowerSettings(config, 0, "fleet_merge", str(tmp_path), str(tmp_path))
    user = settings.to_user_config()
    assert user["fleet.rounds"] == config.rounds and user["fleet.local-steps"] == config.local_steps
    assert user["fleet.seeds"] == "0,2" and user["fleet.options.alpha"] == 0.3 and "config" not in user
    changed = {
        **user,
        "fleet.rounds": 7,
        "fleet.train.lr": "0.01",
        "fleet.seeds": "0,1,2",
        "fleet.compress.codec": "int8",
    }
    got = FlowerSettings.from_user_config(changed).config
    assert (got.rounds, got.train.lr, got.seeds, got.compress.codec) == (7, 0.01, (0, 1, 2), "int8")
    assert (
        replace(got, rounds=config.rounds, train=config.train, seeds=config.seeds, compress=config.compress)
        == config
    )
    with pytest.raises(
        ValueError, match=r"unknown run config key fleet.no-such; the fleet's settings are \["
    ):
        FlowerSettings.from_user_config({**user, "fleet.no-such": 1})
    old = {k: v for k, v in user.items() if not k.startswith("fleet.")} | {
        "config": json.dumps(config.to_json())
    }
    assert FlowerSettings.from_user_config(old) == settings  # an app directory of an earlier fleetmerge


def test_the_app_directorys_config_reads_back_through_flowers_own_flattening(tmp_path: Path) -> None:
    import tomllib

    from flwr.common.config import flatten_dict

    from fleetmerge.flower.deploy import write_app

    config = resolve_config("digits", "smoke", {**TINY, "options": {"alpha": 0.3}})
    settings = FlowerSettings(config, 0, "fedavg", str(tmp_path / "out"), str(tmp_path / "cache"))
    app = tomllib.loads(write_app(tmp_path / "app", settings).read_text())
    assert FlowerSettings.from_user_config(flatten_dict(app["tool"]["flwr"]["app"]["config"])) == settings


def test_the_app_command_says_how_many_supernodes_a_local_flwr_run_needs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Plain `flwr run .` gets the local SuperLink's 2 virtual SuperNodes (Flower >= 1.32), and a
    3-robot app then waits for a third: the app command prints the run line with the right size."""
    argv = ["flower", "app", "--preset", "smoke", "--robots", "3", "--app-dir", str(tmp_path / "app"),
            "--method", "regmean", "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "cache")]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr()
    assert printed.out.strip() == str(tmp_path / "app" / "pyproject.toml")
    assert "flwr run . --federation-config num-supernodes=3" in printed.err
    assert "flwr federation simulation-config --num-supernodes 3" in printed.err


def test_a_flower_run_directory_is_refused_for_another_fleet_and_reported_while_partial(
    tmp_path: Path,
) -> None:
    from fleetmerge.fleet.phases import method_record
    from fleetmerge.flower.summary import ensure_run_config
    from fleetmerge.runs.partial import partial_summary

    config = resolve_config("digits", "smoke", {**TINY, "seeds": (0, 1)})
    out = tmp_path / "run"
    ensure_run_config(out, config)
    ensure_run_config(out, config)  # the next flwr run of the same fleet (another seed) shares it
    with pytest.raises(
        ValueError, match=r"holds a run of another configuration \(it differs in \['rounds'\]\)"
    ):
        ensure_run_config(out, replace(config, rounds=config.rounds + 1))
    record = method_record(
        "fleet_merge", {"digit_0": 0.5, "digit_1": 0.7}, 1000, 3.0, rounds=2, engine="flower"
    )
    RunStore(out).save("seed_0/fleet_merge/flower_result", None, record)
    summary = partial_summary(out)  # seed 1 is still to run
    assert summary["methods"]["fleet_merge"]["per_seed"] == [pytest.approx(0.6)]
    assert summary["partial"]["missing"] == ["seed 1: fleet_merge"]
