"""Wall time and peak memory of every merger on recurrent policies, and ``rebasin`` vs ``weight_matching``.

Part 1 merges N randomly initialised LSTM policies (``Linear(39→H)`` + tanh encoder, 2-layer
``LSTM(H)``, ``Linear(H→4)`` head) with

- ``fedavg``;
- ``git_rebasin`` (MergeMany, the default mode);
- ``fleet_merge`` data-free;
- ``fleet_merge`` with a data objective: robot i's loss is the behaviour-cloning MSE of
  ``torch.func.functional_call(policy, params, obs_i)`` against ``actions_i`` on a small synthetic
  batch of its own;
- ``activation_match`` and ``regmean`` (issue 28), each robot's probe a trace of the same
  architecture built as a ``RecurrentCore`` (``fleetmerge.policies.probe.trace_core``) on its own
  synthetic batch; the probes' forward passes are inside the timed call;
- ``zip_merge`` with its defaults (every robot's probe at each of the N - 1 steps) and
  ``zip_merge_partial`` (``within=True``, the partial slots), probed the same way;
- ``regmean_sequential``: RegMean, then every map solved again on the merged policy's own inputs
  (every robot's probe at each map's step), probed the same way;

for N ∈ {2, 10, 50} and H ∈ {128, 256, 512}, each with its defaults (``AlignConfig()``, and the anchor
mode ``fleet_merge`` picks by itself; both are recorded with the results). Only the merge call is timed.
The issue-2 targets (50 two-layer LSTM(256): fedavg < 1 s, git_rebasin < 30 s, data-free fleet_merge
< 60 s) are printed with PASS/FAIL beside the measured figure; they are not assertions.

Part 2 runs, in the same invocation, the PyPI package ``rebasin==0.0.47`` (``PermutationCoordinateDescent``)
and our ``weight_matching`` on a 784→512→512→10 MLP with two independent initialisations, and reports
the objective each reaches (our ``matching_objective`` evaluated on each method's permutations) and
seconds. ``rebasin`` is installed into a throwaway virtualenv under the user cache directory
(``$XDG_CACHE_HOME/fleetmerge-bench`` or ``~/.cache/fleetmerge-bench``; never the project's venv, never a
dependency) with the same CPU wheel ``torch==2.13.0``. It runs in a subprocess that reads both models from
safetensors files and writes its permuted model back; the permutations it chose are recovered here by
matching rows (a row sorted along its other axis does not depend on the input permutation), checked to
reproduce its output exactly, and scored in this process. If anything fails the script says what and goes on.

Memory. ``tracemalloc`` sees only Python's allocator, not torch's (``c10`` allocates tensors with its own
``malloc``), so it would report a few kilobytes for a merge that touches gigabytes. Every measurement
therefore runs in a fresh ``python`` subprocess and reports ``resource.getrusage(RUSAGE_SELF).ru_maxrss``
(the kernel's peak resident set size, which counts every allocator): ``peak_rss_mb`` at the end of the
merge and ``base_rss_mb`` just before it (interpreter + torch + the N input models). ``peak - base`` is a
lower bound of the merge's own working memory. This needs no extra package (psutil is not a project
dependency) and, unlike polling, cannot miss a short-lived peak; a fresh process per measurement keeps
one measurement's peak from hiding the next.

Run ``python perf/merge_speed.py --quick`` to smoke-test (a subset, seconds to minutes), or with no
flag for the full grid (hours on 2 shared cores). ``--json PATH`` and ``--write-md PATH`` save the
results; ``--profile METHOD N H`` prints a cProfile of one merge in this process.
"""

from __future__ import annotations

import argparse
import cProfile
import functools
import hashlib
import json
import os
import platform
import pstats
import resource
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import nn

from fleetmerge.cli.jobs import usable_cores
from fleetmerge.merge import (
    AlignConfig,
    LossFn,
    MergeResult,
    fedavg,
    fleet_merge,
    git_rebasin,
    matching_objective,
    weight_matching,
)
from fleetmerge.symmetry import PermutationSpec, apply_permutation, spec_for

