"""Try `fleetmerge` with bad inputs, as a new user (or a damaged disk) would give them, and write the
table of what each one answers: docs/bad-inputs.md is this script's output.

Each case runs the real command line in a subprocess on the linear smoke fleet (a few seconds each),
with its own damaged copy of one prepared dataset cache. The table records the exit code, whether a
Python traceback reached the user, and the message's last lines as printed.

    python scripts/bad_inputs.py --out docs/bad-inputs.md     # about 3 minutes on 2 cores
    python scripts/bad_inputs.py                              # print the table only

It needs the project installed (the README's test command does it) and writes only under a
temporary directory, and --out.
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import h5py
import numpy as np

SMOKE = ["--benchmark", "linear", "--preset", "smoke"]
"""The fleet every case runs: three robots, two rounds, one seed (seconds)."""


def fleetmerge(*words: str) -> tuple[int, str]:
    """Exit code and standard error of ``fleetmerge <words>`` (the installed command line)."""
    done = subprocess.run(
        [sys.executable, "-m", "fleetmerge.cli.main", *words], capture_output=True, text=True, timeout=900
    )
    return done.returncode, done.stderr


def robot_files(cache: Path) -> list[Path]:
    return sorted((cache / "linear").glob("*/robot_*.hdf5"))


def set_obs(path: Path, value: float) -> None:
    with h5py.File(path, "r+") as f:
        state = f["data/demo_3/obs/state"][()]
        state[1, 0] = value
        del f["data/demo_3/obs/state"]
        f["data/demo_3/obs/state"] = state


def int_actions(path: Path) -> None:
    with h5py.File(path, "r+") as f:
        actions = f["data/demo_0/actions"][()]
        del f["data/demo_0/actions"]
        f["data/demo_0/actions"] = actions.astype(np.int64)


def no_steps(path: Path) -> None:
    """``demo_2`` emptied: every one of its arrays of length 0."""
    with h5py.File(path, "r+") as f:
        demo = f["data/demo_2"]
        keys: list[str] = []
        demo.visititems(lambda name, item: keys.append(name) if isinstance(item, h5py.Dataset) else None)
        for key in keys:
            empty = np.zeros((0, *demo[key].shape[1:]), demo[key].dtype)
            del demo[key]
            demo[key] = empty


def rewrite_states(path: Path, change: Callable[[np.ndarray], np.ndarray]) -> None:
    """Every demo's ``obs/state`` of ``path`` replaced by ``change`` of it."""
    with h5py.File(path, "r+") as f:
        for name in [n for n in f["data"] if n.startswith("demo_")]:
            state = f[f"data/{name}/obs/state"][()]
            del f[f"data/{name}/obs/state"]
            f[f"data/{name}/obs/state"] = change(state)


def widen(path: Path) -> None:
    rewrite_states(path, lambda state: np.concatenate([state, state[:, :1]], axis=1))


def rescale(path: Path, factor: float) -> None:
    rewrite_states(path, lambda state: state * factor)


@contextlib.contextmanager
def held(out: Path) -> Iterator[None]:
    """``out`` in use, as another run would hold it."""
    from fleetmerge.runs.rundir import run_dir_lock

    with run_dir_lock(out, create=True):
        yield


BANNER = ("fleetmerge run: linear (preset", "seeds ", "iterative merging:", "writing to", "resuming in")
"""Lines of the run's banner, left out of what a case said."""

Case = tuple[str, Callable[[Path, Path], list[str]]]


