"""The fleet loop end to end on tiny budgets: schema, resume, rejected updates, bad datasets."""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import pytest
import torch

from faults import Interrupt, crash_at
from fleetmerge.benchmarks.digits import DigitsFleet
from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.cli.progress import expected_steps
from fleetmerge.data import DatasetError
from fleetmerge.fleet.robot import TrainConfig, Update
from fleetmerge.fleet.rounds import UpdateHook
from fleetmerge.fleet.seed import Note, ScoreLine, Started
from fleetmerge.runs.processes import SeedProcessError, bound_cpu_heap
from fleetmerge.runs.run import RunDirError, run_fleet
from tiny import TINY_FLEET

TINY = TINY_FLEET


def _config(benchmark: str = "digits", **kw: object):  # type: ignore[no-untyped-def]
    return resolve_config(benchmark, "smoke", {**TINY, **kw})


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("cache")


@pytest.mark.parametrize("benchmark", ["digits", "linear"])
def test_run_writes_the_summary_schema_and_report(benchmark: str, cache: Path, tmp_path: Path) -> None:
    config = _config(benchmark, options={"eval_episodes": 8, "episodes": 16} if benchmark == "linear" else {})
    summary = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=cache)
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    assert set(on_disk["methods"]) == set(config.methods)
    for method in on_disk["methods"].values():
        assert {"score_mean", "score_std", "per_task", "comm_bytes", "wall_s"} <= set(method)
        assert all(0.0 <= v <= 1.0 for v in method["per_task"].values())
    assert on_disk["benchmark"] == benchmark and on_disk["preset"] == "smoke" and on_disk["seeds"] == [0]
    for name in ("config.json", "metrics.jsonl", "report.md", "plots/scores.png", "plots/rounds.png"):
        assert (tmp_path / "run" / name).exists(), name
    assert on_disk["methods"]["local"]["comm_bytes"] == 0
    assert on_disk["methods"]["joint"]["comm_bytes"] == on_disk["pooling_bytes"] > 0


def test_an_interrupted_run_resumes_to_the_same_numbers(cache: Path, tmp_path: Path) -> None:
    config = _config(methods=("local", "oneshot_fleet_merge", "fedavg", "fleet_merge"))
    straight = run_fleet(config, make_benchmark(config), tmp_path / "a", cache_dir=cache)

    with pytest.raises(Interrupt):
        run_fleet(
            config,
            make_benchmark(config),
            tmp_path / "b",
            cache_dir=cache,
            update_hook=crash_at("fleet_merge", 1),
        )
    assert not (tmp_path / "b" / "summary.json").exists()
    with pytest.raises(RunDirError, match="--resume"):
        run_fleet(config, make_benchmark(config), tmp_path / "b", cache_dir=cache)
    from fleetmerge.cli.progress import rounds_done

    events: list[str] = []
    before = rounds_done(tmp_path / "b", config)
    resumed = run_fleet(
        config, make_benchmark(config), tmp_path / "b", cache_dir=cache, resume=True, progress=events.append
    )
    for name, method in straight["methods"].items():
        assert resumed["methods"][name]["per_task"] == method["per_task"], name
    # the resumed run's bar starts at the stored rounds and every other step reports: it ends full
    steps = [e for e in events if not isinstance(e, Note)]  # score lines are printed, not counted
    assert before + len(steps) == expected_steps(config)
    assert sum(isinstance(e, ScoreLine) for e in events) == len(straight["methods"])  # one per method
    # its total time counts both processes that worked on it
    processes = json.loads((tmp_path / "b" / "processes.json").read_text())
    assert [p["finished"] for p in processes] == [False, True]
    assert resumed["wall_s_total"] == pytest.approx(sum(p["wall_s"] for p in processes))


@dataclass
class _NoEvaluation(DigitsFleet):
    """Digits that fails on any evaluation: a resumed run must take its evaluations from disk."""

    def evaluate(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        raise AssertionError("evaluated again on resume")


def test_a_resumed_run_reuses_every_stored_evaluation(cache: Path, tmp_path: Path) -> None:
    # stopped after its last step, before the summary was written: nothing is evaluated again
    # (local, iterative finals, fine-tuning, one-shot, joint and the barriers were all stored)
    config = _config(
        methods=("local", "oneshot_fleet_merge", "fedavg", "fleet_merge", "joint"), finetune_steps=3
    )
    straight = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=cache)
    (tmp_path / "run" / "summary.json").unlink()
    frozen = _NoEvaluation(robots=config.robots, **dict(config.options))
    resumed = run_fleet(config, frozen, tmp_path / "run", cache_dir=cache, resume=True)
    for name, method in straight["methods"].items():
        assert resumed["methods"][name]["per_task"] == method["per_task"], name
    assert json.loads(json.dumps(resumed["barriers"])) == json.loads(json.dumps(straight["barriers"]))