OBS_DIM, ACT_DIM = 39, 4
FULL_NS, FULL_HS = (2, 10, 50), (128, 256, 512)
QUICK_NS, QUICK_HS = (2, 10), (128,)
METHODS = (
    "fedavg", "git_rebasin", "fleet_merge", "fleet_merge_data", "activation_match", "regmean", "zip_merge",
    "zip_merge_partial", "regmean_sequential",
)  # fmt: skip
PROBE_METHODS = ("activation_match", "regmean", "zip_merge", "zip_merge_partial", "regmean_sequential")
"""Mergers that read each robot's data through a probe: timed with the probes (every robot's forward
passes run here one after another; in a fleet each robot runs its own)."""
TARGETS: dict[tuple[str, int, int], float] = {
    ("fedavg", 50, 256): 1.0,
    ("git_rebasin", 50, 256): 30.0,
    ("fleet_merge", 50, 256): 60.0,
}
"""Issue 2: seconds to merge 50 two-layer LSTM(256) policies on 2 CPU cores."""
BATCH, SEQ_LEN = 16, 20  # synthetic BC batch of each robot for the data objective
MLP_DIMS = (784, 512, 512, 10)
REBASIN_VERSION = "0.0.47"
TORCH_PIN = "torch==2.13.0"
RESULT_MARK = "RESULT_JSON "


class LSTMPolicy(nn.Module):
    """MLP encoder ``Linear(39→H)`` + tanh, 2-layer ``LSTM(H)``, ``Linear(H→4)`` head.

    ``forward(obs)``: obs ``(B, T, 39)`` -> actions ``(B, T, 4)``.
    """

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(OBS_DIM, hidden), nn.Tanh())
        self.core = nn.LSTM(hidden, hidden, num_layers=2, batch_first=True)
        self.head = nn.Linear(hidden, ACT_DIM)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        features, _ = self.core(self.encoder(obs))
        out: torch.Tensor = self.head(features)
        return out


@dataclass(frozen=True)
class Measurement:
    """One merge: which, how long, how much memory (see the module docstring for the memory method)."""

    method: str
    n: int
    hidden: int
    seconds: float | None
    peak_rss_mb: float | None
    base_rss_mb: float | None
    target_s: float | None
    verdict: str
    info: dict[str, Any]
    runs_s: list[float]
    """Wall time of every run; ``seconds`` is their minimum."""
    code: str = ""
    """:func:`code_version` of the library each run imported (comma-separated if they differ)."""
    error: str | None = None


@dataclass(frozen=True)
class GridOptions:
    """Which merges to measure and how."""

    ns: tuple[int, ...]
    """Fleet sizes N."""
    hs: tuple[int, ...]
    """LSTM hidden sizes H."""
    methods: tuple[str, ...]
    """Names from :data:`METHODS`."""
    threads: int
    """``torch.set_num_threads`` in every worker."""
    timeout: float
    """Seconds one run may take before it is reported as timed out."""
    repeats: int = 3
    """Runs at most per row (fresh process each); the minimum time is reported."""
    repeat_budget: float = 20.0
    """Repeat only while the runs so far took less than this many seconds in total."""


