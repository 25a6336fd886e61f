"""LeRobot datasets written and read by ``lerobot`` itself, against fleetmerge's reader and writer.

fleetmerge reads LeRobot's on-disk format without ``lerobot`` (``fleetmerge.data.lerobot``; its tests
build datasets to the published layout with pyarrow). This script checks both directions against the
real library, which needs Python >= 3.12 and a multi-GB torch, so it is installed in a throwaway
virtualenv under the user cache (``~/.cache/fleetmerge-bench/lerobot``; never the project's venv, never
a dependency):

1. ``lerobot`` writes one dataset per robot (``LeRobotDataset.create``, ``add_frame``,
   ``save_episode``, ``finalize``; low-dimensional ``observation.state`` and ``action``, no video) and
   reads every frame back with ``LeRobotDataset``; fleetmerge reads the same folders
   (``read_lerobot``) and the two are compared frame by frame;
2. ``fleetmerge run --benchmark hdf5 --data`` those folders (the smoke preset) trains a fleet on them;
3. ``fleetmerge convert`` turns a robomimic-layout file into a LeRobot folder, and ``lerobot`` loads
   that folder and its frames are compared with the file's.

Prints a table; exit 1 when a comparison fails. ``--lerobot-python`` uses a Python that already has
``lerobot``. Nothing downloads at run time except the one-time install (``HF_HUB_OFFLINE=1`` in the
``lerobot`` processes).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

LEROBOT = "lerobot[dataset]==0.7.1"

WRITE = """
import json, sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root, dump = sys.argv[1], sys.argv[5]
robot, episodes, steps = (int(x) for x in sys.argv[2:5])
rng = np.random.default_rng(robot)
weight = rng.normal(size=(5, 2))
features = {"observation.state": {"dtype": "float32", "shape": (5,), "names": None},
            "action": {"dtype": "float32", "shape": (2,), "names": None}}
dataset = LeRobotDataset.create(repo_id=f"fleetmerge/robot{robot}", fps=10, features=features, root=root,
                                use_videos=False)
for _ in range(episodes):
    for _ in range(steps):
        state = rng.normal(size=5).astype(np.float32)
        dataset.add_frame({"observation.state": state, "action": np.tanh(state @ weight).astype(np.float32),
                           "task": f"lift {robot}"})
    dataset.save_episode()
dataset.finalize()
"""

READ = """
import sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root, dump = sys.argv[1], sys.argv[2]
dataset = LeRobotDataset(repo_id="fleetmerge/check", root=root)
frames = [dataset[i] for i in range(len(dataset))]
np.savez(dump, state=np.stack([f["observation.state"].numpy() for f in frames]),
         action=np.stack([f["action"].numpy() for f in frames]),
         episode=np.array([int(f["episode_index"]) for f in frames]),
         index=np.array([int(f["frame_index"]) for f in frames]))
print(len(frames), dataset.meta.info["codebase_version"])
"""


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "fleetmerge-bench"


def python312() -> str:
    """A Python >= 3.12 for the throwaway venv: ``python3.12`` / ``python3.13`` on PATH or pyenv's."""
    for name in ("python3.12", "python3.13"):
        found = shutil.which(name)
        if found and subprocess.run([found, "--version"], capture_output=True).returncode == 0:
            return found
    for root in sorted((Path.home() / ".pyenv" / "versions").glob("3.1[23]*")):
        if (root / "bin" / "python3").exists():
            return str(root / "bin" / "python3")
    raise SystemExit("lerobot needs Python >= 3.12: none found on PATH or in ~/.pyenv/versions")


def ensure_lerobot() -> Path:
    """A virtualenv with ``lerobot`` (made once), and its python."""
    venv = cache_dir() / "lerobot"
    python = venv / "bin" / "python"
    if (venv / ".installed").exists():
        return python
    subprocess.run([python312(), "-m", "venv", "--clear", str(venv)], check=True)
    subprocess.run([str(python), "-m", "pip", "install", "--quiet", LEROBOT], check=True)
    (venv / ".installed").write_text(LEROBOT)
    return python


