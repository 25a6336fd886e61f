"""``fleetmerge flower ...``: simulate on Flower, and the helpers of a real deployment.

Importing this module needs no ``flwr``: the parser is part of every ``fleetmerge`` call.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fleetmerge.fleet.config import FLOWER_METHODS, MERGE_METHODS

FLOWER_DEFAULT_METHODS = ",".join(MERGE_METHODS)


def _add_flower_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--min-robots", type=int, default=1, help="fewest valid updates that make a merge")
    parser.add_argument("--round-timeout", type=float, default=600.0, help="seconds to wait for replies")
    parser.add_argument(
        "--connect-timeout",
        type=float,
        default=300.0,
        help="seconds to wait for every robot to connect, and for each try of the first query",
    )
    parser.add_argument(
        "--dp-noise", type=float, default=-1.0, help="server-side DP noise multiplier (<0: off)"
    )
    parser.add_argument("--dp-clip", type=float, default=10.0, help="server-side DP clipping norm")
    parser.add_argument(
        "--reply-poll",
        type=float,
        default=0.0,
        help="seconds between the server's looks for a round's replies (0: 5 ms simulated, 0.1 s deployed)",
    )


def add_flower_parser(sub: Any, add_fleet_options: Callable[[argparse.ArgumentParser], object]) -> None:
    """``flower simulate | certs | app | register | submit`` under ``fleetmerge``."""
    flower = sub.add_parser("flower", help="the fleet on Flower: simulate, or deploy on real machines")
    commands = flower.add_subparsers(dest="flower_command", required=True)
    simulate = commands.add_parser("simulate", help="iterative methods on Flower's simulation engine")
    add_fleet_options(simulate)
    _add_flower_options(simulate)
    simulate.add_argument(
        "--cpus-per-robot",
        type=float,
        default=1.0,
        help="cores Ray gives each robot (default 1; 0.5: two a core)",
    )
    simulate.add_argument(
        "--gpus-per-robot",
        type=float,
        default=0.0,
        help="GPU share Ray gives each robot (default 0; 0.25: four a GPU)",
    )
    certs = commands.add_parser("certs", help="write a TLS CA, the SuperLink certificate and node keys")
    certs.add_argument("--dir", type=Path, default=None, help="default: ~/.config/fleetmerge/flower")
    certs.add_argument("--hosts", default="127.0.0.1,localhost", help="SuperLink IPs / DNS names")
    certs.add_argument("--robots", type=int, default=2, help="node key pairs to write")
    app = commands.add_parser("app", help="write the Flower app directory for one seed and method")
    add_fleet_options(app)
    _add_flower_options(app)
    app.add_argument("--app-dir", type=Path, required=True)
    app.add_argument("--seed", type=int, default=0)
    app.add_argument("--method", choices=FLOWER_METHODS, default="fleet_merge")
    register = commands.add_parser("register", help="register a SuperNode's public key with the SuperLink")
    register.add_argument("public_key", type=Path)
    register.add_argument("--superlink", required=True, help="host:port of the SuperLink")
    register.add_argument("--ca", type=Path, required=True, help="the CA certificate (ca.crt)")
    submit = commands.add_parser("submit", help="start a run of an app directory on a SuperLink")
    submit.add_argument("app_dir", type=Path)
    submit.add_argument("--superlink", required=True, help="host:port of the SuperLink")
    submit.add_argument("--ca", type=Path, required=True, help="the CA certificate (ca.crt)")


def _flower_options(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "min_robots": args.min_robots,
        "round_timeout": args.round_timeout,
        "connect_timeout": args.connect_timeout,
        "dp_noise": args.dp_noise,
        "dp_clip": args.dp_clip,
        "reply_poll": args.reply_poll,
    }


def _config(args: argparse.Namespace) -> Any:
    from fleetmerge.cli.options import config_from_args

    if args.methods is None:
        args.methods = tuple(FLOWER_DEFAULT_METHODS.split(","))
    if getattr(args, "grouped_robots", False):
        raise SystemExit(
            "fleetmerge flower: --grouped-robots batches robots that train in one process, and a Flower "
            "node is one robot: drop it (fleetmerge run takes it)"
        )
    return config_from_args(args)


def command_simulate(args: argparse.Namespace) -> int:
    from fleetmerge.benchmarks.registry import local_benchmark, make_benchmark
    from fleetmerge.data.cache import default_cache
    from fleetmerge.eval.report import format_table
    from fleetmerge.flower.simulation import simulate_fleet
    from fleetmerge.runs.run import RunDirError

    config = _config(args)
    out = (
        args.out
        or Path("runs") / f"flower-{config.benchmark}-{config.preset}-{time.strftime('%Y%m%d-%H%M%S')}"
    )
    try:
        benchmark = local_benchmark(make_benchmark(config))
        summary = simulate_fleet(
            config, benchmark, out, cache_dir=args.cache or default_cache(), resume=args.resume,
            progress=lambda label: print(f"done: {label}", file=sys.stderr), **_flower_options(args),
            cpus_per_robot=args.cpus_per_robot, gpus_per_robot=args.gpus_per_robot,
        )  # fmt: skip
    except (RunDirError, ValueError) as err:
        raise SystemExit(f"fleetmerge flower simulate: {err}") from None
    print(format_table(summary))
    print(f"\nreport: {out / 'report.md'}   summary: {out / 'summary.json'}")
    return 0


def command_flower(args: argparse.Namespace) -> int:
    """Dispatch ``fleetmerge flower <command>``."""
    if args.flower_command == "simulate":
        return command_simulate(args)
    from fleetmerge.flower import deploy

    if args.flower_command == "certs":
        root = args.dir or deploy.secrets_dir()
        paths = deploy.write_tls_certificates(
            root, tuple(h.strip() for h in args.hosts.split(",") if h.strip())
        )
        keys = deploy.write_node_keys(root / "nodes", args.robots)
        print("\n".join(str(p) for p in [*paths.values(), *(k for pair in keys for k in pair)]))
        return 0
    if args.flower_command == "app":
        from fleetmerge.data.cache import default_cache
        from fleetmerge.flower.settings import FlowerSettings

        config = _config(args)
        out = args.out or Path("runs") / f"flower-{config.benchmark}-seed{args.seed}-{args.method}"
        cache = (args.cache or default_cache()).resolve()
        settings = FlowerSettings(
            config, args.seed, args.method, str(Path(out).resolve()), str(cache), **_flower_options(args)
        )
        print(deploy.write_app(args.app_dir, settings))
        on_robots = config.benchmark == "hdf5" and not config.options.get("data")
        print(deploy.app_next_steps(args.app_dir, config.robots, on_robots), file=sys.stderr)
        return 0
    if args.flower_command == "register":
        print(deploy.register_node(args.superlink, args.ca, args.public_key))
        return 0
    print(deploy.submit_run(args.app_dir, args.superlink, args.ca))
    return 0
