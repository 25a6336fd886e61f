"""Time the README's main job: `fleetmerge run` with no options, as a newcomer runs it.

It runs the command in a fresh run directory with a fresh dataset cache (so data generation is
counted), and prints the wall time, the CPU seconds of the run and every process it started, the
load average before and after, the machine, and the run's own closing table. The README's stated
time comes from this script.

    python perf/main_job.py                        # the default, on this machine
    python perf/main_job.py --args "--preset smoke" # any other arguments to fleetmerge run
    python perf/main_job.py --json /tmp/main_job.json

It does not install anything: activate the project's virtualenv first (the README's first command
does both; `pip install` took about 2 minutes on these machines with the registry's wheels cached).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from merge_speed import cpu_model  # perf/ is on the path of a script run from it


def _seconds(clock: str) -> int:
    parts = [int(x) for x in clock.split(":")]
    return sum(v * 60**i for i, v in enumerate(reversed(parts)))


def eta_spread(stderr: str, wall: float, after: float = 0.1) -> tuple[float, float, int] | None:
    """The least and greatest total time the bar predicted (elapsed + remaining) once ``after`` of
    the wall time had passed, and how many refreshes that covers; ``None`` without a bar."""
    import re

    pattern = re.compile(r"\[(\d+(?::\d+)+)<(\d+(?::\d+)+),")
    totals = [
        _seconds(e) + _seconds(r)
        for e, r in pattern.findall(stderr.replace("\r", "\n"))
        if _seconds(e) >= after * wall
    ]
    return (min(totals), max(totals), len(totals)) if totals else None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--args", default="", help="arguments to fleetmerge run (default none: the main job)")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    parser.add_argument("--keep", type=Path, help="run directory to keep (default: a temporary one)")
    parser.add_argument("--limit-min", type=float, default=10.0, help="the README's promise (default 10)")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="fleetmerge-main-job-") as tmp:
        out = args.keep or Path(tmp) / "run"
        env = {**os.environ, "FLEETMERGE_CACHE": str(Path(tmp) / "cache")}  # nothing cached before
        command = ["fleetmerge", "run", *shlex.split(args.args), "--out", str(out)]
        load_before = os.getloadavg()
        start = time.perf_counter()
        done = subprocess.run(command, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - start
        load_after = os.getloadavg()
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        if done.returncode != 0:
            print(done.stderr[-4000:], file=sys.stderr)
            print(f"fleetmerge run exited {done.returncode}", file=sys.stderr)
            return done.returncode
        summary = json.loads((out / "summary.json").read_text())
        figures = {
            "command": shlex.join(command[:-2]),
            "wall_s": round(wall, 1),
            "cpu_user_s": round(usage.ru_utime, 1),
            "cpu_sys_s": round(usage.ru_stime, 1),
            "peak_rss_mb_largest_process": round(usage.ru_maxrss / 1024, 1),
            "load_before": [round(x, 2) for x in load_before],
            "load_after": [round(x, 2) for x in load_after],
            "cores": os.cpu_count(),
            "cpu": cpu_model(),
            "jobs": summary.get("jobs", 1),
            "scores": {m: round(v["score_mean"], 3) for m, v in summary["methods"].items()},
        }
        spread = eta_spread(done.stderr, wall)
        if spread:
            figures["eta_total_s_min_max"] = [spread[0], spread[1]]
    print(done.stdout)
    print(f"\ncommand:   {figures['command']}")
    print(f"wall:      {wall / 60:.1f} min ({wall:.0f} s)   target <= {args.limit_min:g} min: "
          f"{'PASS' if wall <= 60 * args.limit_min else 'FAIL'}")  # fmt: skip
    print(f"CPU:       {usage.ru_utime:.0f} s user, {usage.ru_stime:.0f} s system; "
          f"seeds at once: {figures['jobs']}")  # fmt: skip
    print(f"machine:   {figures['cores']} cores, {figures['cpu']}; load {load_before[0]:.2f} before, "
          f"{load_after[0]:.2f} after")  # fmt: skip
    if spread:
        low, high, refreshes = spread
        print(f"ETA:       predicted total, from 10 % of the run on: {low / 60:.1f} to {high / 60:.1f} "
              f"min over {refreshes} refreshes (actual {wall / 60:.1f} min)")  # fmt: skip
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