# --------------------------------------------------------------------------- environment


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (``platform.processor()`` elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def load_average() -> str:
    """The 1/5/15-minute load averages: how busy the machine was (2 cores: above 2 means contention)."""
    try:
        return " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


MEASURED_PACKAGES = ("__init__.py", "merge", "symmetry")
"""The parts of ``src/fleetmerge`` that the measured merges run."""


def code_version() -> str:
    """``sha1`` of the measured library sources, and the commit they were read at (read-only git).

    Others edit the library while benchmarks run, so every run records the code it imported; the
    hash changes only when ``fleetmerge.merge``/``fleetmerge.symmetry`` change, whatever else is committed.
    """
    package = Path(__file__).resolve().parents[1] / "src" / "fleetmerge"
    digest = hashlib.sha1()
    for name in MEASURED_PACKAGES:
        files = [package / name] if name.endswith(".py") else sorted((package / name).rglob("*.py"))
        for path in files:
            digest.update(path.relative_to(package).as_posix().encode() + b"\0" + path.read_bytes())
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=package, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    return f"sha1:{digest.hexdigest()[:10]} (at {commit})"


def _code_hash(version: str) -> str:
    return version.split(" ")[0]


def environment(threads: int) -> dict[str, Any]:
    """What the numbers were measured on, and with which code and alignment defaults."""
    return {
        "code": code_version(),
        "align_config": asdict(AlignConfig()),
        "torch": torch.__version__,
        "threads": threads,
        "cores": usable_cores(),
        "cpu": cpu_model(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "load_average_start": load_average(),
    }


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, MiB (Linux reports ``ru_maxrss`` in KiB)."""
    scale = 1.0 / (1024 * 1024) if sys.platform == "darwin" else 1.0 / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale


# --------------------------------------------------------------------------- part 1: merges


def make_fleet(
    n: int, hidden: int, seed: int = 0
) -> tuple[LSTMPolicy, PermutationSpec, list[dict[str, torch.Tensor]]]:
    """``n`` independently initialised policies' state dicts, the module and its derived spec."""
    policy = LSTMPolicy(hidden)
    spec = spec_for(policy, example_inputs=(torch.randn(2, 3, OBS_DIM),))
    models = []
    for i in range(n):
        torch.manual_seed(seed + i)
        models.append({k: v.detach().clone() for k, v in LSTMPolicy(hidden).state_dict().items()})
    return policy, spec, models


def bc_loss(policy: nn.Module, obs: torch.Tensor, actions: torch.Tensor) -> LossFn:
    """Behaviour-cloning MSE of ``policy`` with the given parameters on one robot's batch.

    ``obs`` ``(B, T, 39)``, ``actions`` ``(B, T, 4)``.
    """

    def loss(params: dict[str, torch.Tensor]) -> torch.Tensor:
        predicted = torch.func.functional_call(policy, params, (obs,))
        return torch.nn.functional.mse_loss(predicted, actions)

    return loss


def make_loss_fns(policy: nn.Module, n: int, seed: int = 0) -> list[LossFn]:
    """One loss per robot, each on its own synthetic batch (random observations and target actions)."""
    generator = torch.Generator().manual_seed(seed + 10_000)
    return [
        bc_loss(
            policy,
            torch.randn(BATCH, SEQ_LEN, OBS_DIM, generator=generator),
            torch.randn(BATCH, SEQ_LEN, ACT_DIM, generator=generator),
        )
        for _ in range(n)
    ]


def run_merge(
    method: str,
    spec: PermutationSpec,
    models: Sequence[dict[str, torch.Tensor]],
    loss_fns: Sequence[LossFn] | None,
) -> MergeResult:
    """Call the merger ``method`` with its defaults (``fleet_merge_data`` = fleet_merge with losses)."""
    if method == "fedavg":
        return fedavg(spec, models)
    if method == "git_rebasin":
        return git_rebasin(spec, models)
    if method == "fleet_merge":
        return fleet_merge(spec, models, config=AlignConfig())
    if method == "fleet_merge_data":
        return fleet_merge(spec, models, loss_fns=loss_fns, config=AlignConfig())
    raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")


def summarise_info(method: str, info: dict[str, Any]) -> dict[str, Any]:
    """The few diagnostics worth keeping from a merger's ``info``."""
    out: dict[str, Any] = {}
    if method == "git_rebasin":
        out["sweeps"] = info.get("sweeps")
    if method.startswith("fleet_merge"):
        out["anchor_mode"] = info.get("anchor_mode")
        align = info.get("align", [])
        first = [a["loss_first"] for a in align if a.get("loss_first") is not None]
        last = [a["loss_last"] for a in align if a.get("loss_last") is not None]
        if first:
            out["align_loss_first_mean"] = float(np.mean(first))
            out["align_loss_last_mean"] = float(np.mean(last))
        out["steps"] = AlignConfig().steps
        if any("guard_rejected" in a for a in align):
            out["guard_rejected"] = f"{sum(bool(a.get('guard_rejected')) for a in align)}/{len(align)}"
    return out


def probe_fleet(
    n: int, hidden: int, seed: int = 0
) -> tuple[PermutationSpec, list[dict[str, torch.Tensor]], list[Any]]:
    """:func:`make_fleet`'s architecture as ``RecurrentCore`` policies, with one probe per robot on
    its own synthetic batch."""
    from fleetmerge.policies import RecurrentCore
    from fleetmerge.policies.core import PolicyConfig
    from fleetmerge.policies.probe import trace_core

    config = PolicyConfig(OBS_DIM, ACT_DIM, encoder=(hidden,), hidden=hidden, layers=2, activation="tanh")
    work = RecurrentCore(config)
    spec = work.permutation_spec()
    models, probes = [], []
    generator = torch.Generator().manual_seed(seed + 10_000)
    mask = torch.ones(BATCH, SEQ_LEN, dtype=torch.bool)
    for i in range(n):
        torch.manual_seed(seed + i)
        models.append({k: v.detach().clone() for k, v in RecurrentCore(config).state_dict().items()})
        obs = torch.randn(BATCH, SEQ_LEN, OBS_DIM, generator=generator)
        probes.append(lambda params, obs=obs: trace_core(work, params, obs, mask))
    return spec, models, probes


def worker(method: str, n: int, hidden: int, threads: int, seed: int = 0) -> dict[str, Any]:
    """One measurement in this process: build the fleet, time the merge, read the peak RSS."""
    from fleetmerge.merge import activation_match, regmean, regmean_sequential, zip_merge

    torch.set_num_threads(threads)
    if method in PROBE_METHODS:
        spec, models, probes = probe_fleet(n, hidden, seed)
        mergers = {"activation_match": activation_match, "regmean": regmean, "zip_merge": zip_merge,
                   "zip_merge_partial": functools.partial(zip_merge, within=True),
                   "regmean_sequential": regmean_sequential}  # fmt: skip
        base = peak_rss_mb()
        start = time.perf_counter()
        result = mergers[method](spec, models, probes=probes)
        seconds = time.perf_counter() - start
        return {"seconds": seconds, "peak_rss_mb": peak_rss_mb(), "base_rss_mb": base, "info": {},
                "code": code_version()}  # fmt: skip
    policy, spec, models = make_fleet(n, hidden, seed)
    loss_fns = make_loss_fns(policy, n, seed) if method == "fleet_merge_data" else None
    base = peak_rss_mb()
    start = time.perf_counter()
    result = run_merge(method, spec, models, loss_fns)
    seconds = time.perf_counter() - start
    return {
        "seconds": seconds,
        "peak_rss_mb": peak_rss_mb(),
        "base_rss_mb": base,
        "info": summarise_info(method, result.info),
        "code": code_version(),
    }


def verdict(seconds: float | None, target: float | None) -> str:
    """``PASS``/``FAIL`` against a target in seconds; ``-`` where there is none."""
    if target is None:
        return "-"
    if seconds is None:
        return "FAIL (no result)"
    return "PASS" if seconds < target else "FAIL"


def run_worker(method: str, n: int, hidden: int, threads: int, timeout: float) -> dict[str, Any]:
    """:func:`worker` in a fresh subprocess (so its peak RSS is its own); ``{"error": ...}`` on failure."""
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", method, str(n), str(hidden)]
    command += ["--threads", str(threads)]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout, check=False)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    lines = [line for line in done.stdout.splitlines() if line.startswith(RESULT_MARK)]
    if done.returncode != 0 or not lines:
        return {"error": f"worker exited {done.returncode}: {done.stderr.strip()[-500:]}"}
    row: dict[str, Any] = json.loads(lines[-1][len(RESULT_MARK) :])
    return row


def measure(method: str, n: int, hidden: int, options: GridOptions) -> Measurement:
    """Best of up to ``options.repeats`` fresh-process runs, repeating only while they stay cheap.

    A run is repeated while the runs so far took less than ``options.repeat_budget`` seconds in
    total, so cheap merges get the minimum of several runs (robust to other jobs on the machine)
    and expensive ones run once. Memory is the largest peak RSS seen.
    """
    target = TARGETS.get((method, n, hidden))
    runs: list[dict[str, Any]] = []
    while len(runs) < options.repeats:
        run = run_worker(method, n, hidden, options.threads, options.timeout)
        if "error" in run:
            return Measurement(
                method, n, hidden, None, None, None, target, verdict(None, target), {}, [], run["error"]
            )
        runs.append(run)
        if sum(r["seconds"] for r in runs) >= options.repeat_budget:
            break
    seconds = [r["seconds"] for r in runs]
    best = min(seconds)
    return Measurement(
        method,
        n,
        hidden,
        best,
        max(r["peak_rss_mb"] for r in runs),
        max(r["base_rss_mb"] for r in runs),
        target,
        verdict(best, target),
        runs[int(np.argmin(seconds))]["info"],
        seconds,
        ",".join(sorted({r["code"] for r in runs})),
    )


def merge_grid(options: GridOptions) -> list[Measurement]:
    """Every (method, N, H) of ``options``, printing each row as it finishes."""
    rows = []
    print(format_merge_header())
    for hidden in options.hs:
        for n in options.ns:
            for method in options.methods:
                row = measure(method, n, hidden, options)
                print(format_merge_row(row), flush=True)
                rows.append(row)
    return rows


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


MERGE_COLUMNS = (
    "method",
    "N",
    "H",
    "seconds",
    "runs",
    "target",
    "verdict",
    "peak RSS MiB",
    "base RSS MiB",
    "notes",
)


def format_merge_header() -> str:
    """Markdown table header of the merge table."""
    return "| " + " | ".join(MERGE_COLUMNS) + " |\n|" + "---|" * len(MERGE_COLUMNS)


def format_merge_row(row: Measurement) -> str:
    """One markdown table row."""
    target = "-" if row.target_s is None else f"< {row.target_s:g} s"
    notes = row.error or ", ".join(f"{k}={_short(v)}" for k, v in row.info.items())
    cells = (
        row.method,
        str(row.n),
        str(row.hidden),
        _fmt(row.seconds, ".3f"),
        str(len(row.runs_s)),
        target,
        row.verdict,
        _fmt(row.peak_rss_mb, ".0f"),
        _fmt(row.base_rss_mb, ".0f"),
        notes,
    )
    return "| " + " | ".join(cells) + " |"


def _short(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


# --------------------------------------------------------------------------- part 2: rebasin


REBASIN_RUNNER = textwrap.dedent(
    """
    # Runs inside the throwaway rebasin virtualenv: permute model b towards model a with rebasin.
    import json, sys, time
    import torch
    from torch import nn
    from safetensors.torch import load_file, save_file
    import rebasin
    from importlib.metadata import version

    job = json.loads(sys.argv[1])
    torch.set_num_threads(job["threads"])
    torch.manual_seed(job["seed"])  # rebasin visits permutations in torch.randperm order

    def mlp(dims):
        layers = []
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            layers.append(nn.Linear(a, b))
            if i < len(dims) - 2:
                layers.append(nn.ReLU())
        return nn.Sequential(*layers)

    model_a, model_b = mlp(job["dims"]), mlp(job["dims"])
    model_a.load_state_dict(load_file(job["a"]))
    model_b.load_state_dict(load_file(job["b"]))
    inputs = torch.randn(8, job["dims"][0])
    start = time.perf_counter()
    pcd = rebasin.PermutationCoordinateDescent(model_a, model_b, inputs)
    traced = time.perf_counter()
    pcd.calculate_permutations(max_iterations=job["max_iter"])
    pcd.apply_permutations()
    done = time.perf_counter()
    save_file({k: v.contiguous() for k, v in model_b.state_dict().items()}, job["out"])
    print("RESULT_JSON " + json.dumps({
        "version": version("rebasin"), "torch": torch.__version__,
        "trace_seconds": traced - start, "match_seconds": done - traced, "seconds": done - start,
    }))
    """
)


def cache_dir() -> Path:
    """Where the throwaway rebasin virtualenv lives (outside the repository and the project venv)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "fleetmerge-bench"


def ensure_rebasin_venv(root: Path) -> Path:
    """Create (once) a virtualenv with ``rebasin==0.0.47`` and return its python; raise with pip's output."""
    venv = root / f"rebasin-{REBASIN_VERSION}"
    python = venv / "bin" / "python"
    marker = venv / ".installed"
    if marker.exists() and python.exists():
        return python
    steps = [
        [sys.executable, "-m", "venv", "--clear", str(venv)],
        [
            str(python),
            "-m",
            "pip",
            "install",
            "--quiet",
            TORCH_PIN,
            f"rebasin=={REBASIN_VERSION}",
            "safetensors",
        ],
    ]
    for step in steps:
        done = subprocess.run(step, capture_output=True, text=True, timeout=1800, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"`{' '.join(step)}` exited {done.returncode}:\n{done.stderr.strip()[-2000:]}")
    marker.write_text(REBASIN_VERSION)
    return python


def make_mlp(dims: Sequence[int], seed: int) -> nn.Sequential:
    """``Linear → ReLU → … → Linear`` with the given widths, initialised from ``seed``."""
    torch.manual_seed(seed)
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=False)):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def recover_perms(
    spec: PermutationSpec, original: dict[str, torch.Tensor], permuted: dict[str, torch.Tensor]
) -> tuple[dict[str, torch.Tensor], float]:
    """The permutations that turn ``original`` into ``permuted``, and the largest mismatch left.

    For each permutation, the rows of every tensor it permutes on axis 0 are sorted along their other
    axes (which makes them independent of the other permutations) and matched by linear assignment.
    """
    perms = {}
    for name in spec.sizes:
        rows_new, rows_old = [], []
        for key, axis in spec.perm_to_axes[name]:
            if axis == 0:
                rows_new.append(permuted[key].double().reshape(spec.sizes[name], -1).sort(dim=1).values)
                rows_old.append(original[key].double().reshape(spec.sizes[name], -1).sort(dim=1).values)
        cost = torch.cdist(torch.cat(rows_new, dim=1), torch.cat(rows_old, dim=1))
        _, cols = linear_sum_assignment(cost.numpy())
        perms[name] = torch.from_numpy(cols).long()
    rebuilt = apply_permutation(spec, perms, original)
    mismatch = max(float((rebuilt[k] - permuted[k]).abs().max()) for k in permuted)
    return perms, mismatch


