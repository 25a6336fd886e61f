"""Compressed updates and broadcasts (``--compress``): exact decoding, error feedback, the fleet's
rounds under every codec, and a resume that keeps the robots' residuals."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file

from faults import Interrupt, crash_at
from fleetmerge.benchmarks.presets import resolve_config
from fleetmerge.benchmarks.registry import make_benchmark
from fleetmerge.cli.main import build_parser, config_from_args
from fleetmerge.comm.channel import Channel, applied, difference
from fleetmerge.comm.codec import MalformedPayload, decode, encode, payload_bytes, roundtrip
from fleetmerge.comm.settings import Compression
from fleetmerge.fleet.config import FleetConfig
from fleetmerge.fleet.robot import Update
from fleetmerge.runs.run import run_fleet
from small_cores import gram_updates
from tiny import TINY_FLEET

CODECS = [
    Compression("fp16"),
    Compression("int8", block=16),
    Compression("int4", block=16),
    Compression("topk", topk=0.2),
]


def _model(seed: int, scale: float = 1.0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "w": scale * torch.randn(7, 5, generator=g),
        "b": scale * torch.randn(33, generator=g),
        "steps": torch.tensor(seed, dtype=torch.int64),
    }


@pytest.mark.parametrize("compression", CODECS, ids=lambda c: c.label)
def test_every_codec_decodes_the_same_tensors_every_time_and_keeps_shapes_and_counters(
    compression: Compression,
) -> None:
    delta = _model(0)
    payload, sent = roundtrip(delta, compression)
    again = decode({k: v.clone() for k, v in payload.items()}, compression, delta)
    for k in delta:
        assert sent[k].shape == delta[k].shape and torch.equal(sent[k], again[k])
    assert torch.equal(sent["steps"], delta["steps"])  # non-float entries travel as they are
    raw = sum(v.numel() * v.element_size() for v in delta.values())
    assert payload_bytes(payload) < raw


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from(["int8", "int4"]), st.integers(1, 40), st.floats(1e-4, 1e4))
def test_quantised_entries_lie_within_half_a_step_of_the_delta(
    seed: int, codec: str, block: int, scale: float
) -> None:
    compression = Compression(codec, block=block)
    delta = _model(seed, scale)
    payload, sent = roundtrip(delta, compression)
    levels = 127 if codec == "int8" else 7
    for k in ("w", "b"):
        flat = delta[k].reshape(-1)
        step = payload[f"{k}|s"].repeat_interleave(block)[: flat.numel()]
        assert torch.all((sent[k].reshape(-1) - flat).abs() <= step / 2 * (1 + 1e-5) + 1e-30)
        assert torch.allclose(step * levels, torch.nn.functional.pad(flat.abs(), (0, (-flat.numel()) % block))
                              .reshape(-1, block).amax(1).repeat_interleave(block)[: flat.numel()])  # fmt: skip


def test_values_on_the_grid_and_in_half_precision_come_back_exactly() -> None:
    grid = {"w": torch.tensor([-127.0, -3.0, 0.0, 5.0, 127.0]) * 0.25}
    _, sent = roundtrip(grid, Compression("int8", block=5))
    assert torch.equal(sent["w"], grid["w"])
    _, sent = roundtrip(grid, Compression("int4", block=5))  # max 31.75 / 7: not on the 4-bit grid
    assert not torch.equal(sent["w"], grid["w"])
    halves = {"w": torch.tensor([0.5, -1.25, 1024.0])}
    assert torch.equal(roundtrip(halves, Compression("fp16"))[1]["w"], halves["w"])


def test_topk_sends_the_largest_entries_and_zero_elsewhere() -> None:
    delta = {"w": torch.tensor([0.1, -5.0, 0.2, 3.0, -0.05, 0.0, 1.0, 0.3, -0.4, 0.01])}
    payload, sent = roundtrip(delta, Compression("topk", topk=0.3))
    assert payload["w|i"].tolist() == [1, 3, 6]
    assert sent["w"].tolist() == pytest.approx([0, -5.0, 0, 3.0, 0, 0, 1.0, 0, 0, 0])


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda p: p.pop("w|q"), "'w|q' is missing"),
        (
            lambda p: p.update({"x|q": torch.zeros(1, dtype=torch.int8)}),
            r"entries \['x\|q'\] are not in the model",
        ),
        (lambda p: p.update({"w|q": p["w|q"].to(torch.int16)}), "entry 'w': codes torch.int16"),
        (lambda p: p.update({"w|s": p["w|s"][:1]}), "entry 'w': scales"),
    ],
)
def test_a_malformed_payload_is_refused_naming_the_entry(change, match) -> None:  # type: ignore[no-untyped-def]
    compression = Compression("int8", block=4)
    payload = encode(_model(1), compression)
    change(payload)
    with pytest.raises(MalformedPayload, match=match):
        decode(payload, compression, _model(1))


def test_a_topk_index_outside_the_entry_is_refused() -> None:
    compression = Compression("topk", topk=0.5)
    payload = encode(_model(1), compression)
    payload["b|i"] = payload["b|i"] + 1000
    with pytest.raises(MalformedPayload, match="an index lies outside the entry"):
        decode(payload, compression, _model(1))


def _quadratic(
    compression: Compression | None, rounds: int, fraction_seed: int | None = None
) -> dict[str, torch.Tensor]:
    """FedAvg over 4 robots, each one gradient step a round on 0.5 |w - w*_i|^2 with a step that
    decays as 1 / r (so that the uncompressed rounds converge to the mean optimum), through a channel."""
    optima = [_model(10 + i, 3.0) for i in range(4)]
    theta = {k: torch.zeros_like(v) for k, v in optima[0].items() if v.is_floating_point()}
    channel = Channel(compression or Compression(), param_bytes=1)
    g = torch.Generator().manual_seed(fraction_seed or 0)
    for r in range(rounds):
        chosen = (
            sorted(torch.randperm(4, generator=g)[:2].tolist()) if fraction_seed is not None else [0, 1, 2, 3]
        )
        b = channel.down(r, theta, chosen)[0] if compression else theta
        lr = 0.5 / (1 + r / 5)
        updates = [Update(i, {k: b[k] - lr * (b[k] - optima[i][k]) for k in b}, 1) for i in chosen]
        if compression:
            updates = channel.up(updates, b)[0]
        mean = {k: torch.stack([u.params[k] for u in updates]).mean(0) for k in b}
        theta = applied(theta, difference(mean, b))  # the merge's move from the broadcast, onto theta
    return theta


@pytest.mark.parametrize("compression", CODECS, ids=lambda c: c.label)
def test_with_error_feedback_every_codec_reaches_the_uncompressed_result_on_a_quadratic(
    compression: Compression,
) -> None:
    def gap(c: Compression | None) -> float:
        out = _quadratic(c, 400)
        return max(float((out[k] - plain[k]).abs().max()) for k in plain)

    plain = _quadratic(None, 400)  # the optima lie ~3 apart; the gap shrinks as the step decays
    with_feedback = gap(compression)
    assert with_feedback < 0.05
    if compression.codec != "fp16":  # without feedback the robots' losses stay lost: it stalls short
        assert gap(replace(compression, feedback=False)) > 20 * with_feedback


def test_a_robot_that_missed_a_round_gets_the_whole_broadcast_and_the_others_the_delta() -> None:
    compression = Compression("int8", block=8)
    channel = Channel(compression, param_bytes=10_000)
    model = _model(0)
    _, first = channel.down(0, model, [0, 1])
    assert first == 2 * 10_000  # nothing held yet: the float32 model
    model = {k: v + 0.1 if v.is_floating_point() else v for k, v in model.items()}
    _, one = channel.down(1, model, [0])
    assert one < 10_000
    held, both = channel.down(2, model, [0, 1])
    assert (
        both == payload_bytes(encode(difference(model, model), compression)) + 10_000
    )  # robot 1 missed round 1
    assert channel.synced == {0: 2, 1: 2}
    again = Channel(compression, param_bytes=10_000)
    again.load(*channel.state())
    assert again.round == 2 and again.synced == channel.synced and again.broadcast is not None
    assert all(torch.equal(again.broadcast[k], held[k]) for k in held)


TINY = {
    **TINY_FLEET,
    "rounds": 3,
    "local_steps": 2,
    "methods": ("fedavg", "fleet_merge"),
    "round_align_steps": 3,
}


def _final(run: Path, method: str) -> dict[str, torch.Tensor]:
    return load_file(str(run / "state" / "seed_0" / method / "round_0002.safetensors"))


def test_a_compressed_run_sends_fewer_bytes_and_an_interrupted_one_resumes_with_its_residuals(
    tmp_path: Path,
) -> None:
    cache = tmp_path / "cache"
    plain_cfg = resolve_config("digits", "smoke", TINY)
    config = resolve_config("digits", "smoke", {**TINY, "compress": Compression("int8")})
    plain = run_fleet(plain_cfg, make_benchmark(plain_cfg), tmp_path / "plain", cache_dir=cache)
    straight = run_fleet(config, make_benchmark(config), tmp_path / "a", cache_dir=cache)
    for method in ("fedavg", "fleet_merge"):
        ratio = straight["methods"][method]["comm_bytes"] / plain["methods"][method]["comm_bytes"]
        assert 0.25 < ratio < 0.55, ratio  # round 0's broadcast is float32, the rest about 1/4
        a, p = _final(tmp_path / "a", method), _final(tmp_path / "plain", method)
        assert any(not torch.equal(a[k], p[k]) for k in a)
    with pytest.raises(Interrupt):
        run_fleet(
            config, make_benchmark(config), tmp_path / "b", cache_dir=cache, update_hook=crash_at("fedavg", 2)
        )
    assert (tmp_path / "b" / "state" / "seed_0" / "fedavg" / "channel_0001.safetensors").exists()
    resumed = run_fleet(config, make_benchmark(config), tmp_path / "b", cache_dir=cache, resume=True)
    for method in ("fedavg", "fleet_merge"):
        a, b = _final(tmp_path / "a", method), _final(tmp_path / "b", method)
        assert all(torch.equal(a[k], b[k]) for k in a), method
        assert resumed["methods"][method]["comm_bytes"] == straight["methods"][method]["comm_bytes"]
    kept = sorted(p.name for p in (tmp_path / "a" / "state" / "seed_0" / "fedavg").glob("channel_*"))
    assert kept == ["channel_0002.json", "channel_0002.safetensors"]


def test_losing_the_residuals_on_resume_would_change_the_result(tmp_path: Path) -> None:
    """The resume test above can fail: a resume that drops the robots' residuals lands elsewhere."""
    cache = tmp_path / "cache"
    config = resolve_config(
        "digits", "smoke", {**TINY, "methods": ("fedavg",), "compress": Compression("int4")}
    )
    run_fleet(config, make_benchmark(config), tmp_path / "a", cache_dir=cache)
    with pytest.raises(Interrupt):
        run_fleet(
            config, make_benchmark(config), tmp_path / "b", cache_dir=cache, update_hook=crash_at("fedavg", 2)
        )
    from safetensors.torch import save_file

    state = tmp_path / "b" / "state" / "seed_0" / "fedavg" / "channel_0001.safetensors"
    save_file({k: v for k, v in load_file(str(state)).items() if not k.startswith("residual/")}, str(state))
    run_fleet(config, make_benchmark(config), tmp_path / "b", cache_dir=cache, resume=True)
    a, b = _final(tmp_path / "a", "fedavg"), _final(tmp_path / "b", "fedavg")
    assert any(not torch.equal(a[k], b[k]) for k in a)


