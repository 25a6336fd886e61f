"""The ``fleetmerge run`` command line: defaults and task selection resolve to the right config."""

from __future__ import annotations

import pytest

from fleetmerge.cli.main import DEFAULT_BENCHMARK, build_parser, config_from_args


def _config(*argv: str):  # type: ignore[no-untyped-def]
    return config_from_args(build_parser().parse_args(["run", *argv]))


def test_no_arguments_runs_the_default_digits_fleet_with_three_seeds() -> None:
    config = _config()
    assert DEFAULT_BENCHMARK == "digits"
    assert (config.benchmark, config.preset, config.seeds) == ("digits", "default", (0, 1, 2))
    assert config.robots == 5 and "oneshot_fleet_merge" in config.methods and "joint" in config.methods


def test_meta_world_is_one_option_away() -> None:
    config = _config("--benchmark", "metaworld")
    assert (config.benchmark, config.preset, config.seeds) == ("metaworld", "default", (0, 1, 2))
    assert len(config.options["tasks"].split(",")) == config.robots == 5


def test_the_banner_says_how_long_a_measured_preset_takes() -> None:
    from pathlib import Path

    from fleetmerge.cli.run import banner

    assert "expected: about 5.7 min" in banner(_config(), Path("runs/x"))
    assert "expected" not in banner(_config("--preset", "smoke"), Path("runs/x"))


def test_tasks_pick_one_robot_per_task_unless_robots_is_given() -> None:
    assert _config("--benchmark", "metaworld", "--tasks", "mt10").robots == 10
    assert _config("--benchmark", "metaworld", "--tasks", "reach,push,door-open").robots == 3
    assert _config("--benchmark", "metaworld", "--tasks", "reach,push", "--robots", "4").robots == 4


def test_mt10_and_mt50_presets_give_one_robot_per_task_of_the_whole_suite() -> None:
    from fleetmerge.envs.metaworld import resolve_tasks

    for preset, count in (("mt10", 10), ("mt50", 50)):
        config = _config("--benchmark", "metaworld", "--preset", preset)
        assert len(resolve_tasks(config.options["tasks"])) == config.robots == count
        assert (config.rounds, config.local_steps, config.fraction) == (40, 50, 1.0)


def test_an_unknown_task_lists_the_valid_ones() -> None:
    with pytest.raises(SystemExit, match="bogus.*reach-v3"):
        _config("--benchmark", "metaworld", "--tasks", "reach,bogus")


def test_other_benchmarks_keep_their_own_defaults() -> None:
    config = _config("--benchmark", "digits")
    assert (config.benchmark, config.robots, config.rounds) == ("digits", 5, 10)


def test_alignment_steps_are_set_per_phase_and_negative_ones_refused() -> None:
    preset = _config("--benchmark", "digits")
    config = _config("--benchmark", "digits", "--round-align-steps", "5", "--align-steps", "30")
    assert (config.round_align.steps, config.align.steps) == (5, 30)
    assert config.align.lr == preset.align.lr  # the other alignment settings stay the preset's
    assert _config("--benchmark", "digits", "--round-align-steps", "7").align == preset.align
    with pytest.raises(SystemExit, match="round_align_steps must be >= 0"):
        _config("--benchmark", "digits", "--round-align-steps", "-1")
    with pytest.raises(SystemExit, match="steps must be >= 0"):
        _config("--benchmark", "digits", "--align-steps", "-1")
    started = _config("--benchmark", "digits", "--align-init", "identity")
    assert (started.align.init, started.round_align.init) == ("identity", "identity")  # the paper's start
    # the default start: weight matching (from the identity, existing alignments are missed: issue 26)
    assert _config("--benchmark", "digits").align.init == "weight_matching"
    assert _config("--benchmark", "digits").align_on_robot  # the data objective, on the robots
    assert not _config("--benchmark", "digits", "--align-objective", "weights").align_on_robot
    assert _config("--benchmark", "digits", "--align-objective", "data").align_on_robot


