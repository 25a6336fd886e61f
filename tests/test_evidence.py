"""Evidence that alignment matters (issue 2, item 5): the experiment of ``examples/barrier_demo.py``.

Two GRUs trained on the digits from different initialisations have a large loss barrier at the
midpoint of the straight line between them; permuting their hidden units first (``weight_matching``,
data-free ``fleet_merge``) removes most of it.

Thresholds were measured, not guessed: ``DemoConfig(epochs=25)`` (embed 32, hidden 64, 1 thread), the
midpoint barrier ``f(½) - (f(0) + f(1))/2`` of the test loss over ten seed pairs (100, 101) … (118, 119),
``fleet_merge`` with ``AlignConfig()`` defaults both before (``init_diag=0.5``) and after (``0.1``) the
default changed:

    seeds       none   weight_matching  fleet_merge 0.5  fleet_merge 0.1   wm/none  fm/none (0.5, 0.1)
    100,101    1.503        0.189           0.184            0.237          0.126    0.122  0.158
    102,103    1.220        0.149           0.133            0.140          0.122    0.109  0.115
    104,105    0.856        0.169           0.143            0.216          0.198    0.168  0.252
    106,107    1.421        0.153           0.147            0.159          0.108    0.104  0.112
    108,109    1.294        0.179           0.135            0.140          0.138    0.105  0.108
    110,111    1.385        0.179           0.250            0.257          0.129    0.181  0.186
    112,113    1.341        0.194           0.141            0.174          0.145    0.105  0.130
    114,115    1.398        0.216           0.242            0.167          0.154    0.173  0.119
    116,117    1.428        0.190           0.137            0.196          0.133    0.096  0.137
    118,119    1.560        0.379           0.250            0.256          0.243    0.160  0.164

so unaligned ≥ 0.856, aligned/unaligned ≤ 0.252 and unaligned − aligned ≥ 0.640 everywhere. The test
runs two of those pairs (the typical (100, 101) and the weakest, (104, 105)) and asserts an unaligned
barrier above 0.5, an aligned one at most half of it, and a gap of at least 0.4. Checked that it can
fail: with ``weight_matching`` patched to return identity permutations (and, separately, ``fleet_merge``
replaced by ``fedavg``, i.e. identity permutations), the aligned barrier equals the unaligned one and
the test fails for both seed pairs.
"""

from __future__ import annotations

from collections.abc import Iterator
from types import ModuleType

import pytest
import torch

from script_module import load_script

SEED_PAIRS = [(100, 101), (104, 105)]
MIN_UNALIGNED = 0.5  # measured minimum 0.856
MAX_RATIO = 0.5  # measured maximum 0.252
MIN_GAP = 0.4  # measured minimum 0.640


def load_demo() -> ModuleType:
    """Import ``examples/barrier_demo.py`` (examples are scripts, not a package)."""
    return load_script("examples/barrier_demo.py", "barrier_demo")


@pytest.fixture(scope="module")
def demo() -> ModuleType:
    return load_demo()


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    """The thresholds were measured with one thread (the demo's setting); restore afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("seeds", SEED_PAIRS)
def test_alignment_lowers_the_midpoint_barrier(demo: ModuleType, seeds: tuple[int, int]) -> None:
    # Prepare
    config = demo.DemoConfig(epochs=25, seeds=seeds)

    # Execute
    results = {r.method: r for r in demo.run_experiment(config)}

    # Assert
    unaligned = results["none"].midpoint_barrier
    assert unaligned > MIN_UNALIGNED, f"no barrier to remove: {unaligned:.3f}"
    for method in ("weight_matching", "fleet_merge"):
        aligned = results[method].midpoint_barrier
        assert aligned <= MAX_RATIO * unaligned, f"{method}: {aligned:.3f} vs unaligned {unaligned:.3f}"
        assert unaligned - aligned >= MIN_GAP, f"{method}: {aligned:.3f} vs unaligned {unaligned:.3f}"


def test_alignment_moves_only_the_path(demo: ModuleType) -> None:
    # Prepare: permuting a model must not change its own loss, only the path between the two
    config = demo.DemoConfig(epochs=2, seeds=(0, 1))

    # Execute
    results = demo.run_experiment(config)

    # Assert
    ends = [(r.curve.values[0], r.curve.values[-1]) for r in results]
    for start, end in ends[1:]:
        assert start == pytest.approx(ends[0][0], abs=1e-5)
        assert end == pytest.approx(ends[0][1], abs=1e-5)
