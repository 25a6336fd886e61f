"""The wrench's half of issue 32's bytes page (``scripts/bytes.py page --wrench``): its scores, the
bytes the rounds recorded, the paired difference and the target, read from run directories."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from script_module import load_script


@pytest.fixture(scope="module")
def bytes_script() -> Any:
    return load_script("scripts/bytes.py", "bytes_script")


def _run_dir(
    root: Path,
    name: str,
    codec: str,
    scores: list[float],
    per_round: int,
    schedule: tuple[int, int] = (10, 120),
) -> Path:
    """A finished run's files, as ``fleetmerge run`` writes them (only the keys the page reads): the
    wrench's schedule unless told, MT10's grid (2 000 x 1) with joint training."""
    out = root / name
    out.mkdir()
    seeds = list(range(len(scores)))
    config = {"compress": {"codec": codec, "topk": 0.01}, "rounds": schedule[0], "local_steps": schedule[1],
              "seeds": seeds, "start": "shared", "options": {"episodes": 160, "points": 256}}  # fmt: skip
    (out / "config.json").write_text(json.dumps({"config": config}))
    methods: dict[str, Any] = {"fedavg": {"per_seed": scores}}
    if schedule != (10, 120):
        methods["joint"] = {"per_seed": [0.9] * len(scores), "comm_bytes": 2_600_000}
    summary = {"methods": methods, "pooling_bytes": 100_000_000}
    (out / "summary.json").write_text(json.dumps(summary))
    rows = [{"method": "fedavg", "seed": s, "round": r, "comm/bytes_up": per_round, "comm/bytes_down": per_round}
            for s in seeds for r in range(10)]  # fmt: skip
    (out / "metrics.jsonl").write_text("".join(json.dumps(row) + "\n" for row in rows))
    return out


def test_the_wrench_page_pairs_the_codecs_and_reads_the_target(bytes_script: Any, tmp_path: Path) -> None:
    none = _run_dir(tmp_path, "none", "none", [0.6, 0.7, 0.5, 0.5, 0.2], 2_000_000)
    int8 = _run_dir(tmp_path, "int8", "int8", [0.8, 0.8, 0.7, 0.7, 0.7], 500_000)
    out = tmp_path / "page.md"
    assert bytes_script.main(["page", "--out", str(out), "--wrench", str(none), str(int8)]) == 0
    text = out.read_text()
    # 10 rounds x 2 MB each way: 40 MB a seed, 2.5 x fewer than the 100 MB of pooled data
    assert "| none | 0.500 ± 0.187 |" in text and "| 20.0 MB | 20.0 MB | 40.0 MB | 2.5 × | – | no |" in text
    # int8: mean 0.74 >= 0.73 at 10 MB < 100 MB; paired difference +0.24
    assert "| int8 | 0.740 ± 0.055 |" in text and "| 10.0 MB | 10.0 × | +0.240 [" in text
    assert "**Met** by `int8`." in text and "Fewer bytes than pooling: `none`, `int8`." in text
    assert (tmp_path / "page" / "frontier-wrench.png").stat().st_size > 0


def test_the_wrench_page_refuses_a_compressed_run_first(bytes_script: Any, tmp_path: Path) -> None:
    none = _run_dir(tmp_path, "none", "none", [0.6, 0.7], 2_000_000)
    int8 = _run_dir(tmp_path, "int8", "int8", [0.8, 0.8], 500_000)
    with pytest.raises(SystemExit, match="the uncompressed run comes first; int8 is int8"):
        bytes_script.main(["page", "--out", str(tmp_path / "p.md"), "--wrench", str(int8), str(none)])
    with pytest.raises(SystemExit, match="two runs have the same codec"):
        bytes_script.main(["page", "--out", str(tmp_path / "p.md"), "--wrench", str(none), str(none)])
    with pytest.raises(SystemExit, match="give the MT10 runs"):
        bytes_script.main(["page", "--out", str(tmp_path / "p.md")])


def test_the_wrench_page_says_the_score_limits_when_every_run_is_lean(
    bytes_script: Any, tmp_path: Path
) -> None:
    none = _run_dir(tmp_path, "none", "none", [0.6, 0.7, 0.5, 0.5, 0.2], 2_000_000)
    int8 = _run_dir(tmp_path, "int8", "int8", [0.6, 0.7, 0.5, 0.4, 0.3], 500_000)
    out = tmp_path / "page.md"
    assert bytes_script.main(["page", "--out", str(out), "--wrench", str(none), str(int8)]) == 0
    text = out.read_text()
    assert "**Not met**: no run does both. What limits it is the score, not the bytes" in text
    assert "the uncompressed run's mean, 0.500 (95 % t interval [0.268, 0.732]), is below 0.73." in text
    assert "At ≥ 0.73: no run." in text


def test_with_mt10s_runs_the_wrench_is_a_second_section_of_one_page(
    bytes_script: Any, tmp_path: Path
) -> None:
    mt10 = _run_dir(tmp_path, "bytes-mt10-none", "none", [0.8, 0.85, 0.9], 1_000_000, schedule=(2000, 1))
    none = _run_dir(tmp_path, "none", "none", [0.6, 0.7, 0.5], 2_000_000)
    out = tmp_path / "bytes.md"
    assert bytes_script.main(["page", "--out", str(out), str(mt10), "--wrench", str(none)]) == 0
    text = out.read_text()
    assert text.startswith("# Fewer bytes per skill: compressed rounds on MT10 (issue 32)")
    assert "Joint training on the pooled data (the uncompressed run's): **0.900**" in text
    assert "\n## The wrench over five tools\n" in text and "| none | 0.600 ± 0.100 |" in text
    assert (tmp_path / "bytes" / "frontier.png").exists() and (
        tmp_path / "bytes" / "frontier-wrench.png"
    ).exists()