def cases(finished: Path) -> list[Case]:
    """(what is wrong, a function of (work dir, its cache) that damages and returns the arguments)."""

    def into(out: Path | str, cache: Path | str, *extra: str) -> list[str]:
        return ["run", *SMOKE, "--cache", str(cache), "--out", str(out), *extra]

    def data(damage: Callable[[list[Path]], object]) -> Callable[[Path, Path], list[str]]:
        def make(work: Path, cache: Path) -> list[str]:
            damage(robot_files(cache))
            return into(work / "run", cache)

        return make

    def file_out(work: Path, cache: Path) -> list[str]:
        (work / "file").write_text("x")
        return into(work / "file", cache)

    def damaged_summary(work: Path, cache: Path) -> list[str]:
        (work / "run").mkdir()
        (work / "run" / "config.json").write_text("{}")
        (work / "run" / "summary.json").write_text("{not json")
        return ["report", str(work / "run")]

    return [
        ("`--out` is a file", file_out),
        ("`--out` cannot be written (`/sys`, even for root)", lambda w, c: into("/sys/fm/run", c)),
        ("`--cache` cannot be written", lambda w, c: into(w / "run", "/sys/fm")),
        ("`--out` in use by another run", lambda w, c: into(w / "run", c)),
        ("`--resume` where no run exists", lambda w, c: into(w / "run", c, "--resume")),
        ("`--resume` on a finished run", lambda w, c: into(finished, c, "--methods", "local", "--resume")),
        ("a new run where a run already is", lambda w, c: into(finished, c)),
        ("`--seeds 0,0`", lambda w, c: into(w / "run", c, "--seeds", "0,0")),
        ("`--seeds=-1`", lambda w, c: into(w / "run", c, "--seeds=-1")),
        ("`--option hidden=abc`", lambda w, c: into(w / "run", c, "--option", "hidden=abc")),
        ("`--update-bound 0.5`", lambda w, c: into(w / "run", c, "--update-bound", "0.5")),
        ("`--option hiden=64` (unknown key)", lambda w, c: into(w / "run", c, "--option", "hiden=64")),
        ("a mistyped flag (`--round 3`)", lambda w, c: into(w / "run", c, "--round", "3")),
        ("`report` on a directory that does not exist", lambda w, c: ["report", str(w / "nope")]),
        ("`report` on a damaged `summary.json`", damaged_summary),
        ("a cached robot file cut short", data(lambda fs: fs[0].write_bytes(fs[0].read_bytes()[:100]))),
        ("NaN in robot 1's `demo_3`", data(lambda fs: set_obs(fs[1], float("nan")))),
        ("a demo of no steps in robot 1's file", data(lambda fs: no_steps(fs[1]))),
        ("int64 actions in robot 2's file", data(lambda fs: int_actions(fs[2]))),
        ("one robot's observations one feature wider", data(lambda fs: widen(fs[2]))),
        ("robot 0's file copied into robot 1's place", data(lambda fs: shutil.copyfile(fs[0], fs[1]))),
        (
            "one observation of 1e30 in robot 1's file (the run goes on)",
            data(lambda fs: set_obs(fs[1], 1e30)),
        ),
        (
            "every observation of robot 1's file a million times the others' (another unit)",
            data(lambda fs: rescale(fs[1], 1e6)),
        ),
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="the Markdown page to write (default: print only)")
    args = parser.parse_args()
    rows = []
    with tempfile.TemporaryDirectory(prefix="fleetmerge-bad-") as tmp:
        root = Path(tmp)
        cache = root / "cache"
        finished = root / "finished"
        code, err = fleetmerge(
            "run", *SMOKE, "--methods", "local", "--cache", str(cache), "--out", str(finished)
        )
        if code != 0:
            raise SystemExit(f"the clean smoke run failed (exit {code}):\n{err[-2000:]}")
        for i, (what, make) in enumerate(cases(finished)):
            work = root / f"case_{i}"
            work.mkdir()
            shutil.copytree(cache, work / "cache")
            argv = make(work, work / "cache")
            start = time.perf_counter()
            with held(work / "run") if what.startswith("`--out` in use") else contextlib.nullcontext():
                code, err = fleetmerge(*argv)
            wall = time.perf_counter() - start
            lines = [line.strip() for line in err.replace("\r", "\n").splitlines() if line.strip()]
            lines = [line[line.index("WARNING") :] if "WARNING" in line else line for line in lines]
            said = [line for line in lines if "%|" not in line and not line.startswith(BANNER)]
            said = [line for line in said[:-3] if line.startswith("WARNING")] + said[-3:]
            rows.append((what, code, "Traceback" in err, said, wall))
            print(f"{what}: exit {code} ({wall:.0f} s)", file=sys.stderr)
    page = render(rows)
    print(page)
    if args.out is not None:
        args.out.write_text(page)
    return 0


def render(rows: list[tuple[str, int, bool, list[str], float]]) -> str:
    tracebacks = sum(row[2] for row in rows)
    lines = [
        "# Bad inputs and what `fleetmerge` answers",
        "",
        "Generated by `python scripts/bad_inputs.py --out docs/bad-inputs.md` (do not edit by hand): each",
        "row is the real command line on the linear smoke fleet with one thing wrong, run in a",
        "subprocess; *said* is the last lines of what it printed to standard error. Issue 31 asks that",
        "every expected failure print a clear line, exit non-zero and show no traceback (`--debug`",
        "shows one).",
        "",
        f"{len(rows)} cases; {tracebacks} reached the user as a Python traceback.",
        "",
        "| what is wrong | exit | traceback | said |",
        "|---|---|---|---|",
    ]
    for what, code, traceback, said, _ in rows:
        text = "<br>".join(s.replace("|", "\\|") for s in said)
        lines.append(f"| {what} | {code} | {'yes' if traceback else 'no'} | {text} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
