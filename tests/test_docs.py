"""The reference pages in docs/benchmarks/ list every option their suite takes, so a new option
cannot land undocumented (and a removed one cannot stay documented)."""

from __future__ import annotations

import re
from dataclasses import fields
from pathlib import Path

import pytest

from fleetmerge.benchmarks.digits import DigitsFleet
from fleetmerge.benchmarks.linear import LinearFleet
from fleetmerge.benchmarks.metaworld import MetaWorldFleet
from fleetmerge.benchmarks.tools import ToolsFleet

DOCS = Path(__file__).resolve().parents[1] / "docs" / "benchmarks"

NOT_OPTIONS = {"robots", "name", "window", "window_starts", "loss_kind"}
"""Fields a suite fixes itself (``robots`` is ``--robots``)."""


def _documented(page: Path) -> set[str]:
    text = page.read_text()
    section = text.split("## Options", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"^\| `(\w+)` \|", section, flags=re.M))


@pytest.mark.parametrize(
    ("suite", "page"),
    [(LinearFleet, "linear"), (DigitsFleet, "digits"), (MetaWorldFleet, "metaworld"), (ToolsFleet, "tools")],
)
def test_a_benchmark_page_lists_exactly_its_options(suite: type, page: str) -> None:
    options = {f.name for f in fields(suite) if f.init and not f.name.startswith("_")} - NOT_OPTIONS
    assert _documented(DOCS / f"{page}.md") == options


def test_every_benchmark_page_is_in_the_index() -> None:
    index = (DOCS / "README.md").read_text()
    for page in DOCS.glob("*.md"):
        if page.name != "README.md":
            assert f"({page.name})" in index, f"{page.name} is not linked from docs/benchmarks/README.md"
