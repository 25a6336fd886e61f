"""Procedural tools: enough instances, varied dimensions, keypoints, clear errors."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pydrake")

from fleetmerge.envs.tools import NUM_INSTANCES, TOOL_CLASSES, UnknownToolError, make_tool

pytestmark = pytest.mark.tools


@pytest.mark.parametrize("tool_class", TOOL_CLASSES)
def test_every_class_has_at_least_four_distinct_instances(tool_class: str) -> None:
    tools = [make_tool(tool_class, k) for k in range(NUM_INSTANCES)]
    assert len(tools) >= 4
    params = np.array([list(t.params.values()) for t in tools])
    assert len({tuple(np.round(p, 6)) for p in params}) == len(tools)
    for tool in tools:
        assert {"head", "tail", "side"} <= set(tool.keypoints)
        assert all(p.shape in ("box", "cylinder") for p in tool.pieces)
        assert tool.keypoints["head"][0] > tool.keypoints["tail"][0]


def test_generation_is_deterministic() -> None:
    a, b = make_tool("wrench", 3), make_tool("wrench", 3)
    assert a.params == b.params
    np.testing.assert_array_equal(a.keypoints["head"], b.keypoints["head"])


@pytest.mark.parametrize("bad", [("wrench", NUM_INSTANCES), ("wrench", -1), ("saw", 0)])
def test_unknown_tool_raises(bad: tuple[str, int]) -> None:
    with pytest.raises(UnknownToolError, match="does not exist|unknown tool class"):
        make_tool(*bad)


def test_wrench_jaw_fits_the_nut() -> None:
    from fleetmerge.envs.tools.toolgen import NUT_SIZE

    for k in range(NUM_INSTANCES):
        tool = make_tool("wrench", k)
        gap = 2 * (tool.keypoints["side"][1] - tool.keypoints["head"][1])
        assert NUT_SIZE < gap < NUT_SIZE + 0.012
