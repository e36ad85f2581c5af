"""Optional libraries that another library imports at its own import, kept out until used.

python-can imports ``asammdf`` (and with it pandas and sympy) at ``import can``, for an MF4 *log*
format this project does not write (its bus logs are .log/.asc/.blf). With asammdf installed (for
``hil record export --to mf4``) that cost every gateway and device process ~1.2 s and ~100 MB at
start, and doubled the test suite's time. :func:`keep_out` (run by ``drivers`` before it imports
python-can) makes such an import fail as if the library were absent, so python-can leaves its MF4
support off; :func:`load` imports the library for real where the project uses it.
"""
from __future__ import annotations

import importlib
import sys

#: imported by a dependency at its import time, used here only by one command
DEFERRED = ("asammdf",)


def keep_out() -> None:
    """Make ``import NAME`` of every :data:`DEFERRED` library fail until :func:`load` (a library
    already imported for real stays)."""
    for name in DEFERRED:
        sys.modules.setdefault(name, None)


def load(name: str):
    """Import ``name`` for real (after :func:`keep_out` kept it out)."""
    if name in sys.modules and sys.modules[name] is None:
        del sys.modules[name]
    return importlib.import_module(name)