def test_seeds_in_parallel_processes_give_the_numbers_of_one_process(cache: Path, tmp_path: Path) -> None:
    config = _config(
        methods=("local", "oneshot_git_rebasin", "fedavg", "fleet_merge", "joint"), seeds=(0, 1, 2)
    )
    one = run_fleet(config, make_benchmark(config), tmp_path / "one", cache_dir=cache)
    labels: list[str] = []
    two = run_fleet(
        config, make_benchmark(config), tmp_path / "two", cache_dir=cache, jobs=2, progress=labels.append
    )
    assert two["jobs"] == 2 and "jobs" not in one  # the summary schema of one process is unchanged
    for name, method in one["methods"].items():
        assert two["methods"][name]["per_task"] == method["per_task"], name
        assert two["methods"][name]["per_seed"] == method["per_seed"], name
    assert two["barriers"] == one["barriers"]
    rows = [json.loads(line) for line in (tmp_path / "two" / "metrics.jsonl").read_text().splitlines()]
    assert [r["seed"] for r in rows] == sorted(r["seed"] for r in rows)  # in the configuration's order
    steps = [label for label in labels if not isinstance(label, Note)]
    assert len(steps) == expected_steps(config)  # the progress bar's total holds
    assert {label.split(":")[0] for label in steps} == {"seed 0", "seed 1", "seed 2"}
    scores = {label.split()[1] for label in labels if isinstance(label, ScoreLine)}  # relayed as such
    assert scores == {"0", "1", "2"}
    assert sum(isinstance(label, ScoreLine) for label in labels) == 3 * len(one["methods"])
    assert sum(isinstance(label, Started) for label in labels) == 3  # each seed says when it starts


@dataclass
class _DiesInAWorker(DigitsFleet):
    """Digits whose data step kills the process when it runs in a seed's worker process."""

    def prepare(self, cache_dir: Path, seed: int):  # type: ignore[no-untyped-def]
        if multiprocessing.parent_process() is not None and seed == 1:
            os._exit(3)
        return super().prepare(cache_dir, seed)


def test_a_dead_seed_process_names_the_remedy_and_the_run_resumes(cache: Path, tmp_path: Path) -> None:
    config = _config(methods=("local", "fedavg"), seeds=(0, 1))
    dying = _DiesInAWorker(robots=config.robots, **dict(config.options))
    with pytest.raises(SeedProcessError, match="again with fewer --jobs, and --resume"):
        run_fleet(config, dying, tmp_path / "run", cache_dir=cache, jobs=2)
    assert not (tmp_path / "run" / "summary.json").exists()
    resumed = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=cache, resume=True)
    straight = run_fleet(config, make_benchmark(config), tmp_path / "straight", cache_dir=cache)
    for name, method in straight["methods"].items():
        assert resumed["methods"][name]["per_seed"] == method["per_seed"], name


