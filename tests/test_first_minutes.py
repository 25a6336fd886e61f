"""What a newcomer sees (issue 30): a score line as each method of a seed finishes, a table that says
how to read it, report and results on a run that has not finished, and --jobs chosen from the cores."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from fleetmerge.cli.jobs import resolve_jobs, usable_cores
from fleetmerge.cli.main import main
from fleetmerge.eval.reading import reading

METHODS = "local,oneshot_fedavg,oneshot_fleet_merge,fedavg,fleet_merge,joint"


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str, str]:
    """A real digits run of two seeds (one process), its terminal output and its error stream."""
    root = tmp_path_factory.mktemp("first")
    out = root / "run"
    import contextlib
    import io

    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        main(["run", "--benchmark", "digits", "--preset", "smoke", "--methods", METHODS, "--seeds", "0,1",
              "--rounds", "2", "--jobs", "1", "--cache", str(root / "cache"), "--out", str(out)])  # fmt: skip
    return out, stdout.getvalue(), stderr.getvalue()


def test_each_method_of_each_seed_prints_its_score_as_it_finishes(finished: tuple[Path, str, str]) -> None:
    out, _, err = finished
    summary = json.loads((out / "summary.json").read_text())
    lines = [line for line in err.splitlines() if line.startswith("seed ")]
    assert len(lines) == 2 * len(METHODS.split(","))
    for seed_index, seed in enumerate((0, 1)):
        for method in METHODS.split(","):
            score = summary["methods"][method]["per_seed"][seed_index]
            assert any(
                line.split()[:3] == ["seed", str(seed), method] and f"{score:.3f}" in line for line in lines
            ), (seed, method)


def test_the_table_says_what_the_score_is_and_where_alignment_lifted_a_merge(
    finished: tuple[Path, str, str],
) -> None:
    out, text, _ = finished
    text = " ".join(text.split())
    summary = json.loads((out / "summary.json").read_text())
    m = {name: v["score_mean"] for name, v in summary["methods"].items()}
    assert "score: test accuracy on each digit class" in text
    assert f"of joint training's {m['joint']:.3f}" in text
    if m["oneshot_fleet_merge"] > m["oneshot_fedavg"]:
        assert f"lifts the merge by {m['oneshot_fleet_merge'] - m['oneshot_fedavg']:+.3f}" in text
    else:
        assert "here aligning does not lift it" in text and "docs/results/alignment.md" in text
    assert (out / "report.md").read_text().count("score: test accuracy") == 1


def test_the_reading_names_the_page_where_one_shot_alignment_does_not_pay() -> None:
    method = {"per_seed": [0.1], "score_mean": 0.1}
    summary = {
        "seeds": [0],
        "start": "shared",
        "methods": {
            "oneshot_fedavg": {**method, "score_mean": 0.2},
            "oneshot_fleet_merge": method,
            "fedavg": method,
            "fleet_merge": method,
            "joint": {**method, "score_mean": 0.4},
        },
    }
    text = " ".join(reading(summary))
    assert "here aligning does not lift it" in text and "docs/results/alignment.md" in text
    assert "25% of joint training's 0.400" in text
    assert "FedAvg, FLEET-MERGE score alike on every seed" in text
    with_regmean = {**summary["methods"], "regmean": {**method, "score_mean": 0.3}}
    text = " ".join(reading({**summary, "methods": with_regmean}))
    assert "the best merge (RegMean) scores 0.300: 75% of joint" in text  # a probe merger counts


def test_report_and_results_show_what_an_unfinished_run_has_finished(
    finished: tuple[Path, str, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Prepare: the finished run as it stood before seed 1's joint training and the summary
    run = tmp_path / "cut"
    shutil.copytree(finished[0], run)
    for name in ("summary.json", "report.md"):
        (run / name).unlink()
    shutil.rmtree(run / "state" / "seed_1" / "joint")
    # Execute
    main(["report", str(run)])
    report = " ".join(capsys.readouterr().out.split())  # the notes are wrapped for the terminal
    main(["results", str(run), "--out", str(tmp_path / "page.md")])
    page = (tmp_path / "page.md").read_text()
    # Assert: every finished method over its seeds, the missing one named, marked partial
    assert "joint (1 of 2 seeds)" in report and "fedavg (1 of 2 seeds)" not in report
    assert "PARTIAL: the run has not finished; this is what seeds 0, 1 have finished" in report
    assert "Still to run: seed 1: joint" in report and f"--out {run} --resume" in report
    assert "**PARTIAL" in (run / "report.md").read_text() and "**PARTIAL" in page
    assert not (run / "summary.json").exists()  # still an unfinished run for --resume
    finished_fedavg = json.loads((finished[0] / "summary.json").read_text())["methods"]["fedavg"]
    assert f"{finished_fedavg['score_mean']:.3f}" in report


def test_jobs_default_to_the_seeds_the_cores_can_hold() -> None:
    cores = usable_cores()
    assert resolve_jobs(None, seeds=1) == 1
    assert resolve_jobs(None, seeds=64) == min(64, cores)
    assert resolve_jobs(None, seeds=64, threads=cores) == 1
    assert resolve_jobs(3, seeds=5) == 3
    with pytest.raises(SystemExit):
        main(["run", "--benchmark", "digits", "--jobs", "0"])


def test_the_bar_weighs_each_event_by_its_training_and_fills_exactly() -> None:
    from fleetmerge.cli.main import build_parser
    from fleetmerge.cli.options import config_from_args
    from fleetmerge.cli.progress import event_work, expected_work

    args = build_parser().parse_args(["run", "--benchmark", "digits", "--preset", "smoke", "--seeds", "0,1"])
    config = config_from_args(args)
    labels = [f"local robot {r}" for r in range(config.robots)]
    labels += [f"one-shot {m.removeprefix('oneshot_')}" for m in config.methods if m.startswith("oneshot_")]
    labels += [f"{m} round {r + 1}/{config.rounds}" for m in ("fedavg", "git_rebasin", "fleet_merge")
               for r in range(config.rounds)]  # fmt: skip
    labels.append("joint")
    assert 2 * sum(event_work(config, label) for label in labels) == expected_work(config)
    local, one_round = event_work(config, "local robot 0"), event_work(config, "seed 1: fedavg round 2/3")
    assert local == config.rounds * config.local_steps and one_round == config.robots * config.local_steps
    assert event_work(config, "joint") == config.robots * local


def test_plots_name_methods_and_paths_in_plain_words() -> None:
    from fleetmerge.eval.order import label, path_label

    assert label("oneshot_fleet_merge") == "FLEET-MERGE, one-shot" and label("new_method") == "new_method"
    assert path_label("score/local0-local1/aligned") == "robot 0 to robot 1, aligned"
    assert path_label("loss/local0-joint") == "robot 0 to joint (pooled data)"


def test_the_rounds_plot_draws_every_round_even_when_one_is_scored(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import matplotlib.pyplot as plt

    from fleetmerge.eval import plots

    rows = [{"method": "fedavg", "round": r, "train/loss": 2.0 - r} for r in range(3)]
    rows[-1]["eval/score_mean"] = 0.5
    seen: list[list[int]] = []
    save = plots._save

    def keep(fig: object, path: Path) -> Path:
        seen.extend(list(line.get_xdata()) for ax in fig.axes for line in ax.get_lines())  # type: ignore[attr-defined]
        return save(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    plots.plot_rounds(rows, tmp_path / "rounds.png")
    plt.close("all")
    assert seen == [[1, 2, 3], [3]]  # the loss at every round, the score where it was taken


def test_resume_on_a_finished_run_changes_nothing_and_says_so(
    finished: tuple[Path, str, str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "done"
    shutil.copytree(finished[0], run)
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    main(["run", "--benchmark", "digits", "--preset", "smoke", "--methods", METHODS, "--seeds", "0,1",
          "--rounds", "2", "--jobs", "1", "--cache", str(run.parent / "cache"), "--out", str(run),
          "--resume"])  # fmt: skip
    captured = capsys.readouterr()
    assert "has finished; there is nothing to resume and nothing was changed" in captured.err
    assert captured.out.startswith("method ")
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before


def test_resume_on_a_directory_that_does_not_exist_is_refused(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="--resume: .*nope does not exist, so there is no run to continue"):
        main(
            ["run", "--benchmark", "digits", "--preset", "smoke", "--out", str(tmp_path / "nope"), "--resume"]
        )
    assert not (tmp_path / "nope").exists()


def test_a_run_assembled_from_another_runs_state_reuses_it_and_adds_methods(
    finished: tuple[Path, str, str], tmp_path: Path
) -> None:
    """The documented way to add a method to a finished run: copy its state/ into a new directory
    and --resume there with the longer method list (a regression refused it as 'not a fleetmerge run
    directory'). What was stored is read back, not recomputed."""
    run = tmp_path / "more"
    run.mkdir()
    shutil.copytree(finished[0] / "state", run / "state")
    stored = {p: p.stat().st_mtime_ns for p in (run / "state").rglob("*.safetensors")}
    main(["run", "--benchmark", "digits", "--preset", "smoke", "--methods", METHODS + ",oneshot_git_rebasin",
          "--seeds", "0,1", "--rounds", "2", "--jobs", "1", "--cache", str(finished[0].parent / "cache"),
          "--out", str(run), "--resume"])  # fmt: skip
    summary = json.loads((run / "summary.json").read_text())
    before = json.loads((finished[0] / "summary.json").read_text())
    assert set(summary["methods"]) == {*before["methods"], "oneshot_git_rebasin"}
    for method, result in before["methods"].items():
        assert summary["methods"][method]["per_seed"] == result["per_seed"], method
    assert all(p.stat().st_mtime_ns == t for p, t in stored.items())
    other = tmp_path / "other"
    (other / "state").mkdir(parents=True)
    with pytest.raises(SystemExit, match="not a fleetmerge run directory"):  # without --resume: refused
        main(["run", "--benchmark", "digits", "--preset", "smoke", "--seeds", "0", "--out", str(other)])


def test_the_bar_measures_its_rate_from_the_first_seed_that_starts_training(
    capsys: pytest.CaptureFixture[str],
) -> None:
    import re
    import time

    from fleetmerge.cli.progress import progress_bar
    from fleetmerge.fleet.seed import STARTED, ScoreLine

    bar, progress = progress_bar("t", total=10, initial=2, work=lambda label: 3)
    created = bar.start_t
    time.sleep(0.05)  # preparing the data: no training yet
    progress(STARTED)
    assert bar.start_t > created and bar.n == 2  # the clock restarted, the kept steps still count
    progress(ScoreLine("seed 0  local  0.5  (1 s)"))
    progress("local robot 0")
    progress(STARTED)  # a later seed's start changes nothing
    assert bar.n == 5
    bar.close()
    shown = capsys.readouterr().err  # a resumed run never shows a negative rate or time left
    assert "2/10" in shown and not re.search(r"<-|-[0-9.]+\w*/s", shown), shown
