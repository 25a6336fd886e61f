"""Issue 29, item 6: ``--log wandb`` writes a run's records as offline Weights & Biases runs.

The files are read back here as ``wandb sync`` would read them: the run file's record log (a
``:W&B`` header, then 32 KiB blocks of length-prefixed chunks, each record a protobuf ``Record``).
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import pytest

from fleetmerge.cli.main import main

BLOCK, HEADER = 32768, 7


def _records(path: Path) -> list[Any]:
    """The protobuf records of one offline run file."""
    from wandb.proto import wandb_internal_pb2

    data = path.read_bytes()
    assert data[:4] == b":W&B", f"{path} is not a W&B run file"
    pos, chunks, pending = HEADER, [], b""
    while pos + HEADER <= len(data):
        left = BLOCK - pos % BLOCK
        if left < HEADER:  # a block's tail too short for a chunk header is padding
            pos += left
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + HEADER])
        chunk, pos = data[pos + HEADER : pos + HEADER + length], pos + HEADER + length
        if kind == 1:  # a whole record
            chunks.append(chunk)
        elif kind in (2, 3):  # the first or a middle part
            pending += chunk
        elif kind == 4:  # the last part
            chunks.append(pending + chunk)
            pending = b""
    out = []
    for chunk in chunks:
        record = wandb_internal_pb2.Record()
        record.ParseFromString(chunk)
        out.append(record)
    return out


def _key(item: Any) -> str:
    return str(item.key or "/".join(item.nested_key))


def test_a_run_logs_its_records_for_wandb_offline(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("wandb")
    out = tmp_path / "run"
    assert main(["run", "--benchmark", "digits", "--preset", "smoke", "--methods", "local,fedavg", "--seeds", "0,1",
                 "--rounds", "2", "--eval-every", "1", "--jobs", "1", "--cache", str(tmp_path / "c"),
                 "--out", str(out), "--log", "wandb"]) == 0  # fmt: skip
    assert "wandb sync" in capsys.readouterr().out
    runs = sorted((out / "wandb" / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(runs) == 2  # one W&B run per seed
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    summary = json.loads((out / "summary.json").read_text())
    for path in runs:
        records = _records(path)
        (run,) = [r.run for r in records if r.WhichOneof("record_type") == "run"]
        assert run.run_group == "run"
        seed = int(run.display_name.rsplit("seed_", 1)[1])
        history = {}
        for r in records:
            if r.WhichOneof("record_type") == "history":
                items = {_key(i): json.loads(i.value_json) for i in r.history.item}
                history[items["_step"]] = items
        for row in (r for r in rows if r["seed"] == seed):
            logged = history[row["round"] + 1]["fedavg/eval/score_mean"]
            assert logged == pytest.approx(row["eval/score_mean"], rel=1e-9)
        finals = {
            _key(i): json.loads(i.value_json)
            for r in records
            if r.WhichOneof("record_type") == "summary"
            for i in r.summary.update
        }
        per_seed = dict(zip(summary["seeds"], summary["methods"]["local"]["per_seed"], strict=True))
        assert finals["final/local/score_mean"] == pytest.approx(per_seed[seed])