def test_the_dart_preset_is_the_large_preset_with_noisy_demonstrations_and_256_points() -> None:
    """``--preset dart`` is what docs/notes/tools.md measured as ``--preset large --option
    action_noise=0.3 --option points=256``; its options give the clean large preset back."""
    from dataclasses import replace

    from fleetmerge.benchmarks.tools import ToolsFleet

    dart = _config("--benchmark", "tools", "--preset", "dart")
    spelled = _config(
        "--benchmark", "tools", "--preset", "large", "--option", "action_noise=0.3", "--option", "points=256"
    )
    assert dart == replace(spelled, preset="dart")
    assert (dart.options["action_noise"], dart.options["points"], dart.options["episodes"]) == (0.3, 256, 80)
    clean = _config(
        "--benchmark", "tools", "--preset", "dart", "--option", "action_noise=0", "--option", "points=128"
    )
    large = _config("--benchmark", "tools", "--preset", "large")
    fleet = ToolsFleet()  # the large preset leaves both options at the fleet's defaults
    assert (clean.options["action_noise"], clean.options["points"]) == (fleet.action_noise, fleet.points)
    rest = {k: v for k, v in clean.options.items() if k not in ("action_noise", "points")}
    assert replace(clean, preset="large", options=rest) == large


def test_training_settings_override_the_preset_and_bad_ones_are_refused() -> None:
    preset = _config("--benchmark", "tools", "--preset", "large")
    config = _config("--benchmark", "tools", "--preset", "large", "--lr", "3e-3", "--batch-size", "16")
    assert (config.train.lr, config.train.batch_size) == (3e-3, 16)
    assert config.train.grad_clip == preset.train.grad_clip
    assert config.round_train.lr == 3e-3  # the rounds follow --lr unless --client-lr is given
    assert _config("--lr", "3e-3", "--client-opt", "sgd", "--client-lr", "0.1").round_train.lr == 0.1
    assert _config("--joint-steps", "1200").resolved_joint_steps == 1200
    assert preset.resolved_joint_steps == preset.robots * preset.rounds * preset.local_steps
    for argv, message in (
        (("--lr", "0"), "lr must be a positive number"),
        (("--batch-size", "0"), "batch_size must be >= 1"),
        (("--joint-steps", "-5"), "joint_steps must be >= 0"),
        (("--benchmark", "cartpole", "--lr", "1e-3"), "RL robots take the RL options"),
    ):
        with pytest.raises(SystemExit, match=message):
            _config(*argv)


