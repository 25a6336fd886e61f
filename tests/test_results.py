"""docs/results pages: the paper's figures are set beside a run's, labelled as the paper's."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleetmerge.eval.results import paper_comparison


def _method(score: float, std: float = 0.0) -> dict[str, Any]:
    return {"score_mean": score, "score_std": std, "per_task": {}, "comm_bytes": 0, "wall_s": 0.0}


def test_paper_figures_are_set_beside_the_best_matching_methods() -> None:
    # Prepare: a tools summary with hand-picked scores
    summary = {
        "benchmark": "tools",
        "methods": {
            "local": _method(0.30),
            "fedavg": _method(0.40, 0.05),
            "git_rebasin": _method(0.35),
            "fleet_merge": _method(0.55, 0.10),
            "oneshot_fleet_merge": _method(0.20),
            "joint": _method(0.70, 0.02),
        },
    }
    # Execute
    text = "\n".join(paper_comparison(summary))
    # Assert: each paper row meets the best of its methods; a missing method family is a dash
    assert "| FLEET-MERGE | 0.65 | 0.55 ± 0.10 (fleet_merge); oneshot_fleet_merge 0.20 |" in text
    assert "| best baseline | 0.44 | 0.40 ± 0.05 (fedavg); local 0.30, git_rebasin 0.35 |" in text
    assert "| joint training | ≈0.82 | 0.70 ± 0.02 (joint) |" in text
    assert "paper's numbers" in text
    del summary["methods"]["joint"]  # type: ignore[attr-defined]
    assert "| joint training | ≈0.82 | — |" in "\n".join(paper_comparison(summary))


def test_a_run_beyond_the_papers_task_gets_no_comparison() -> None:
    method = {**_method(0.5), "per_task": {"wrench/tool0": 0.5, "hammer/tool0": 0.5}}
    lines = paper_comparison({"benchmark": "tools", "methods": {"fleet_merge": method}})
    assert "not set beside it" in lines[0] and not any("0.65" in line for line in lines)
    method["per_task"] = {"wrench/tool0": 0.5, "wrench/tool1": 0.5}
    assert any(
        "| FLEET-MERGE | 0.65 |" in line
        for line in paper_comparison({"benchmark": "tools", "methods": {"fleet_merge": method}})
    )


def test_benchmarks_without_paper_figures_get_no_comparison() -> None:
    assert paper_comparison({"benchmark": "digits", "methods": {"local": _method(0.9)}}) == []


def test_the_settings_line_names_a_server_optimiser_and_the_robots_optimiser() -> None:
    from fleetmerge.eval.results import _settings
    from fleetmerge.fleet.config import FleetConfig
    from fleetmerge.fleet.server import ServerOptConfig

    plain = {"config": FleetConfig().to_json()}
    assert "server" not in _settings(plain)
    adam = FleetConfig(server=ServerOptConfig("adam", lr=3e-3, client_opt="sgd", client_lr=0.1))
    assert "server adam lr=0.003, robots in rounds sgd 0.1" in _settings({"config": adam.to_json()})
    cosine = FleetConfig(server=ServerOptConfig("adam", lr=3e-3, schedule="cosine"))
    assert "server adam lr=0.003 cosine, robots in rounds" in _settings({"config": cosine.to_json()})


def test_the_settings_line_gives_the_alignment_steps_of_both_phases() -> None:
    from fleetmerge.eval.results import _settings
    from fleetmerge.fleet.config import FleetConfig
    from fleetmerge.merge import AlignConfig

    config = FleetConfig(align=AlignConfig(steps=40), round_align_steps=5).to_json()
    assert "align steps=40 (per round 5)" in _settings({"config": config})
    del config["round_align_steps"]  # a run directory from before the field was recorded
    assert "align steps=40 init_diag" in _settings({"config": config})


def test_the_settings_line_gives_the_training_optimiser() -> None:
    from dataclasses import replace

    from fleetmerge.eval.results import _settings
    from fleetmerge.fleet.config import FleetConfig

    config = FleetConfig()
    config = replace(config, train=replace(config.train, lr=3e-3, batch_size=16))
    assert "training adamw lr=0.003 batch=16" in _settings({"config": config.to_json()})


def test_a_run_of_joint_training_alone_gets_no_round_or_barrier_plots(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from fleetmerge.eval.report import write_report

    joint = {**_method(0.3), "per_task": {"wrench/tool0": 0.3}, "per_task_std": {"wrench/tool0": 0.0}}
    summary = {"benchmark": "tools", "preset": "large", "seeds": [3], "methods": {"joint": joint}}
    plots = tmp_path / "plots"
    plots.mkdir()
    (plots / "rounds.png").write_bytes(b"stale")  # from an earlier report of the same directory
    text = write_report(tmp_path, {**summary, "barriers": {"3": {}}}, [{"method": "joint"}]).read_text()
    assert sorted(p.name for p in plots.iterdir()) == ["scores.png"]
    assert "per round" not in text and "Barriers" not in text
    fedavg = {"method": "fedavg", "round": 0, "seed": 3, "eval/score_mean": 0.4}
    summary["methods"]["fedavg"] = joint  # type: ignore[index]
    text = write_report(tmp_path, summary, [fedavg]).read_text()
    assert (plots / "rounds.png").stat().st_size > 100 and "per round" in text


def test_runs_of_ten_or_more_tasks_count_the_tasks_solved_overall_and_per_seed(tmp_path: Any) -> None:
    import json

    from fleetmerge.eval.results import solved_table

    tasks = [f"task{i}" for i in range(10)]
    per_seed = {0: [0.6] * 9 + [0.0], 1: [0.4] * 2 + [1.0] * 8}  # seed 0: 9 solved, seed 1: 8
    for seed, scores in per_seed.items():
        record = tmp_path / "state" / f"seed_{seed}" / "fedavg" / "result.json"
        record.parent.mkdir(parents=True)
        record.write_text(json.dumps({"per_task": dict(zip(tasks, scores, strict=True))}))
    mean = {t: (a + b) / 2 for t, a, b in zip(tasks, per_seed[0], per_seed[1], strict=True)}
    summary = {
        "benchmark": "metaworld",
        "seeds": [0, 1],
        "methods": {"fedavg": {**_method(0.6), "per_task": mean}},
    }
    text = "\n".join(solved_table(tmp_path, summary))
    # task0/1 average 0.5 (solved on the mean), task9 0.5 too: 10 of 10 on the mean, 9 and 8 per seed
    assert "| fedavg | 10 / 10 | 9, 8 |" in text
    summary["seeds"] = [0, 1, 2]  # a seed without a record shows a dash, not a made-up count
    assert "| fedavg | 10 / 10 | 9, 8, – |" in "\n".join(solved_table(tmp_path, summary))
    few = {
        "benchmark": "metaworld",
        "seeds": [0],
        "methods": {"fedavg": {**_method(0.6), "per_task": {"a": 1.0}}},
    }
    assert solved_table(tmp_path, few) == []
    assert solved_table(tmp_path, {**summary, "benchmark": "digits"}) == []  # accuracies, not successes


def _run_dir(
    tmp_path: Any, name: str, rounds: int, fedavg: list[float], fleet_merge: list[float] | None
) -> Any:
    """A finished run directory of two seeds (digits, 100 local steps, fraction 0.5, independent)."""
    import json

    methods = {"fedavg": fedavg} if fleet_merge is None else {"fedavg": fedavg, "fleet_merge": fleet_merge}
    summary = {
        "benchmark": "digits",
        "preset": "default",
        "seeds": [0, 1],
        "methods": {
            m: {**_method(sum(v) / 2, abs(v[0] - v[1]) / 2), "per_seed": v, "per_task": {"t": sum(v) / 2}}
            | {"per_task_std": {"t": 0.0}}
            for m, v in methods.items()
        },
    }
    config = {
        "config": {
            "rounds": rounds,
            "local_steps": 100,
            "fraction": 0.5,
            "start": "independent",
            "align": {"steps": 100, "init_diag": 0.1},
        },
        "versions": {"fleetmerge": "0", "torch": "0"},
    }
    (tmp_path / name).mkdir()
    (tmp_path / name / "summary.json").write_text(json.dumps(summary))
    (tmp_path / name / "config.json").write_text(json.dumps(config))
    return tmp_path / name


def test_a_page_of_several_runs_opens_with_one_table_and_pairs_the_gain_by_seed(tmp_path: Any) -> None:
    import json

    from fleetmerge.eval.results import write_results

    # seed 0 gains 0.3, seed 1 loses 0.1: the paired gain is +0.1 ± 0.2, whatever the spreads
    a = _run_dir(tmp_path, "a", 2, [0.2, 0.6], [0.5, 0.5])
    b = _run_dir(tmp_path, "b", 5, [0.9, 0.9], None)
    text = write_results([a, b], tmp_path / "page.md", "T", "cmd").read_text()
    assert (
        "| `a` | 2 | 2 × 100 | 0.5 | independent | 0.400 ± 0.200 | 0.500 ± 0.000 | +0.100 ± 0.200 |" in text
    )
    assert "| `b` | 2 | 5 × 100 | 0.5 | independent | 0.900 ± 0.000 | – | – |" in text
    config = json.loads((b / "config.json").read_text())
    config["config"]["align"]["init"] = "weight_matching"  # a setting the row must not hide
    (b / "config.json").write_text(json.dumps(config))
    text = write_results([a, b], tmp_path / "page.md", "T", "cmd").read_text()
    assert "| `b` | 2 | 5 × 100 | 0.5 | independent, align init weight_matching | 0.900" in text
    assert "init_diag=0.1, align init weight_matching" in text  # and the run's own settings line names it
    config["config"]["align_on_robot"] = False  # FLEET-MERGE aligned data-free, on the server
    (b / "config.json").write_text(json.dumps(config))
    text = write_results([a, b], tmp_path / "page.md", "T", "cmd").read_text()
    assert (
        "| `b` | 2 | 5 × 100 | 0.5 | independent, align init weight_matching, align data-free | 0.900" in text
    )
    assert "init_diag=0.1, align init weight_matching, align data-free" in text  # the settings line too
    assert text.index("fleet_merge − fedavg") < text.index("## digits / default — `a`")
    single = write_results([a], tmp_path / "one.md", "T", "cmd").read_text()
    assert "| run | seeds |" not in single  # one run: no overview, its own table says it all
    # the paired differences, with the sample std and a 95 % t interval (t(0.975, 1) = 12.706)
    assert "| `a` | fleet_merge − fedavg | 2 | +0.100 | 0.283 | [-2.441, +2.641] | not resolved |" in single
    assert "population standard deviation over seeds (numpy's default, ddof = 0)" in single


def test_a_fleet_merge_variant_without_fedavg_is_paired_with_the_fedavg_of_its_sibling_run(
    tmp_path: Any,
) -> None:
    import json

    from fleetmerge.eval.paired import FEDAVG_KEYS
    from fleetmerge.eval.results import write_results

    base = _run_dir(tmp_path, "base", 5, [0.2, 0.6], [0.5, 0.5])
    variant = _run_dir(tmp_path, "variant", 5, [0.0, 0.0], [0.4, 0.9])  # its FedAvg is dropped below
    other = _run_dir(tmp_path, "other", 2, [0.1, 0.1], None)  # another budget: not a sibling
    for run in (base, variant, other):
        config = json.loads((run / "config.json").read_text())
        same = {"train": {"lr": 1e-3, "batch_size": 64}, "server": {"name": "none"}, "options": {}}
        config["config"] |= {k: config["config"].get(k, same.get(k, f"same {k}")) for k in FEDAVG_KEYS}
        config["config"]["align_on_robot"] = run != variant  # the variant aligns data-free
        (run / "config.json").write_text(json.dumps(config))
    summary = json.loads((variant / "summary.json").read_text())
    del summary["methods"]["fedavg"]
    (variant / "summary.json").write_text(json.dumps(summary))
    text = write_results([base, variant, other], tmp_path / "page.md", "T", "cmd").read_text()
    # seed by seed against base's FedAvg (0.2, 0.6): +0.2 and +0.3
    assert (
        "| `variant` | 2 | 5 × 100 | 0.5 | independent, align data-free | – | 0.650 ± 0.250 | +0.250 ± 0.050 (FedAvg of `base`) |"
        in text
    )
    config = json.loads((variant / "config.json").read_text())
    config["config"]["train"]["lr"] = 3e-3  # a FedAvg of other settings is no baseline
    (variant / "config.json").write_text(json.dumps(config))
    text = write_results([base, variant, other], tmp_path / "page.md", "T", "cmd").read_text()
    assert "| `variant` | 2 | 5 × 100 | 0.5 | independent, align data-free | – | 0.650 ± 0.250 | – |" in text
    summary = json.loads((other / "summary.json").read_text())
    summary["methods"]["local"] = summary["methods"]["fedavg"] | {"score_mean": 0.95}
    (other / "summary.json").write_text(json.dumps(summary))
    text = write_results([base, variant, other], tmp_path / "page.md", "T", "cmd").read_text()
    assert (
        "| start | local | fedavg | fleet_merge | fleet_merge − fedavg |" in text
    )  # a column once a run has it


def test_fleetmerge_results_prints_the_table_over_its_runs(tmp_path: Any, capsys: Any) -> None:
    from fleetmerge.cli.main import main

    _run_dir(tmp_path, "a", 2, [0.2, 0.6], [0.5, 0.5])
    _run_dir(tmp_path, "b", 5, [0.9, 0.9], None)
    assert main(["results", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "p.md")]) == 0
    out = capsys.readouterr().out
    assert "a    2      2 × 100" in out and "+0.100 ± 0.200" in out and out.rstrip().endswith("p.md")


def test_a_gain_of_zero_up_to_rounding_reads_plus_zero() -> None:
    from fleetmerge.eval.results import _paired_gain

    merged = {"per_seed": [0.12, 0.13999999999999999, 0.22000000000000003]}  # a run's own summary
    fedavg = {"per_seed": [0.08, 0.2, 0.2]}
    assert float(np.subtract(merged["per_seed"], fedavg["per_seed"]).mean()) < 0  # the float error
    assert _paired_gain(merged, fedavg).startswith("+0.000 ± ")


def test_report_and_results_say_which_it_is_a_missing_directory_a_non_run_or_an_unfinished_run(
    tmp_path: Path,
) -> None:
    from fleetmerge.cli.main import main

    (tmp_path / "empty").mkdir()
    (tmp_path / "unfinished").mkdir()
    (tmp_path / "unfinished" / "config.json").write_text("{}")
    for command in (["report"], ["results", "--out", str(tmp_path / "page.md")]):
        with pytest.raises(
            SystemExit, match="nope does not exist: give the directory a fleetmerge run wrote"
        ):
            main([command[0], str(tmp_path / "nope"), *command[1:]])
        with pytest.raises(SystemExit, match="empty is not a fleetmerge run directory"):
            main([command[0], str(tmp_path / "empty"), *command[1:]])
        hint = (
            r"unfinished has not finished \(no summary.json yet\), nor any method of any seed: run the "
            "command that started it again with --resume"
        )
        with pytest.raises(SystemExit, match=hint):
            main([command[0], str(tmp_path / "unfinished"), *command[1:]])
