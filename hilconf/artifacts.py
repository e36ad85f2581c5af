"""Where off-line artifacts live: ``$HIL_CACHE/<kind>`` (default ``~/.cache/hil/<kind>``), one
folder per kind (gain tables, NMPC weights, explicit MPC networks, ...). Tests point ``HIL_CACHE``
at a temporary folder.

Artifacts are written with :func:`write_atomic`: into a temporary file beside the target, then
renamed over it, so a build stopped half-way never leaves a truncated artifact that looks whole.
"""
from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Callable


def cache_dir(kind: str) -> Path:
    return Path(os.environ.get("HIL_CACHE", Path.home() / ".cache" / "hil")) / kind


def write_atomic(path: Path, write: Callable[[Path], None]) -> Path:
    """Write ``path`` through ``write(tmp)`` (which writes the temporary file ``tmp``), then rename
    it into place. The temporary keeps the suffix (``np.savez`` needs ``.npz``); it is removed if
    ``write`` fails. Its name is the process's and the thread's own: two threads (or processes)
    building the same artifact at once each write their own temporary, and the last rename wins
    with a whole file (one shared temporary was renamed away under the other's feet)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.{threading.get_ident()}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
