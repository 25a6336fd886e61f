"""Rendered point clouds (Drake RgbdSensor + RenderEngineVtk) agree with sampled ones."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pydrake")

from fleetmerge.envs.tools import ToolsEnv

pytestmark = pytest.mark.tools


def test_rendered_cloud_matches_sampled_cloud() -> None:
    rendered = ToolsEnv("hammer", 0, point_cloud="rendered", num_points=256)
    sampled = ToolsEnv("hammer", 0, point_cloud="sampled", num_points=256)
    a, _ = rendered.reset(seed=4)
    b, _ = sampled.reset(seed=4)
    np.testing.assert_array_equal(a["proprio"], b["proprio"])
    ca, cb = a["point_cloud"], b["point_cloud"]
    assert ca.shape == cb.shape == (256, 4)
    np.testing.assert_array_equal(ca[:, 3], cb[:, 3])
    for rows in (slice(0, 128), slice(128, 256)):  # tool, object
        # Cameras see only the visible side, so compare centroids loosely (metres).
        assert np.linalg.norm(ca[rows, :3].mean(0) - cb[rows, :3].mean(0)) < 0.03
        lo, hi = cb[rows, :3].min(0) - 0.01, cb[rows, :3].max(0) + 0.01
        inside = np.all((ca[rows, :3] >= lo) & (ca[rows, :3] <= hi), axis=1)
        assert inside.mean() > 0.95