def in_lerobot(python: Path, code: str, *args: str) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
    env.pop("PYTHONPATH", None)
    done = subprocess.run([str(python), "-c", code, *args], capture_output=True, text=True, env=env)
    if done.returncode:
        raise RuntimeError(f"lerobot failed:\n{done.stderr[-3000:]}")
    return done.stdout.strip()


def compare(dump: Path, episodes: list) -> tuple[int, float]:  # type: ignore[type-arg]
    """Frames lerobot read, against fleetmerge's episodes: the count and the largest difference."""
    theirs = np.load(dump)
    ours_state = np.concatenate([ep.obs["observation.state"] for ep in episodes])
    ours_action = np.concatenate([ep.actions for ep in episodes])
    order = np.lexsort((theirs["index"], theirs["episode"]))
    if len(order) != len(ours_state):
        return len(order), float("inf")
    gap = max(
        float(np.abs(theirs["state"][order] - ours_state).max()),
        float(np.abs(theirs["action"][order] - ours_action).max()),
    )
    return len(order), gap


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--lerobot-python", type=Path, help="a Python with lerobot installed (default: the throwaway venv)"
    )
    parser.add_argument("--robots", type=int, default=2)
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args(argv)
    from fleetmerge.cli.main import main as fleetmerge
    from fleetmerge.data.lerobot import read_lerobot

    python = args.lerobot_python or ensure_lerobot()
    version = in_lerobot(python, "import lerobot; print(lerobot.__version__)")
    rows, failed = [], False
    with tempfile.TemporaryDirectory(prefix="fleetmerge-lerobot-") as tmp:
        root = Path(tmp)
        folders = []
        for robot in range(args.robots):  # 1. lerobot writes, both read
            folder, dump = root / f"lift_{robot}", root / f"lerobot_{robot}.npz"
            in_lerobot(python, WRITE, str(folder), str(robot), str(args.episodes), str(args.steps), str(dump))
            read_back = in_lerobot(python, READ, str(folder), str(dump))
            count, gap = compare(dump, read_lerobot(folder))
            ok = count == args.episodes * args.steps and gap == 0.0
            failed |= not ok
            rows.append((f"written by lerobot, robot {robot} (lerobot reads {read_back})", count, gap, ok))
            folders.append(folder)
        out = root / "run"  # 2. a fleet on them
        status = fleetmerge(["run", "--benchmark", "hdf5", "--data", ",".join(map(str, folders)), "--preset",
                             "smoke", "--methods", "local,fedavg,joint", "--jobs", "1", "--out", str(out),
                             "--cache", str(root / "cache")])  # fmt: skip
        summary = json.loads((out / "summary.json").read_text()) if status == 0 else {}
        scores = {m: round(r["score_mean"], 3) for m, r in summary.get("methods", {}).items()}
        failed |= status != 0
        rows.append(
            (f"fleetmerge run --benchmark hdf5 on them (exit {status}): {scores}", "–", "–", status == 0)
        )
        robomimic = root / "converted.hdf5"  # 3. fleetmerge writes, lerobot reads
        fleetmerge(["convert", str(folders[0]), "--out", str(robomimic)])
        mine = root / "from_fleetmerge"
        fleetmerge(["convert", str(robomimic), "--out", str(mine)])
        dump = root / "fleetmerge_written.npz"
        read_back = in_lerobot(python, READ, str(mine), str(dump))
        from fleetmerge.data import read_episodes

        episodes = read_episodes(robomimic)
        renamed = [type(ep)(obs={"observation.state": ep.obs["observation.state"]}, actions=ep.actions)
                   for ep in episodes]  # fmt: skip
        count, gap = compare(dump, renamed)
        ok = count == sum(ep.num_samples for ep in episodes) and gap == 0.0
        failed |= not ok
        rows.append((f"written by fleetmerge convert, read by lerobot ({read_back})", count, gap, ok))
    print(f"lerobot {version} (Python >= 3.12, throwaway venv), fleetmerge's reader and writer\n")
    print("| check | frames | max abs difference | result |\n|---|---|---|---|")
    for what, count, gap, ok in rows:
        shown = gap if isinstance(gap, str) else f"{gap:g}"
        print(f"| {what} | {count} | {shown} | {'PASS' if ok else 'FAIL'} |")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
