"""Where datasets live on disk: ``$FLEETMERGE_CACHE``, else ``~/.cache/fleetmerge``."""

from __future__ import annotations

import os
from pathlib import Path


def default_cache() -> Path:
    return Path(os.environ.get("FLEETMERGE_CACHE", Path.home() / ".cache" / "fleetmerge"))
