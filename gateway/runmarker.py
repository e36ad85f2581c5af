"""The marker a gateway leaves while it runs (``hil gateway --state-dir DIR``): ``DIR/<rig>.running``.

Written once the gateway holds its rig (its instance lock), removed when it ends cleanly (its run
returned: stopped, its duration, a controller's bye; faults latched in the run are a clean end
too, they were recorded). A gateway that crashed, was killed or was stopped by systemd's watchdog
leaves it; the next one finds it and latches ``unclean_restart`` (:mod:`gateway.safety.unclean_restart`).
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path


class RunMarker:
    def __init__(self, state_dir: str | Path, rig_name: str):
        self.dir = Path(state_dir)
        self.path = self.dir / f"{rig_name}.running"

    def previous(self) -> str | None:
        """What the marker a gateway before this one left says, in words; None when there is none."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return None
        except OSError as exc:
            return f"the gateway before this one left {self.path}, which cannot be read ({exc})"
        try:
            m = json.loads(text)
            return f"the gateway before this one (pid {m['pid']}, started {m['started']}) did not end cleanly"
        except (ValueError, KeyError, TypeError):
            return "the gateway before this one did not end cleanly"

    def start(self) -> None:
        """Leave the marker (atomically: a crash while writing leaves the old one or none)."""
        self.dir.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"pid": os.getpid(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}))
        os.replace(tmp, self.path)

    def clean_end(self) -> None:
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


__all__ = ["RunMarker"]
