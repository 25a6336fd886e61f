"""Wall time per round: the fleet on Flower's simulation engine against the in-process fleet.

Both run the same rounds (same seed, robots, local steps, merger) on the digits benchmark; the
Flower figure includes message encoding, the Ray actors and the engine's polling, not its
start-up; the per-round figures are medians over the rounds after the first (round 0 holds each
fresh process's first torch steps; it is reported on its own). Beside each round's wall time, the
robots' own seconds in it (``time/robots_s`` and ``time/robot_max_s`` of the round records: the
robot step itself), so that what the engine adds is told apart from slower robots.

``--hops`` also times every train message's path through Flower's engine (wrapping, in this process
only, Flower 1.42's in-memory grid and Ray backend, fleetmerge's grid and the ClientApp in the
actors): the wait before a node's message is picked up (the engine's 0.1 s poll, and a free actor),
Ray's dispatch, the ClientApp's handler, Ray's return, and the server's wait for the last reply (its
``--reply-poll``). Prints a table and one JSON line per setting; ``--write-md`` writes the page.

    python perf/flower_overhead.py --robots 3 --rounds 6 --local-steps 1,5,20,50 --hops
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.fleet.store import RunStore
from fleetmerge.flower.server_app import SIMULATED_REPLY_POLL_S
from fleetmerge.flower.simulation import simulate_fleet
from fleetmerge.runs.run import run_fleet

HOPS = ("pickup", "dispatch", "handler", "return", "server_wait")
"""A train message's path through the engine, in order (``--hops``): ``pickup`` from the server's
push to the engine handing it to Ray (the node-side poll, and the wait for a free actor),
``dispatch`` to the ClientApp starting in the actor, ``handler`` the ClientApp itself (the robot's
step and its decoding and encoding), ``return`` back to the engine, ``server_wait`` from the round's
last reply reaching the engine to the server holding all of them."""


def round_records(out: Path, method: str, rounds: int) -> list[dict[str, Any]]:
    """The stored round records of a run (train + merge + checkpoint, both engines)."""
    store = RunStore(out)
    records = []
    for r in range(rounds):
        record = store.record(f"seed_0/{method}/round_{r:04d}")
        if record is None:
            raise RuntimeError(f"{out}: round {r} of {method} left no record")
        records.append(record)
    return records


def steady(records: list[dict[str, Any]], key: str) -> float:
    """The median of ``key`` over the rounds after the first: round 0 holds each Ray actor's start
    (torch's first steps in a fresh process), which a long run pays once; it is reported apart."""
    later = records[1:] or records
    return statistics.median(float(r.get(key, float("nan"))) for r in later)


class TimedApp:
    """The ClientApp, timed in the actor: appends (message id, start, end) of each call to ``log``.
    Defined in ``__main__``, so Ray's pickling carries it to the actors by value."""

    def __init__(self, app: Any, log: str) -> None:
        self.app, self.log = app, log

    def __call__(self, message: Any, context: Any) -> Any:
        start = time.time()
        out = self.app(message=message, context=context)
        with open(self.log, "a") as f:
            f.write(f"{message.metadata.message_id} {start:.6f} {time.time():.6f}\n")
        return out


class Hops:
    """Timestamps of every train message's hops through Flower's simulation engine (``--hops``)."""

    def __init__(self, log: Path) -> None:
        self.log, self.events, self.undo = log, [], []  # type: ignore[var-annotated]

    def patch(self, owner: Any, name: str, wrap: Callable[[Callable[..., Any]], Callable[..., Any]]) -> None:
        original = getattr(owner, name)
        setattr(owner, name, wrap(original))
        self.undo.append((owner, name, original))

    def __enter__(self) -> Hops:
        import flwr.server.superlink.fleet.vce.backend.raybackend as raybackend
        import flwr.superlink.grid.inmemory_grid as grid

        import fleetmerge.flower.client_app as client_app
        import fleetmerge.flower.server_app as server_app

        events, log = self.events, str(self.log)

        def on_push(push: Callable[..., Any]) -> Callable[..., Any]:
            def wrapped(grid_: Any, messages: Any) -> Any:
                messages, pushed = list(messages), time.time()  # before: a node may take one at once
                ids = list(push(grid_, messages))
                if any(m.metadata.message_type == "train" for m in messages):
                    events.append(("push", pushed, tuple(ids)))
                return ids

            return wrapped

        def on_receive(receive: Callable[..., Any]) -> Callable[..., Any]:
            def wrapped(grid_: Any, messages: Any, **kwargs: Any) -> Any:
                replies = list(receive(grid_, messages, **kwargs))
                if any(m.metadata.message_type == "train" for m in replies):
                    events.append(("receive", time.time(), ()))
                return replies

            return wrapped

        def on_process(process: Callable[..., Any]) -> Callable[..., Any]:
            def wrapped(backend: Any, message: Any, context: Any) -> Any:
                events.append(("submit", time.time(), (message.metadata.message_id,)))
                out = process(backend, message, context)
                events.append(("got", time.time(), (message.metadata.message_id,)))
                return out

            return wrapped

        def on_make(make: Callable[..., Any]) -> Callable[..., Any]:
            return lambda settings=None: TimedApp(make(settings), log)

        self.patch(grid.InMemoryGrid, "push_messages", on_push)
        self.patch(server_app.PromptGrid, "send_and_receive", on_receive)
        self.patch(raybackend.RayBackend, "process_message", on_process)
        self.patch(client_app, "make_client_app", on_make)
        return self

    def __exit__(self, *exc: object) -> None:
        for owner, name, original in reversed(self.undo):
            setattr(owner, name, original)

    def table(self) -> dict[str, float]:
        """The median seconds of each hop over the train messages of the rounds after the first."""
        handled = {}
        if self.log.exists():
            for line in self.log.read_text().splitlines():
                message_id, begun, ended = line.split()
                handled[message_id] = (float(begun), float(ended))
        rounds, current = [], None
        for kind, t, ids in self.events:
            if kind == "push":
                current = {"push": t, "ids": ids, "submit": {}, "got": {}}
                rounds.append(current)
            elif current is not None and kind in ("submit", "got"):
                current[kind][ids[0]] = t
            elif current is not None and kind == "receive":
                current["receive"] = t
        hops: dict[str, list[float]] = {h: [] for h in HOPS}
        for r in rounds[1:]:
            for m in r["ids"]:
                if m in handled and m in r["submit"] and m in r["got"]:
                    start, end = handled[m]
                    hops["pickup"].append(r["submit"][m] - r["push"])
                    hops["dispatch"].append(start - r["submit"][m])
                    hops["handler"].append(end - start)
                    hops["return"].append(r["got"][m] - end)
            if r["got"] and "receive" in r:
                hops["server_wait"].append(r["receive"] - max(r["got"].values()))
        return {h: round(statistics.median(v), 4) for h, v in hops.items() if v}


def measure(args: argparse.Namespace, steps: int, poll: float) -> dict[str, object]:
    """Both engines at ``steps`` local steps a round, one after the other; the Flower server looks
    for replies every ``poll`` seconds."""
    config = resolve_config("digits", "smoke", overrides(args, steps))
    with tempfile.TemporaryDirectory() as tmp:
        root, cache = Path(tmp), Path(args.cache) if args.cache else Path(tmp) / "cache"
        start = time.perf_counter()
        run_fleet(config, make_benchmark(config), root / "inproc", cache_dir=cache)
        inproc_total = time.perf_counter() - start
        hops = Hops(root / "handled.txt") if args.hops else contextlib.nullcontext()
        start = time.perf_counter()
        with hops:
            simulate_fleet(config, make_benchmark(config), root / "flower", cache_dir=cache,
                           cpus_per_robot=args.cpus_per_robot, reply_poll=poll)  # fmt: skip
        flower_total = time.perf_counter() - start
        ours = round_records(root / "inproc", args.method, args.rounds)
        theirs = round_records(root / "flower", args.method, args.rounds)
        hop_table = hops.table() if isinstance(hops, Hops) else {}
    row = compare(args, steps, poll, ours, theirs, "simulation")
    row |= {"inproc_total_s": round(inproc_total, 1), "flower_total_s": round(flower_total, 1)}
    if hop_table:
        row["flower_hops_s"] = hop_table
    return row


def measure_deployed(args: argparse.Namespace, steps: int, polls: list[float]) -> list[dict[str, object]]:
    """The in-process fleet, then a deployment on loopback (a SuperLink and one SuperNode per robot,
    TLS and node authentication on: :mod:`fleetmerge.flower.loopback`) running the same rounds once
    per reply poll in ``polls``."""
    from fleetmerge.flower import deploy
    from fleetmerge.flower.loopback import loopback
    from fleetmerge.flower.settings import FlowerSettings

    config = resolve_config("digits", "smoke", overrides(args, steps))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        root, cache = Path(tmp), Path(args.cache) if args.cache else Path(tmp) / "cache"
        run_fleet(config, make_benchmark(config), root / "inproc", cache_dir=cache)
        ours = round_records(root / "inproc", args.method, args.rounds)
        with loopback(root / "link", robots=args.robots) as link:
            for poll in polls:
                out = root / f"deployed-{poll}"
                settings = FlowerSettings(config, 0, args.method, str(out), str(cache), reply_poll=poll)
                app = deploy.write_app(root / f"app-{poll}", settings)
                deploy.submit_run(app.parent, link.address, link.certs / "ca.crt")
                store, deadline = RunStore(out), time.monotonic() + args.deployed_timeout
                while store.record(settings.key(args.method, "flower_result")) is None:
                    if time.monotonic() > deadline:
                        tail = (link.root / "superlink.log").read_text()[-2000:]
                        raise TimeoutError(
                            f"the deployed run did not finish in {args.deployed_timeout} s:\n{tail}"
                        )
                    time.sleep(0.5)
                rows.append(
                    compare(args, steps, poll, ours, round_records(out, args.method, args.rounds), "deployed")
                )
    return rows


def overrides(args: argparse.Namespace, steps: int) -> dict[str, Any]:
    return {"robots": args.robots, "rounds": args.rounds, "local_steps": steps,
            "seeds": (0,), "methods": (args.method,), "device": "cpu", "eval_every": 10**6}  # fmt: skip


def compare(
    args: argparse.Namespace,
    steps: int,
    poll: float,
    ours: list[dict[str, Any]],
    theirs: list[dict[str, Any]],
    engine: str,
) -> dict[str, object]:
    """One row: the in-process rounds (``ours``) against Flower's (``theirs``) on ``engine``."""
    inproc, flower = steady(ours, "wall_s"), steady(theirs, "wall_s")
    return {
        "engine": engine, "robots": args.robots, "rounds": args.rounds, "local_steps": steps,
        "method": args.method,
        "threads": args.threads, "cpus_per_robot": args.cpus_per_robot, "load_average": os.getloadavg()[0],
        "reply_poll_s": poll,
        "inproc_s_per_round": round(inproc, 3), "flower_s_per_round": round(flower, 3),
        "ratio_flower_over_inproc": round(flower / inproc, 2),
        "inproc_robots_s": round(steady(ours, "time/robots_s"), 3),
        "flower_robots_s": round(steady(theirs, "time/robots_s"), 3),
        "inproc_robot_max_s": round(steady(ours, "time/robot_max_s"), 3),
        "flower_robot_max_s": round(steady(theirs, "time/robot_max_s"), 3),
        "inproc_round0_s": round(float(ours[0]["wall_s"]), 2),
        "flower_round0_s": round(float(theirs[0]["wall_s"]), 2),
    }  # fmt: skip


def hop_cells(row: dict[str, Any]) -> str:
    hops = row.get("flower_hops_s", {})
    return " | ".join(f"{hops[h]:.3f}" if h in hops else "–" for h in HOPS)


def markdown(rows: list[dict[str, Any]], argv: list[str]) -> str:
    """The results page: every measurement, in the order it ran, and the medians per setting."""
    import platform

    import flwr

    lines = [
        "# Flower's round against the in-process round",
        "",
        f"Generated by `python perf/flower_overhead.py {' '.join(argv)}`; do not edit by hand. Digits smoke "
        f"fleet, {rows[0]['robots']} robots, `{rows[0]['method']}`, {rows[0]['rounds']} rounds a run; each "
        "figure is the median over the rounds after the first (round 0, each Ray actor's first torch "
        "steps, is reported apart). In process: one process, one torch thread, the robots one after the "
        f"other. *simulation*: Flower's simulation engine (Ray), {rows[0]['cpus_per_robot']} core per robot; "
        "*deployed*: a SuperLink and one SuperNode per robot on loopback, TLS and node authentication on "
        "(`fleetmerge.flower.loopback`), the robots' ClientApps in processes of their own. Flower "
        f"{flwr.__version__}, torch {torch.__version__}, Python {platform.python_version()}, "
        f"{os.cpu_count()} cores; the load "
        "average when each row ended is beside it (other jobs were paused while it ran).",
        "",
        "*robots*: the robots' own seconds in a round (the robot step, summed over the robots). *reply "
        "poll*: how often the server looks for the robots' replies (`--reply-poll`; Flower's own grids look "
        "every 0.1 s simulated and every 3 s deployed; fleetmerge's defaults since 2026-12-24: 0.005 s "
        "and 0.1 s). Hops, on the simulation engine "
        "(``--hops``), one train message's median seconds: *pickup*, the server's push to the engine "
        "handing it to Ray (the node-side 0.1 s poll, and "
        "the wait for a free actor); *dispatch*, to the ClientApp starting in the actor; *handler*, the "
        "ClientApp (the robot step, its decoding and encoding); *return*, back to the engine; *server wait*, "
        "from the round's last reply reaching the engine to the server holding it.",
        "",
        "| engine | reply poll s | local steps | in process s/round (robots) | Flower s/round (robots) "
        "| Flower / in process | pickup | dispatch | handler | return | server wait | load |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['engine']} | {row['reply_poll_s']} | {row['local_steps']} "
            f"| {row['inproc_s_per_round']:.3f} "
            f"({row['inproc_robots_s']:.3f}) | {row['flower_s_per_round']:.3f} "
            f"({row['flower_robots_s']:.3f}) "
            f"| {row['ratio_flower_over_inproc']:.2f} | {hop_cells(row)} | {row['load_average']:.2f} |"
        )
    lines += ["", "Medians over the repeats, per setting:", "",
              "| engine | reply poll s | local steps | runs | in process s/round | Flower s/round "
              "| Flower / in process | server wait | target (simulation, ≤ 1.5 × at 20 local steps) |",
              "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    settings = {(r["engine"], r["reply_poll_s"], r["local_steps"]) for r in rows}
    for key in sorted(settings, key=lambda k: (k[0] != "simulation", k[0], -k[1], k[2])):
        group = [r for r in rows if (r["engine"], r["reply_poll_s"], r["local_steps"]) == key]
        ratio = statistics.median(r["ratio_flower_over_inproc"] for r in group)
        hops = [r.get("flower_hops_s", {}) for r in group]
        wait = [h["server_wait"] for h in hops if "server_wait" in h]
        target = ("PASS" if ratio <= 1.5 else "FAIL") if key[0] == "simulation" and key[2] == 20 else "–"
        lines.append(
            f"| {key[0]} | {key[1]} | {key[2]} | {len(group)} "
            f"| {statistics.median(r['inproc_s_per_round'] for r in group):.3f} "
            f"| {statistics.median(r['flower_s_per_round'] for r in group):.3f} | {ratio:.2f} "
            f"| {f'{statistics.median(wait):.3f}' if wait else '–'} | {target} |"
        )
    return "\n".join(lines) + "\n"


def main() -> None:
    import sys

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=6)
    parser.add_argument("--local-steps", default="20", help="one count or a comma list (1,5,50)")
    parser.add_argument("--method", default="fleet_merge")
    parser.add_argument("--threads", type=int, default=1, help="torch threads here (Ray gives each robot 1)")
    parser.add_argument("--cache", help="dataset cache (default: a temporary one)")
    parser.add_argument("--cpus-per-robot", type=float, default=1.0, help="Ray's cores per robot (Flower)")
    parser.add_argument("--hops", action="store_true", help="time each train message's hops on Flower")
    parser.add_argument(
        "--reply-poll",
        help="the simulation server's reply poll in s, one or a comma list, "
        f"run in turn (default: fleetmerge's {SIMULATED_REPLY_POLL_S}; Flower's own is 0.1)",
    )
    parser.add_argument("--repeats", type=int, default=1, help="run every setting this many times, in turn")
    parser.add_argument(
        "--deployed",
        action="store_true",
        help="also a deployment on loopback (SuperLink + SuperNodes, TLS) per reply poll",
    )
    parser.add_argument(
        "--deployed-polls",
        default="3,0.1",
        help="the deployed server's reply polls in s (Flower's own: 3; fleetmerge's: 0.1)",
    )
    parser.add_argument(
        "--deployed-timeout", type=float, default=900.0, help="seconds a deployed run may take"
    )
    parser.add_argument(
        "--deployed-steps", default="20", help="local steps of the deployed runs (a comma list)"
    )
    parser.add_argument("--write-md", type=Path, help="write the results page here")  # fmt: skip
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    polls = [float(x) for x in args.reply_poll.split(",")] if args.reply_poll else [SIMULATED_REPLY_POLL_S]
    rows = []
    for _ in range(args.repeats):
        for poll in polls:
            rows += [measure(args, int(steps), poll) for steps in args.local_steps.split(",")]
    if args.deployed:  # once: each deployed run starts a process per robot and round
        deployed = [float(x) for x in args.deployed_polls.split(",")]
        for steps in args.deployed_steps.split(","):
            rows += measure_deployed(args, int(steps), deployed)
    print(
        "    engine | poll s | local steps | in process s/round (robots) | Flower s/round (robots) | Flower "
        "/ in process  (medians of the rounds after the first; robots: the robots' own seconds, summed)"
    )
    for row in rows:
        print(
            f"{row['engine']:>10} | {row['reply_poll_s']:>6} | {row['local_steps']:>11} "
            f"| {row['inproc_s_per_round']:>8} "
            f"({row['inproc_robots_s']:>6}) {'':>11}| {row['flower_s_per_round']:>8} "
            f"({row['flower_robots_s']:>6}) {'':>7}| {row['ratio_flower_over_inproc']:>5}"
        )
    if args.hops:
        print("\nFlower, one train message's hops (median seconds): " + ", ".join(HOPS))
        for row in rows:
            print(f"{row['reply_poll_s']:>6} | {row['local_steps']:>11} | " + hop_cells(row))
    for row in rows:
        print(json.dumps(row))
    if args.write_md:
        args.write_md.write_text(markdown(rows, sys.argv[1:]))
        print(f"wrote {args.write_md}")


if __name__ == "__main__":
    main()