def run_rebasin(
    python: Path, a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], workdir: Path, threads: int
) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Run rebasin in its virtualenv on ``a`` (target) and ``b``; its timings and permuted ``b``."""
    from safetensors.torch import load_file, save_file

    paths = {name: workdir / f"{name}.safetensors" for name in ("a", "b", "out")}
    save_file(a, str(paths["a"]))
    save_file(b, str(paths["b"]))
    runner = workdir / "rebasin_runner.py"
    runner.write_text(REBASIN_RUNNER)
    job: dict[str, Any] = {name: str(path) for name, path in paths.items()}
    job.update(dims=list(MLP_DIMS), threads=threads, seed=0, max_iter=100)
    done = subprocess.run(
        [str(python), str(runner), json.dumps(job)], capture_output=True, text=True, timeout=1800, check=False
    )
    lines = [line for line in done.stdout.splitlines() if line.startswith(RESULT_MARK)]
    if done.returncode != 0 or not lines:
        raise RuntimeError(f"rebasin runner exited {done.returncode}:\n{done.stderr.strip()[-2000:]}")
    return json.loads(lines[-1][len(RESULT_MARK) :]), load_file(str(paths["out"]))


def ours_on_mlp(
    spec: PermutationSpec, a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], runs: int
) -> dict[str, Any]:
    """Our ``weight_matching`` of ``b`` to ``a``: the best of ``runs`` wall times, and the objective."""
    seconds = []
    for _ in range(runs):
        start = time.perf_counter()
        perms = weight_matching(spec, a, b)
        seconds.append(time.perf_counter() - start)
    return {"seconds": min(seconds), "runs_s": seconds, "objective": matching_objective(spec, a, b, perms)}


def rebasin_on_mlp(
    spec: PermutationSpec, a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], runs: int, threads: int
) -> dict[str, Any]:
    """rebasin's result on the same pair (best of ``runs`` subprocesses), scored with our objective.

    On any failure (install, import, run, recovering its permutations) returns ``{"error": ...}``.
    """
    try:
        python = ensure_rebasin_venv(cache_dir())
        with tempfile.TemporaryDirectory(prefix="fleetmerge-rebasin-") as tmp:
            attempts = [run_rebasin(python, a, b, Path(tmp), threads) for _ in range(runs)]
        timings, permuted = min(attempts, key=lambda attempt: attempt[0]["seconds"])
        perms, mismatch = recover_perms(spec, b, permuted)
    except Exception as exc:  # report and continue: the comparison must not sink the benchmark
        return {"error": f"{type(exc).__name__}: {exc}"}
    return {
        **timings,
        "runs_s": [attempt[0]["seconds"] for attempt in attempts],
        "objective": matching_objective(spec, a, b, perms),
        "objective_of_output": matching_objective(
            spec, a, permuted, {n: torch.arange(s) for n, s in spec.sizes.items()}
        ),
        "max_abs_mismatch": mismatch,
    }


def compare_rebasin(threads: int, runs: int = 2) -> dict[str, Any]:
    """Part 2: rebasin 0.0.47 vs our weight_matching on a 784→512→512→10 MLP, two independent inits.

    Both are timed ``runs`` times with ``threads`` threads; the best time of each is compared.
    """
    torch.set_num_threads(threads)
    model_a, model_b = make_mlp(MLP_DIMS, seed=0), make_mlp(MLP_DIMS, seed=1)
    spec = spec_for(model_a)
    a = {k: v.detach().clone() for k, v in model_a.state_dict().items()}
    b = {k: v.detach().clone() for k, v in model_b.state_dict().items()}
    identity = {n: torch.arange(s) for n, s in spec.sizes.items()}
    return {
        "dims": list(MLP_DIMS),
        "identity_objective": matching_objective(spec, a, b, identity),
        "ours": ours_on_mlp(spec, a, b, runs),
        "rebasin": rebasin_on_mlp(spec, a, b, runs, threads),
    }


def _last_line(text: str) -> str:
    lines = [line for line in text.splitlines() if line.strip()]
    return lines[-1].replace("|", "/") if lines else text


def format_rebasin(result: dict[str, Any]) -> str:
    """The comparison as a markdown table, with the issue-2 targets (objective ≥ rebasin's, faster)."""
    ours, theirs = result["ours"], result["rebasin"]
    lines = [
        f"MLP {'→'.join(map(str, result['dims']))}, two independent inits; "
        f"objective without alignment: {result['identity_objective']:.4f}",
        "",
        "| method | objective | seconds | notes |",
        "|---|---|---|---|",
        f"| fleetmerge weight_matching | {ours['objective']:.4f} | {ours['seconds']:.3f} | "
        "greedy start, coordinate descent keeping exact improvements |",
    ]
    if "error" in theirs:
        lines.append(f"| rebasin {REBASIN_VERSION} | - | - | FAILED: {_last_line(theirs['error'])} |")
        return "\n".join([*lines, "", "rebasin failed:", theirs["error"]])
    lines.append(
        f"| rebasin {theirs['version']} | {theirs['objective']:.4f} | {theirs['seconds']:.3f} | "
        f"trace {theirs['trace_seconds']:.3f} s + matching {theirs['match_seconds']:.3f} s; "
        f"output reproduced by recovered perms to {theirs['max_abs_mismatch']:.1e} |"
    )
    higher = "PASS" if ours["objective"] >= theirs["objective"] - 1e-9 * abs(theirs["objective"]) else "FAIL"
    faster = "PASS" if ours["seconds"] < theirs["seconds"] else "FAIL"
    lines += ["", f"target: objective at least rebasin's: {higher}; faster than rebasin: {faster}"]
    return "\n".join(lines)


# --------------------------------------------------------------------------- output


def code_note(env: dict[str, Any], rows: Sequence[Measurement]) -> str:
    """Which library code the rows ran, warning when ``merge``/``symmetry`` changed during the run."""
    versions = {env["code"], *(c for r in rows for c in r.code.split(",") if c)}
    hashes = sorted({_code_hash(v) for v in versions})
    note = (
        f"Code: `fleetmerge.merge` + `fleetmerge.symmetry` sources {', '.join(hashes)}, "
        f"first seen {env['code']}; fleet_merge alignment defaults `{env['align_config']}`."
    )
    if len(hashes) > 1:
        note += (
            " WARNING: those sources changed during the run; each row's `code` in the JSON says which ran."
        )
    return note


def write_markdown(
    path: Path,
    env: dict[str, Any],
    rows: Sequence[Measurement],
    rebasin: dict[str, Any] | None,
    argv: Sequence[str],
) -> None:
    """The results page (``docs/results/merge_speed.md``), generated, never edited by hand."""
    parts = [
        "# Merge speed (generated)",
        "",
        f"Generated by `python perf/merge_speed.py {' '.join(argv)}` — do not edit by hand.",
        "",
        f"torch {env['torch']}, {env['threads']} threads on {env['cores']} cores, CPU: {env['cpu']}, "
        f"Python {env['python']}, {env['date']}; load average (1/5/15 min) {env['load_average_start']} "
        f"at the start, {env.get('load_average_end', '?')} at the end.",
        "",
        code_note(env, rows),
        "",
        "Provisional: measured on a machine whose 2 cores were shared with other jobs, so wall times are "
        "noisy (upper bounds more than typical values; a load average above the core count means the "
        "merges were competing for the CPU). `seconds` is the best of `runs` fresh-process runs (cheap "
        "rows are repeated, expensive ones run once). Memory is the peak RSS of a fresh subprocess per "
        "run; `base` is the peak before the merge (interpreter, torch, the N input models).",
        "",
        format_merge_header(),
        *[format_merge_row(r) for r in rows],
    ]
    if rebasin is not None:
        parts += ["", "## rebasin vs weight_matching", "", format_rebasin(rebasin)]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(parts) + "\n")