def _stat(pid: int | str) -> tuple[str, str] | None:
    """``(state, parent pid)`` of a process from Linux ``/proc``; ``None`` once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return fields[0], fields[1]


def _alive(pids: set[int]) -> set[int]:
    return {pid for pid in pids if (stat := _stat(pid)) is not None and stat[0] != "Z"}


def _children(pid: int) -> set[int]:
    """Live child processes of ``pid``."""
    found = {
        int(e.name)
        for e in Path("/proc").iterdir()
        if e.name.isdigit() and (_stat(e.name) or ("", ""))[1] == str(pid)
    }
    return _alive(found)


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads process trees from /proc")
# SIGINT (Ctrl-C) in the fast tier; SIGTERM, the same path through another signal, in the slow one
@pytest.mark.parametrize("sig", [pytest.param(signal.SIGTERM, marks=pytest.mark.slow), signal.SIGINT])
def test_seed_processes_end_with_the_run_that_started_them(sig: int, cache: Path, tmp_path: Path) -> None:
    # Prepare: a parallel run long enough to be caught while its seeds train (the first robot's local
    # model, 800 of each seed's ~12 000 steps, is on disk well before the run ends)
    argv = [sys.executable, "-m", "fleetmerge.cli.main", "run", "--benchmark", "digits", "--preset", "smoke",
            "--rounds", "40", "--num-seeds", "2", "--jobs", "2", "--cache", str(cache), "--out", str(tmp_path / "run")]  # fmt: skip
    # the run gets default signal handling even where this test inherited SIGINT ignored (a
    # background job's), as a run started from a terminal has it
    run = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    workers: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not any(
            (tmp_path / "run" / "state").glob("seed_*/local/*.json")
        ):
            time.sleep(0.2)
        workers = _children(run.pid)
        assert len(workers) >= 2, "the seeds' processes never started"
        # Execute: signal the run's own process only, as `kill` or a scheduler would
        os.kill(run.pid, sig)
        assert run.wait(timeout=60) != 0
        deadline = time.monotonic() + 30
        while _alive(workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        # Assert: no seed process (nor multiprocessing's helper processes) outlives its run
        assert not _alive(workers)
        assert not (tmp_path / "run" / "summary.json").exists()
    finally:
        for pid in _alive(workers | _children(run.pid)) | {run.pid}:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        run.wait()


@pytest.mark.parametrize("sig", [signal.SIGINT, pytest.param(signal.SIGTERM, marks=pytest.mark.slow)])
def test_an_interrupted_run_ends_with_the_command_that_resumes_it(
    sig: int, cache: Path, tmp_path: Path
) -> None:
    """Ctrl-C (or a scheduler's SIGTERM) ends a run with one line to resume it, not a traceback; that
    line, run as it is, finishes the run from what was kept."""
    # Prepare: a run long enough to be caught between its rounds
    words = ["run", "--benchmark", "digits", "--preset", "smoke", "--methods", "fedavg", "--rounds", "12",
             "--eval-every", "12", "--cache", str(cache), "--out", str(tmp_path / "run")]  # fmt: skip
    run = subprocess.Popen([sys.executable, "-m", "fleetmerge.cli.main", *words], stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True,
                           preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while (
            time.monotonic() < deadline
            and not (tmp_path / "run/state/seed_0/fedavg/round_0002.json").exists()
        ):
            time.sleep(0.05)
        # Execute
        os.kill(run.pid, sig)
        _, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
    # Assert: one message, the resume command last, no traceback
    assert run.returncode == 1
    assert "Traceback" not in err
    assert f"fleetmerge run: interrupted; every finished step is kept in {tmp_path / 'run'}" in err
    command = err.strip().splitlines()[-1].strip()
    assert command == "fleetmerge " + " ".join([*words, "--resume"])
    assert not (tmp_path / "run" / "summary.json").exists()
    resumed = subprocess.run([sys.executable, "-m", "fleetmerge.cli.main", *command.split()[1:]],
                             capture_output=True, text=True, timeout=600)  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["methods"]["fedavg"]["per_seed"]
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert sorted(row["round"] for row in rows) == list(range(12))


def test_jobs_refuse_an_update_hook_and_a_count_below_one(cache: Path, tmp_path: Path) -> None:
    config = _config(methods=("fedavg",), seeds=(0, 1))
    with pytest.raises(ValueError, match="jobs=1"):
        run_fleet(
            config,
            make_benchmark(config),
            tmp_path / "a",
            cache_dir=cache,
            jobs=2,
            update_hook=lambda *a: a[2],
        )
    with pytest.raises(ValueError, match="at least 1"):
        run_fleet(config, make_benchmark(config), tmp_path / "b", cache_dir=cache, jobs=0)


def test_resume_refuses_a_different_configuration(cache: Path, tmp_path: Path) -> None:
    config = _config(methods=("fedavg",))
    run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=cache)
    other = _config(methods=("fedavg",), rounds=3)
    with pytest.raises(RunDirError, match="rounds"):
        run_fleet(other, make_benchmark(other), tmp_path / "run", cache_dir=cache, resume=True)


def test_resume_reads_a_run_started_before_a_setting_existed(cache: Path, tmp_path: Path) -> None:
    config = _config(methods=("fedavg",))
    run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=cache)
    path = tmp_path / "run" / "config.json"
    saved = json.loads(path.read_text())
    del saved["config"]["server"]["schedule"], saved["config"]["round_align_steps"]  # as an older run
    path.write_text(json.dumps(saved))
    again = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=cache, resume=True)
    assert again["methods"]["fedavg"]["per_seed"]
    saved["config"]["no_such_setting"] = 1  # written by a newer fleetmerge: refused with the way out
    path.write_text(json.dumps(saved))
    with pytest.raises(RunDirError, match="version that started it"):
        run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=cache, resume=True)


@pytest.mark.parametrize("fault", ["nan", "shape"])
def test_a_malformed_update_is_rejected_and_the_round_goes_on(
    fault: str, cache: Path, tmp_path: Path
) -> None:
    config = _config(methods=("fedavg",))

    def corrupt(method: str, r: int, updates: list[Update]) -> list[Update]:
        bad = updates[1]
        params = dict(bad.params)
        key = "head.0.weight"
        params[key] = params[key] * float("nan") if fault == "nan" else torch.zeros(3, 3)
        updates[1] = Update(bad.robot, params, bad.num_samples, bad.metrics)
        return updates

    summary = run_fleet(
        config, make_benchmark(config), tmp_path / "run", cache_dir=cache, update_hook=corrupt
    )
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert all(row["accepted"] == [0, 2] for row in rows)
    reason = rows[0]["rejected"][0]["reason"]
    assert rows[0]["rejected"][0]["robot"] == 1
    assert "robot 1" in reason and "head.0.weight" in reason
    assert ("non-finite" in reason) if fault == "nan" else ("shape" in reason)
    assert summary["methods"]["fedavg"]["score_mean"] > 0.1


@pytest.mark.parametrize("attack", ["1e30", "claims", "twice"])
def test_what_a_bad_robot_sends_is_refused_by_default_and_the_honest_robots_merge(
    attack: str, cache: Path, tmp_path: Path
) -> None:
    """Issue 31: an update of 1e30, a claim of 10^15 samples and a reply delivered twice were each
    merged (the first two made that robot's weights the global model); no option is needed now."""
    config = _config(methods=("fedavg",))

    def attacker(method: str, r: int, updates: list[Update]) -> list[Update]:
        bad = updates[1]
        if attack == "1e30":
            updates[1] = Update(bad.robot, {k: torch.full_like(v, 1e30) for k, v in bad.params.items()},
                                bad.num_samples, bad.metrics)  # fmt: skip
        elif attack == "claims":
            updates[1] = Update(bad.robot, bad.params, 10**15, bad.metrics)
        else:
            updates.append(updates[1])
        return updates

    summary = run_fleet(
        config, make_benchmark(config), tmp_path / "run", cache_dir=cache, update_hook=attacker
    )
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    accepted = [0, 1, 2] if attack == "twice" else [0, 2]
    assert all(row["accepted"] == accepted and [x["robot"] for x in row["rejected"]] == [1] for row in rows)
    reason = rows[0]["rejected"][0]["reason"]
    words = {"1e30": "over 100x the round's median", "claims": "claims 1000000000000000 samples but holds",
             "twice": "a second update in one round"}  # fmt: skip
    assert words[attack] in reason

    # the fleet goes on exactly as if the bad update had never arrived (the duplicate: as if it
    # had arrived once)
    def silent(method: str, r: int, updates: list[Update]) -> list[Update]:
        return updates if attack == "twice" else [u for u in updates if u.robot != 1]

    clean = run_fleet(config, make_benchmark(config), tmp_path / "clean", cache_dir=cache, update_hook=silent)
    assert summary["methods"]["fedavg"]["per_task"] == clean["methods"]["fedavg"]["per_task"]


@pytest.mark.parametrize("rule", ["median", "agreement", "holders"])
def test_the_direction_memory_refuses_a_flipping_robot_and_an_interrupted_run_resumes_it(
    rule: str, cache: Path, tmp_path: Path
) -> None:
    """Issue 31: ``--direction-memory`` keeps each robot's running mean of changes (under the agreement
    rule, every pair's running cosine) across rounds in the run's state, so a run interrupted mid-way
    judges a flipping robot as an uninterrupted one (the flattened changes are laid out in one key
    order, whether the model came from memory or from a checkpoint, whose keys safetensors sorts:
    before, the resumed memory was scrambled)."""
    from fleetmerge.fleet.store import RunStore

    config = _config(
        methods=("fedavg",), rounds=6, direction_screen=True, direction_memory=0.9, direction_rule=rule
    )

    def flipper(out: Path, crash_at: int | None = None) -> UpdateHook:
        def hook(method: str, r: int, updates: list[Update]) -> list[Update]:
            if r == crash_at:
                raise Interrupt
            if r == 0:  # the model the robots started from is on disk from round 1 on
                return updates
            anchor = RunStore(out).params(f"seed_0/{method}/round_{r - 1:04d}")
            bad = updates[1]
            flipped = {
                k: 2 * anchor[k] - v if torch.is_floating_point(v) else v for k, v in bad.params.items()
            }
            updates[1] = Update(bad.robot, flipped, bad.num_samples, bad.metrics)
            return updates

        return hook

    straight = run_fleet(config, make_benchmark(config), tmp_path / "a", cache_dir=cache,
                         update_hook=flipper(tmp_path / "a"))  # fmt: skip
    with pytest.raises(Interrupt):
        run_fleet(config, make_benchmark(config), tmp_path / "b", cache_dir=cache,
                  update_hook=flipper(tmp_path / "b", crash_at=3))  # fmt: skip
    resumed = run_fleet(config, make_benchmark(config), tmp_path / "b", cache_dir=cache,
                        update_hook=flipper(tmp_path / "b"), resume=True)  # fmt: skip
    assert resumed["methods"]["fedavg"]["per_task"] == straight["methods"]["fedavg"]["per_task"]
    rows = [json.loads(line) for line in (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()]
    again = [json.loads(line) for line in (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()]
    assert [r["screen/min_cosine"] for r in rows] == [r["screen/min_cosine"] for r in again]
    assert [r["rejected"] for r in rows] == [r["rejected"] for r in again]
    if rule != "median":  # robot 1 flips from round 1 on: refused in every round it flipped
        # (digits robots share most digits: under holders every robot judges the others)
        assert [[x["robot"] for x in r["rejected"]] for r in rows] == [[], [1], [1], [1], [1], [1]]
    # the memory is what the screen judged (a run without it sees other cosines), and only the last
    # two rounds' memories are kept (the unit test of fleet.direction.DirectionMemory holds what it refuses)
    plain = replace(config, direction_memory=0.0)
    run_fleet(
        plain, make_benchmark(plain), tmp_path / "c", cache_dir=cache, update_hook=flipper(tmp_path / "c")
    )
    alone = [json.loads(line) for line in (tmp_path / "c" / "metrics.jsonl").read_text().splitlines()]
    assert [r["screen/min_cosine"] for r in alone][1:] != [r["screen/min_cosine"] for r in rows][1:]
    kept = sorted(p.name for p in (tmp_path / "a" / "state" / "seed_0" / "fedavg").glob("direction_*.json"))
    assert kept == ["direction_0004.json", "direction_0005.json"]


def test_random_weights_from_one_robot_are_bounded_by_default_and_cost_less_than_unbounded(
    cache: Path, tmp_path: Path
) -> None:
    """Issue 31: random weights pass the screens that refuse 1e30; the default bound scales them back
    to 2x the round's median distance, says so in each round's record, and the fleet keeps more of
    its score than with the bound off."""

    def attacker(method: str, r: int, updates: list[Update]) -> list[Update]:
        g = torch.Generator().manual_seed(r)
        bad = updates[1]
        noise = {k: torch.randn(v.shape, generator=g) * float(v.std()) for k, v in bad.params.items()}
        updates[1] = Update(bad.robot, noise, bad.num_samples, bad.metrics)
        return updates

    scores = {}
    for bound in (2.0, 0.0):
        config = _config(methods=("fedavg",), update_bound=bound)
        out = tmp_path / f"bound_{bound:g}"
        summary = run_fleet(config, make_benchmark(config), out, cache_dir=cache, update_hook=attacker)
        rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
        assert all(row["accepted"] == [0, 1, 2] and row["rejected"] == [] for row in rows)
        if bound:
            assert all([x["robot"] for x in row["bounded"]] == [1] for row in rows)
            assert "over 2x the round's median" in rows[0]["bounded"][0]["reason"]
        else:
            assert all("bounded" not in row for row in rows)
        scores[bound] = summary["methods"]["fedavg"]["score_mean"]
    assert scores[2.0] > scores[0.0]


def test_a_corrupt_dataset_names_the_file_and_leaves_no_finished_run(cache: Path, tmp_path: Path) -> None:
    config = _config(methods=("fedavg",), options={"alpha": 0.5})
    private = tmp_path / "cache"
    benchmark = make_benchmark(config)
    data = benchmark.prepare(private, 0)
    victim = data.robots[1].path
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    with pytest.raises(DatasetError, match=str(victim)):
        run_fleet(config, benchmark, tmp_path / "run", cache_dir=private)
    assert not (tmp_path / "run" / "summary.json").exists()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_the_cpu_heap_bound_is_set_on_linux_only_when_asked(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("FLEETMERGE_MMAP_THRESHOLD", raising=False)
    assert bound_cpu_heap() is False
    monkeypatch.setenv("FLEETMERGE_MMAP_THRESHOLD", "0")
    assert bound_cpu_heap() is False
    monkeypatch.setenv("FLEETMERGE_MMAP_THRESHOLD", str(1 << 20))
    assert bound_cpu_heap() is True


def test_train_reports_the_first_and_the_last_tenth_of_its_losses() -> None:
    # the losses are written into one preallocated buffer (a list of per-step tensors fragmented
    # the heap); the reported figures are the first step's loss and the last tenth's mean
    import numpy as np

    from fleetmerge.data import Episode
    from fleetmerge.fleet.benchmark import bc_loss
    from fleetmerge.fleet.robot import make_robot, train
    from fleetmerge.policies import PolicyConfig, RecurrentCore

    rng = np.random.default_rng(0)
    episodes = []
    for _ in range(4):
        obs = rng.normal(size=(30, 3)).astype(np.float32)
        episodes.append(Episode(obs={"state": obs}, actions=obs[:, :2] * 2.0))
    robot = make_robot(0, episodes, window=5, window_starts="all", loss_kind="mse")
    config = TrainConfig(batch_size=8, lr=1e-2)
    torch.manual_seed(0)
    core = RecurrentCore(PolicyConfig(obs_dim=3, action_dim=2, hidden=16))
    first_batch = robot.sample(8, torch.Generator().manual_seed(5))
    with torch.no_grad():
        first = float(
            bc_loss(core(first_batch.obs["state"])[0], first_batch.actions, first_batch.mask, "mse")
        )
    metrics = train(core, robot, 50, config, torch.Generator().manual_seed(5))
    assert metrics["train/loss_first"] == pytest.approx(first, rel=1e-5)
    assert metrics["train/loss"] < 0.5 * metrics["train/loss_first"]
    assert train(core, robot, 0, config, torch.Generator()) == {}


def test_a_run_keeps_the_weights_of_its_last_and_evaluated_rounds_only(cache: Path, tmp_path: Path) -> None:
    config = _config(methods=("fedavg",), rounds=5, eval_every=2)
    run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=cache)
    state = tmp_path / "run" / "state" / "seed_0" / "fedavg"
    assert sorted(p.stem for p in state.glob("round_*.json")) == [f"round_{r:04d}" for r in range(5)]
    # rounds 1 and 3 were evaluated (every 2), round 4 is the last: the others' weights were dropped
    assert sorted(p.stem for p in state.glob("round_*.safetensors")) == [
        "round_0001",
        "round_0003",
        "round_0004",
    ]
    from fleetmerge.fleet.store import RunStore

    with pytest.raises(ValueError, match="was not kept.*--eval-every"):
        RunStore(tmp_path / "run").params("seed_0/fedavg/round_0002")


def test_barrier_points_zero_runs_no_barriers_and_one_point_is_refused(cache: Path, tmp_path: Path) -> None:
    """A seed's barriers score episodes at every point of a path (half an hour a seed on the wrench);
    ``--barrier-points 0`` leaves them out, and says so by their absence, not by an empty curve."""
    from fleetmerge.cli.main import build_parser
    from fleetmerge.cli.options import config_from_args

    config = _config(methods=("local", "oneshot_fedavg"), barrier_points=0)
    summary = run_fleet(config, make_benchmark(config), tmp_path / "run", cache_dir=cache)
    assert not any(summary["barriers"].values())
    assert not (tmp_path / "run" / "state" / "seed_0" / "barriers").exists()
    assert "oneshot_fedavg" in summary["methods"]
    with pytest.raises(ValueError, match=r"--barrier-points is 0 \(no barriers\) or .* at least 2; got 1"):
        _config(barrier_points=1)
    args = build_parser().parse_args(
        ["run", "--benchmark", "digits", "--preset", "smoke", "--barrier-points", "0"]
    )
    assert config_from_args(args).barrier_points == 0
