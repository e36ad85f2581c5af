"""Where off-line artifacts live: ``$HIL_CACHE/<kind>`` (default ``~/.cache/hil/<kind>``), one
folder per kind (gain tables, NMPC weights, ...). Tests point ``HIL_CACHE`` at a temporary folder."""
from __future__ import annotations

import os
from pathlib import Path


def cache_dir(kind: str) -> Path:
    return Path(os.environ.get("HIL_CACHE", Path.home() / ".cache" / "hil")) / kind
