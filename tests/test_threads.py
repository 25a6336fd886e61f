"""The library's merges and fleet runs keep to fleetmerge's thread count and give the caller's back."""

from __future__ import annotations

import pytest
import torch

from fleetmerge.merge import AlignConfig, fedavg, fleet_merge, git_rebasin
from fleetmerge.policies import PolicyConfig, RecurrentCore
from fleetmerge.threads import cpu_threads, get_threads, set_threads


@pytest.fixture
def two_threads() -> object:
    before, chosen = torch.get_num_threads(), get_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)
    set_threads(chosen)


def test_a_merge_runs_on_one_thread_and_restores_the_callers_count(
    two_threads: object, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: list[int] = []
    import fleetmerge.merge.average as average

    original = average.weighted_average

    def spy(*args: object, **kwargs: object) -> object:
        seen.append(torch.get_num_threads())
        return original(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(average, "weighted_average", spy)
    models = [RecurrentCore(PolicyConfig(obs_dim=3, action_dim=2, hidden=8)) for _ in range(2)]
    spec = models[0].permutation_spec()
    fedavg(spec, [m.state_dict() for m in models])
    assert seen == [1]
    assert torch.get_num_threads() == 2


def test_set_threads_none_leaves_torch_alone(two_threads: object) -> None:
    set_threads(None)
    with cpu_threads():
        assert torch.get_num_threads() == 2
    set_threads(1)
    with cpu_threads():
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == 2


def test_the_other_mergers_restore_the_count(two_threads: object) -> None:
    models = [RecurrentCore(PolicyConfig(obs_dim=3, action_dim=2, hidden=8)) for _ in range(2)]
    spec = models[0].permutation_spec()
    params = [m.state_dict() for m in models]
    git_rebasin(spec, params)
    fleet_merge(spec, params, config=AlignConfig(steps=2))
    assert torch.get_num_threads() == 2


def test_a_bad_thread_count_is_refused() -> None:
    with pytest.raises(ValueError, match="at least 1"):
        set_threads(0)
