"""SIGTERM and SIGINT as a request to stop, for the loops of the three processes (gateway,
device node, controller): the loop finishes its sample, puts things safe and returns, instead of
dying inside a send. Off the main thread (where handlers cannot be set) it does nothing."""
from __future__ import annotations

import signal
from collections.abc import Callable


class StopOnSignals:
    """``with StopOnSignals() as stop: while not stop.requested: ...`` (or ``install()`` and
    ``restore()`` around a ``try``); ``on_stop`` is also called on the signal."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, on_stop: Callable[[], None] | None = None):
        self.requested = False
        self._on_stop = on_stop
        self._old: dict = {}

    def _handler(self, *_args) -> None:
        self.requested = True
        if self._on_stop is not None:
            self._on_stop()

    def install(self) -> "StopOnSignals":
        for sig in self.SIGNALS:
            try:
                self._old[sig] = signal.signal(sig, self._handler)
            except ValueError:          # not the main thread
                pass
        return self

    def restore(self) -> None:
        for sig, h in self._old.items():
            signal.signal(sig, h)
        self._old.clear()

    def __enter__(self) -> "StopOnSignals":
        return self.install()

    def __exit__(self, *exc) -> None:
        self.restore()


def run_main(main: Callable[[], int]) -> None:
    """``sys.exit(main())``, where a closed stdout (``... | head``) ends the command quietly
    (exit 0) instead of with a BrokenPipeError traceback."""
    import os
    import sys
    try:
        rc = main()
        sys.stdout.flush()
    except BrokenPipeError:
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())   # no second error at exit
        except OSError:
            pass
        rc = 0
    sys.exit(rc)