def test_jobs_is_refused_for_online_rl_before_anything_runs(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from fleetmerge.cli.main import main

    with pytest.raises(SystemExit, match="--jobs is for the data benchmarks, not cartpole"):
        main(
            [
                "run",
                "--benchmark",
                "cartpole",
                "--preset",
                "smoke",
                "--jobs",
                "2",
                "--out",
                str(tmp_path / "r"),
            ]
        )
    assert not (tmp_path / "r").exists()


def test_help_groups_the_options_and_lists_every_benchmarks_presets(capsys) -> None:  # type: ignore[no-untyped-def]
    from fleetmerge.benchmarks.presets import PRESETS

    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(["run", "--help"])
    assert exit_info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    for group in ("what to run:", "rounds of merging:", "FLEET-MERGE alignment:", "server optimiser:"):
        assert group in text
    for benchmark, presets in PRESETS.items():
        assert f"{benchmark}: {', '.join(presets)}" in text
    assert "(default: digits)" in text


def test_alignment_switches_and_the_server_mixing_step() -> None:
    """--no-align-skip, --no-guard, --soft-merge, --match-margin, --round-anchor and --server-mix set
    what they say;
    --server-mix is FedAvgM with momentum 0, and --round-anchor fresh needs server-side alignment."""
    plain = _config("--benchmark", "digits")
    assert (plain.align.skip_matched, plain.align.guard, plain.align.hard, plain.round_anchor) == (
        True, True, True, "broadcast",
    )  # fmt: skip
    switched = _config("--benchmark", "digits", "--no-align-skip", "--no-guard", "--soft-merge")
    assert (switched.align.skip_matched, switched.align.guard, switched.align.hard) == (False, False, False)
    assert switched.round_align.guard is False  # the rounds' alignment takes them too
    margin = _config("--benchmark", "digits", "--match-margin", "0.05")
    assert (plain.align.match_margin, margin.round_align.match_margin) == (0.0, 0.05)
    with pytest.raises(SystemExit, match=r"match_margin is a gain in mean correlation, in \[0, 2\]"):
        _config("--benchmark", "digits", "--match-margin", "-1")
    fresh = _config("--benchmark", "digits", "--align-objective", "weights", "--round-anchor", "fresh")
    assert fresh.round_anchor == "fresh" and not fresh.align_on_robot
    with pytest.raises(SystemExit, match="needs --align-objective weights"):
        _config("--benchmark", "digits", "--round-anchor", "fresh")
    mixed = _config("--benchmark", "digits", "--server-mix", "0.1")
    assert (mixed.server.name, mixed.server.lr, mixed.server.momentum) == ("momentum", 0.1, 0.0)
    with pytest.raises(SystemExit, match="server-mix"):
        _config("--benchmark", "digits", "--server-mix", "0.1", "--server-opt", "adam")
    with pytest.raises(SystemExit, match=r"\(0, 1\]"):
        _config("--benchmark", "digits", "--server-mix", "1.5")


def test_duplicate_and_negative_seeds_are_refused_before_anything_runs() -> None:
    with pytest.raises(SystemExit, match=r"seeds \[0\] are given twice"):
        _config("--benchmark", "digits", "--seeds", "0,0")
    with pytest.raises(SystemExit, match="seeds must be >= 0"):
        _config("--benchmark", "digits", "--seeds", "0,-1")
    with pytest.raises(SystemExit, match="seeds must be >= 0"):
        _config("--benchmark", "digits", "--seeds=-1")
    assert _config("--benchmark", "digits", "--seeds", "4,7").seeds == (4, 7)


def test_the_benchmark_registry_names_what_is_valid_and_the_cli_says_it_plainly(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from dataclasses import replace

    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.cli.main import main

    config = _config("--benchmark", "digits", "--option", "bogus=1")
    valid = r"\['alpha', 'hidden', 'loss_kind', 'name', 'window', 'window_starts'\]"
    with pytest.raises(ValueError, match=r"digits has no options \['bogus'\]; it knows " + valid):
        make_benchmark(config)
    with pytest.raises(
        ValueError, match=r"unknown benchmark 'nope'; choose one of \['digits', 'hdf5', 'linear'"
    ):
        make_benchmark(replace(config, benchmark="nope"))
    argv = [
        "run",
        "--benchmark",
        "digits",
        "--preset",
        "smoke",
        "--option",
        "bogus=1",
        "--out",
        str(tmp_path / "r"),
    ]
    with pytest.raises(SystemExit, match=r"fleetmerge run: digits has no options \['bogus'\]"):
        main(argv)
    assert not (tmp_path / "r").exists()  # nothing was started


def test_benchmark_options_are_typed_and_checked_before_anything_runs(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from fleetmerge.benchmarks.registry import make_benchmark
    from fleetmerge.cli.main import main
    from fleetmerge.fleet.rl.registry import resolve_rl

    for option, message in (
        ("hidden=abc", "digits option hidden must be an int, got 'abc'"),
        ("alpha=x", "digits option alpha must be a number or none, got 'x'"),
        ("window_starts=some", r"digits option window_starts must be one of \['all', 'episode'\]"),
    ):
        with pytest.raises(ValueError, match=message):
            make_benchmark(_config("--benchmark", "digits", "--option", option))
    assert make_benchmark(_config("--benchmark", "digits", "--option", "alpha=none")).alpha is None
    assert (
        make_benchmark(_config("--benchmark", "digits", "--option", "alpha=2")).alpha == 2
    )  # an int is a number
    with pytest.raises(
        ValueError, match=r"cartpole option algo must be one of \['ppo', 'reinforce'\], got 'dqn'"
    ):
        resolve_rl("cartpole", {"algo": "dqn"})
    with pytest.raises(ValueError, match="cartpole option lr must be a number, got 'fast'"):
        resolve_rl("cartpole", {"lr": "fast"})
    argv = [
        "run",
        "--benchmark",
        "digits",
        "--preset",
        "smoke",
        "--option",
        "hidden=abc",
        "--out",
        str(tmp_path / "r"),
    ]
    with pytest.raises(SystemExit, match="fleetmerge run: digits option hidden must be an int, got 'abc'"):
        main(argv)


def test_seeds_are_always_a_list_and_num_seeds_a_count(capsys) -> None:  # type: ignore[no-untyped-def]
    assert _config("--benchmark", "digits", "--seeds", "0").seeds == (0,)  # seed 0, not zero seeds
    assert _config("--benchmark", "digits", "--seeds", "3").seeds == (3,)
    assert _config("--benchmark", "digits", "--seeds", "0,4,7").seeds == (0, 4, 7)
    assert _config("--benchmark", "digits", "--num-seeds", "3").seeds == (0, 1, 2)
    assert _config("--benchmark", "digits").seeds == (0, 1, 2)  # the preset's
    for argv, message in (
        (["--seeds", "a,b"], "--seeds takes seeds separated by commas"),
        (["--num-seeds", "0"], "--num-seeds takes a count of at least 1"),
        (["--seeds", "1", "--num-seeds", "2"], "not allowed with argument"),
    ):
        with pytest.raises(SystemExit):
            _config("--benchmark", "digits", *argv)
        assert message in capsys.readouterr().err


def test_bare_fleetmerge_prints_its_help_and_how_to_start(capsys) -> None:  # type: ignore[no-untyped-def]
    from fleetmerge.cli.main import main

    assert main([]) == 0
    out = capsys.readouterr().out
    assert "usage: fleetmerge" in out and "start with: fleetmerge run" in out


def test_a_run_announces_where_it_writes_and_what_it_runs() -> None:
    from pathlib import Path

    from fleetmerge.cli.run import banner

    text = banner(_config("--benchmark", "digits", "--preset", "smoke", "--seeds", "0,4"), Path("runs/x"))
    assert text.splitlines()[0] == "fleetmerge run: digits (preset smoke), 3 robots"
    assert "seeds 0, 4; methods local, fedavg" in text
    assert "3 rounds x 20 local steps, fraction 1.0, start shared" in text
    assert "writing to runs/x; --jobs N runs N seeds at once" in text
    assert "resuming in runs/x; 2 seeds at once" in banner(_config(), Path("runs/x"), resumed=True, jobs=2)


def test_help_version_and_configuration_errors_need_no_torch() -> None:
    """`fleetmerge --help`, `--version` and a refused configuration answer without importing torch
    (it costs seconds): a fresh interpreter runs them and reports what it imported."""
    import subprocess
    import sys

    probe = (
        "import sys\n"
        "from fleetmerge.cli.main import main\n"
        "try:\n"
        "    main(sys.argv[1:])\n"
        "except SystemExit:\n"
        "    pass\n"
        "print('TORCH' if 'torch' in sys.modules else 'NO-TORCH')\n"
    )
    for argv in (
        ["--help"],
        ["--version"],
        ["run", "--help"],
        ["run", "--benchmark", "nope"],
        ["run", "--rounds", "-1"],
    ):
        done = subprocess.run(
            [sys.executable, "-c", probe, *argv], capture_output=True, text=True, timeout=60
        )
        assert done.stdout.strip().splitlines()[-1] == "NO-TORCH", (
            argv,
            done.stdout[-500:],
            done.stderr[-500:],
        )


def test_tasks_without_a_benchmark_that_has_them_say_which_to_add() -> None:
    with pytest.raises(
        SystemExit, match="--tasks names Meta-World or FLEET-TOOLS tasks, and digits has none"
    ):
        _config("--tasks", "mt10")


def test_an_option_a_command_does_not_know_is_reported_with_that_commands_usage(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "--bogus"])
    err = capsys.readouterr().err
    assert "usage: fleetmerge run" in err and "fleetmerge run: error: unrecognized arguments: --bogus" in err
