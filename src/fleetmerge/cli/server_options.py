"""The server options of a fleet run: how the server combines and screens the round's updates, and
the server optimiser on each merge (FedAvgM, FedAdam, the mixing step) — their flags, and the
configuration they give."""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

from fleetmerge.fleet.config import FleetConfig
from fleetmerge.merge.settings import AGGREGATION_RULES

__all__ = ["add_server_options", "lr_steps", "server_mix", "with_optimisers"]


def add_server_options(server: argparse._ArgumentGroup) -> None:
    """The server's step on each merge (FedAvgM, FedAdam), and how it combines and screens updates."""
    server.add_argument(
        "--aggregate",
        choices=AGGREGATION_RULES,
        help="how the server combines a round's aligned updates: mean (sample-weighted, the default), "
        "median, trimmed (mean without the 20%% largest and smallest) or clip (each update bounded by "
        "the round's median norm); docs/fleet.md, 'Bad updates'",
    )
    server.add_argument(
        "--no-screen",
        action="store_true",
        help="switch off the default screens (a robot's second update, an inflated sample count, an "
        "update over 100x the round's median; a robot or an episode whose data is out of all scale); "
        "only to measure what they defend against",
    )
    server.add_argument(
        "--update-bound",
        type=float,
        metavar="K",
        help="scale an update that moved over K times the round's median distance from the global "
        "model back to that distance (default 2; 0 switches the bound off)",
    )
    server.add_argument(
        "--direction-screen",
        action="store_true",
        help="also refuse an update whose change points away from the round's consensus (negative "
        "cosine with the coordinate-wise median change, three updates or more): sign-flipped updates; "
        "docs/fleet.md, 'Bad updates'",
    )
    server.add_argument(
        "--direction-memory",
        type=float,
        metavar="BETA",
        help="with --direction-screen: judge each robot by the running mean of the changes it sent "
        "(m <- BETA m + (1 - BETA) change; 0.99 remembers about a hundred rounds) instead of by this "
        "round's change alone; for rounds of one or a few local steps, whose single changes are noise",
    )
    server.add_argument(
        "--direction-rule",
        choices=["median", "agreement", "holders"],
        help="with --direction-screen: median (default) judges each change against the round's median "
        "change; agreement has the robots judge each other (the running mean cosine of every pair's "
        "changes, with --direction-memory as its BETA; a robot refused while its mean with the others "
        "is negative), for fleets whose robots share tasks; holders is agreement with each robot "
        "judged only by the robots that hold one of its tasks, and not at all when fewer than two "
        "do (docs/fleet.md, 'Bad updates')",
    )
    server.add_argument(
        "--server-opt",
        choices=["none", "momentum", "adam"],
        help="server optimiser on each merge: none (default), momentum (FedAvgM) or adam (FedAdam); "
        "docs/fleet.md, 'Server optimisers'",
    )
    server.add_argument("--server-lr", type=float, help="server step size (default: momentum 1, adam 1e-3)")
    server.add_argument("--server-momentum", type=float, help="FedAvgM momentum / Adam beta1 (default 0.9)")
    server.add_argument(
        "--server-schedule",
        choices=["constant", "cosine"],
        help="server step over the rounds: constant (default) or cosine decay to 0",
    )
    server.add_argument(
        "--server-lr-after",
        type=lr_steps,
        metavar="ROUND:LR[,ROUND:LR...]",
        help="from round ROUND (0-based) on, the server step is LR (the constant schedule in steps); "
        "with --extend, a new step at or after the run's last round lowers the step of the new rounds",
    )
    server.add_argument(
        "--server-mix",
        type=float,
        metavar="ALPHA",
        help="the server's mixing step: the next global model is (1 - ALPHA) x the last + ALPHA x the "
        "merge (FedAvgM with momentum 0 and step ALPHA; 1 is the merge itself)",
    )


def lr_steps(text: str) -> tuple[tuple[int, float], ...]:
    """``--server-lr-after 5000:1e-3,5500:3e-4`` as ``((5000, 0.001), (5500, 0.0003))``."""
    try:
        return tuple((int(r), float(lr)) for r, lr in (item.split(":") for item in text.split(",")))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not ROUND:LR[,ROUND:LR...] (for example 5000:1e-3)"
        ) from None


def server_mix(config: FleetConfig, args: argparse.Namespace) -> FleetConfig:
    """``--server-mix ALPHA`` as the optimiser it is: FedAvgM with momentum 0 and step ALPHA."""
    alpha = getattr(args, "server_mix", None)
    if alpha is None:
        return config
    if any(getattr(args, k, None) is not None for k in ("server_opt", "server_lr", "server_momentum")):
        raise ValueError(
            "--server-mix is a server optimiser of its own: give it without --server-opt/-lr/-momentum"
        )
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"--server-mix must lie in (0, 1], got {alpha}")
    return replace(config, server=replace(config.server, name="momentum", lr=alpha, momentum=0.0))


def with_optimisers(config: FleetConfig, args: argparse.Namespace) -> FleetConfig:
    """``config`` with the ``--server-*`` and ``--client-*`` options applied."""
    config = server_mix(config, args)
    server: dict[str, Any] = {
        "name": getattr(args, "server_opt", None),
        "lr": getattr(args, "server_lr", None),
        "momentum": getattr(args, "server_momentum", None),
        "schedule": getattr(args, "server_schedule", None),
        "lr_after": getattr(args, "server_lr_after", None),
        "client_opt": getattr(args, "client_opt", None),
        "client_lr": getattr(args, "client_lr", None),
    }
    tuned = ("lr", "momentum", "schedule", "lr_after")
    if any(server[k] is not None for k in tuned) and (server["name"] or config.server.name) == "none":
        raise ValueError(
            "--server-lr, --server-momentum, --server-schedule and --server-lr-after need "
            "--server-opt momentum or adam"
        )
    given = {k: v for k, v in server.items() if v is not None}
    if server["name"] and server["lr"] is None:
        given["lr"] = None  # a new optimiser takes its own default step
    return replace(config, server=replace(config.server, **given))