def write_json(
    path: Path, env: dict[str, Any], rows: Sequence[Measurement], rebasin: dict[str, Any] | None
) -> None:
    """Every figure, machine-readable."""
    payload = {"environment": env, "merge": [asdict(r) for r in rows], "rebasin_comparison": rebasin}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2) + "\n")


def profile(method: str, n: int, hidden: int, threads: int, top: int = 25) -> None:
    """Print the ``top`` functions by cumulative and by own time of one merge, in this process."""
    torch.set_num_threads(threads)
    policy, spec, models = make_fleet(n, hidden)
    loss_fns = make_loss_fns(policy, n) if method == "fleet_merge_data" else None
    profiler = cProfile.Profile()
    start = time.perf_counter()
    profiler.runcall(run_merge, method, spec, models, loss_fns)
    print(f"{method} N={n} H={hidden} threads={threads}: {time.perf_counter() - start:.2f} s (profiled)")
    stats = pstats.Stats(profiler)
    stats.sort_stats("cumulative").print_stats(top)
    stats.sort_stats("tottime").print_stats(top)


def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help=f"smoke test: N in {QUICK_NS}, H in {QUICK_HS}")
    parser.add_argument("--ns", type=int, nargs="+", help=f"fleet sizes (default {FULL_NS})")
    parser.add_argument("--hs", type=int, nargs="+", help=f"LSTM hidden sizes (default {FULL_HS})")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument("--threads", type=int, default=usable_cores(), help="torch threads (default: cores)")
    parser.add_argument("--repeats", type=int, default=3, help="fresh-process runs per cheap row, best kept")
    parser.add_argument(
        "--repeat-budget", type=float, default=20.0, help="repeat while runs total < this (s)"
    )
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds one run may take")
    parser.add_argument("--skip-rebasin", action="store_true", help="leave out the rebasin comparison")
    parser.add_argument("--json", type=Path, help="write every figure to this JSON file")
    parser.add_argument("--write-md", type=Path, help="write the markdown results page here")
    parser.add_argument("--worker", nargs=3, metavar=("METHOD", "N", "H"), help=argparse.SUPPRESS)
    parser.add_argument("--profile", nargs=3, metavar=("METHOD", "N", "H"), help="cProfile one merge")
    return parser.parse_args(argv)


