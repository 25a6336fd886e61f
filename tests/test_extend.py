"""``fleetmerge run --extend``: a finished run given more rounds is the longer run a fresh start gives."""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from safetensors.torch import load_file

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.cli.main import main
from fleetmerge.cli.progress import rounds_done
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.server import ServerOptConfig
from fleetmerge.runs.rescore import rescore_run
from fleetmerge.runs.run import RunDirError, run_fleet
from tiny import TINY_FLEET, without_times

FEDADAM = ServerOptConfig("adam", lr=1e-2, client_opt="sgd", client_lr=0.5)


def _config(rounds: int, **overrides: Any) -> FleetConfig:
    settings = {
        **TINY_FLEET,
        "rounds": rounds,
        "seeds": (0, 1),
        "methods": ("fedavg", "fleet_merge"),
        "finetune_steps": 2,
        "eval_every": 2,
        "server": FEDADAM,
        "options": {"eval_episodes": 3},
    }
    return resolve_config("linear", "smoke", {**settings, **overrides})


def test_more_rounds_continue_a_finished_run_to_the_longer_runs_numbers(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    longer = _config(4)
    fresh = run_fleet(longer, make_benchmark(longer), tmp_path / "fresh", cache_dir=cache)
    shorter = _config(2)
    first = run_fleet(shorter, make_benchmark(shorter), tmp_path / "run", cache_dir=cache)
    rescore_run(tmp_path / "run", 5, cache_dir=cache, make_benchmark=make_benchmark)  # of the 2-round merge
    assert first["methods"]["fedavg"]["per_seed"] != fresh["methods"]["fedavg"]["per_seed"]
    assert (
        rounds_done(tmp_path / "run", longer) == 2 * 2 * 2
    )  # 2 seeds × 2 merges × 2 rounds: the bar's start
    before = {p: p.read_bytes() for p in (tmp_path / "run").rglob("*") if p.is_file()}
    shutil.copytree(tmp_path / "run", tmp_path / "kept", copy_function=os.link)  # as `cp -al` does
    extended = run_fleet(longer, make_benchmark(longer), tmp_path / "run", cache_dir=cache, extend=True)
    for path, content in before.items():  # every file is replaced, never written through the links
        assert (tmp_path / "kept" / path.relative_to(tmp_path / "run")).read_bytes() == content, path
    assert without_times(extended["methods"]) == without_times(fresh["methods"])
    assert set(extended["methods"]) == {"fedavg", "fleet_merge", "fleet_merge+finetune"}
    for seed in (0, 1):
        for method in ("fedavg", "fleet_merge"):
            name = f"state/seed_{seed}/{method}/round_0003.safetensors"
            a, b = load_file(str(tmp_path / "run" / name)), load_file(str(tmp_path / "fresh" / name))
            assert all((a[k] == b[k]).all() for k in a), (seed, method)
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [(r["method"], r["seed"], r["round"]) for r in rows] == [
        (m, s, r) for s in (0, 1) for m in ("fedavg", "fleet_merge") for r in range(4)
    ]
    again = rescore_run(tmp_path / "run", 5, cache_dir=cache, make_benchmark=make_benchmark)
    of_fresh = rescore_run(tmp_path / "fresh", 5, cache_dir=cache, make_benchmark=make_benchmark)
    assert again["methods"] == of_fresh["methods"]  # the 4-round merge scored, not the stored 2-round one
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["config"]["rounds"] == 4 and [e["rounds"] for e in saved["extended"]] == [2]
    assert saved["extended"][0]["wall_s_total"] == first["wall_s_total"]  # the 2 rounds' seconds
    assert extended["wall_s_total"] > first["wall_s_total"]  # they count in the 4-round run's total


def test_what_more_rounds_would_change_is_refused_with_the_reason(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    base = _config(2, seeds=(0,), finetune_steps=0, methods=("local", "fedavg", "joint"))
    run_fleet(base, make_benchmark(base), tmp_path / "run", cache_dir=cache)
    before = (tmp_path / "run" / "summary.json").read_text()

    def extend(config: FleetConfig) -> None:
        run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=cache, extend=True)

    with pytest.raises(RunDirError, match=r"local and one-shot models train rounds × local_steps"):
        extend(_config(4, seeds=(0,), finetune_steps=0, methods=("local", "fedavg", "joint")))
    with pytest.raises(RunDirError, match=r"differs in \['local_steps'\].*--rounds alone"):
        extend(_config(4, seeds=(0,), finetune_steps=0, methods=("local", "fedavg", "joint"), local_steps=3))
    with pytest.raises(RunDirError, match="fewer than the run's 2"):
        extend(_config(1, seeds=(0,), finetune_steps=0, methods=("local", "fedavg", "joint")))
    assert (tmp_path / "run" / "summary.json").read_text() == before  # a refusal changes nothing
    cosine = _config(2, seeds=(0,), finetune_steps=0, server=ServerOptConfig("adam", schedule="cosine"))
    run_fleet(cosine, make_benchmark(cosine), tmp_path / "cosine", cache_dir=cache)
    with pytest.raises(RunDirError, match="cosine server schedule"):
        run_fleet(
            _config(4, seeds=(0,), finetune_steps=0, server=ServerOptConfig("adam", schedule="cosine")),
            make_benchmark(cosine),
            tmp_path / "cosine",
            cache_dir=cache,
            extend=True,
        )
    with pytest.raises(FileNotFoundError, match="not a fleetmerge run directory"):
        extend_cfg = _config(4, seeds=(0,))
        run_fleet(extend_cfg, make_benchmark(extend_cfg), tmp_path / "none", cache_dir=cache, extend=True)
    argv = ["run", "--benchmark", "cartpole", "--preset", "smoke", "--extend", "--out", str(tmp_path / "rl")]
    with pytest.raises(SystemExit, match="--extend is for the data benchmarks, not cartpole"):
        main(argv)


def test_an_extension_may_lower_the_server_step_of_its_new_rounds_only(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    lower = ServerOptConfig("adam", lr=1e-2, client_opt="sgd", client_lr=0.5, lr_after=((2, 1e-3),))
    settings = {"seeds": (0,), "methods": ("fedavg",), "finetune_steps": 0}
    fresh_cfg = _config(4, server=lower, **settings)
    fresh = run_fleet(fresh_cfg, make_benchmark(fresh_cfg), tmp_path / "fresh", cache_dir=cache)
    constant = _config(4, **settings)
    run_fleet(constant, make_benchmark(constant), tmp_path / "constant", cache_dir=cache)
    short = _config(2, **settings)
    run_fleet(short, make_benchmark(short), tmp_path / "run", cache_dir=cache)

    def extend(server: ServerOptConfig) -> dict[str, Any]:
        config = _config(4, server=server, **settings)
        return run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=cache, extend=True)

    with pytest.raises(RunDirError, match="changes the step of round 1, which the run has done"):
        extend(replace(lower, lr_after=((1, 1e-3),)))
    with pytest.raises(RunDirError, match="only --server-lr-after may gain new steps"):
        extend(replace(lower, lr=2e-2))
    extended = extend(lower)
    assert without_times(extended["methods"]) == without_times(fresh["methods"])
    name = "state/seed_0/fedavg/round_0003.safetensors"
    a, b, c = (load_file(str(tmp_path / d / name)) for d in ("run", "fresh", "constant"))
    assert all((a[k] == b[k]).all() for k in a)  # the fresh run with the lower step, bit for bit
    assert any((a[k] != c[k]).any() for k in a)  # and not the constant one: the step did change