def test_compression_flags_reach_the_configuration_and_a_setting_without_a_codec_is_refused() -> None:
    parser = build_parser()
    args = parser.parse_args(["run", "--preset", "smoke", "--compress", "topk", "--compress-topk", "0.05",
                              "--no-compress-down"])  # fmt: skip
    config = config_from_args(args)
    assert config.compress == Compression("topk", topk=0.05, down=False)
    assert FleetConfig.from_json(config.to_json()) == config
    assert (
        config_from_args(parser.parse_args(["run", "--preset", "smoke", "--compress", "none"])).compress
        == Compression()
    )
    with pytest.raises(SystemExit, match="add --compress fp16, int8, int4 or topk"):
        config_from_args(parser.parse_args(["run", "--preset", "smoke", "--compress-topk", "0.1"]))
    with pytest.raises(SystemExit, match="--compress-topk must be a fraction"):
        config_from_args(
            parser.parse_args(["run", "--preset", "smoke", "--compress", "topk", "--compress-topk", "2"])
        )
    assert isinstance(args, argparse.Namespace)


def test_a_compressed_round_carries_regmeans_gram_matrices_in_float32_and_the_server_solves_on_them() -> None:
    """Issue 32: RegMean's float64 Gram matrices were more than the int8 updates they travel with
    (digits, docs/results/trained-apart-rounds-shared.md). In a compressed round they go as float32."""
    from fleetmerge.fleet.server import merge_updates
    from fleetmerge.policies import PolicyConfig, RecurrentCore

    core = RecurrentCore(PolicyConfig(3, 2, encoder=(4,), hidden=5))
    anchor, spec = core.state_dict(), core.permutation_spec()
    updates = gram_updates(anchor, torch.Generator().manual_seed(0), 0.01, [10, 10, 10])
    sent, _ = Channel(Compression("int8"), 0).up(updates, anchor)
    assert all(g.dtype == torch.float32 for u in sent for g in u.grams.values())
    assert all(torch.equal(g, updates[0].grams[k].float()) for k, g in sent[0].grams.items())
    merged = merge_updates("regmean", spec, anchor, sent)
    exact = merge_updates(
        "regmean", spec, anchor, [replace(u, params=s.params) for u, s in zip(updates, sent, strict=True)]
    )
    assert merged.accepted == [0, 1, 2] and merged.info["probe_bytes"] * 2 == exact.info["probe_bytes"]
    assert max(float((merged.params[k] - exact.params[k]).abs().max()) for k in anchor) < 1e-5