def grid_options(args: argparse.Namespace) -> GridOptions:
    """The grid the flags ask for: ``--quick``'s subset, or the full grid, narrowed by ``--ns``/``--hs``."""
    ns, hs = (QUICK_NS, QUICK_HS) if args.quick else (FULL_NS, FULL_HS)
    return GridOptions(
        ns=tuple(args.ns or ns),
        hs=tuple(args.hs or hs),
        methods=tuple(args.methods),
        threads=args.threads,
        timeout=args.timeout,
        repeats=max(1, args.repeats),
        repeat_budget=args.repeat_budget,
    )


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    if args.worker:
        method, n, hidden = args.worker
        print(RESULT_MARK + json.dumps(worker(method, int(n), int(hidden), args.threads)))
        return
    if args.profile:
        method, n, hidden = args.profile
        profile(method, int(n), int(hidden), args.threads)
        return
    options = grid_options(args)
    env = environment(options.threads)
    print(f"torch {env['torch']} | {env['threads']} threads / {env['cores']} cores | {env['cpu']}")
    print(f"load average {env['load_average_start']}")
    rows = merge_grid(options)
    rebasin = None
    if not args.skip_rebasin:
        print("\nrebasin vs weight_matching (creating the rebasin virtualenv on first use)...", flush=True)
        rebasin = compare_rebasin(options.threads)
        print(format_rebasin(rebasin))
    env["load_average_end"] = load_average()
    print(f"load average at the end {env['load_average_end']}")
    if args.json:
        write_json(args.json, env, rows, rebasin)
    if args.write_md:
        write_markdown(args.write_md, env, rows, rebasin, argv)


if __name__ == "__main__":
    main()
