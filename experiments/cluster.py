"""The Dask cluster off-line work and regression cases are fanned out over: a private
``LocalCluster`` of single-threaded worker processes, or a lab's running scheduler."""
from __future__ import annotations

from contextlib import contextmanager

#: How long to try a lab's scheduler (``--scheduler``) before saying it cannot be reached, s;
#: ``HIL_SCHEDULER_TIMEOUT_S`` sets it (a scheduler across a slow network may want more).
SCHEDULER_TIMEOUT_S = 10.0


def scheduler_timeout_s() -> float:
    import os
    raw = os.environ.get("HIL_SCHEDULER_TIMEOUT_S")
    if raw is None:
        return SCHEDULER_TIMEOUT_S
    try:
        v = float(raw)
    except ValueError:
        v = -1.0
    if not 0 < v <= 600:
        raise SchedulerError(f"HIL_SCHEDULER_TIMEOUT_S = {raw!r}: expected seconds in (0, 600]")
    return v


class SchedulerError(Exception):
    """The Dask scheduler named by --scheduler cannot be reached."""


@contextmanager
def dask_client(workers: int, scheduler: str | None):
    """A ``distributed.Client``: on the scheduler at ``scheduler``, or on a private ``LocalCluster``
    of ``workers`` single-threaded processes."""
    import logging

    from distributed import Client, LocalCluster
    if scheduler:
        try:
            timeout = scheduler_timeout_s()
            client = Client(scheduler, timeout=timeout)
        except (OSError, TimeoutError) as e:
            raise SchedulerError(f"cannot reach the Dask scheduler at {scheduler} within {timeout:g} s "
                                 f"({type(e).__name__}: {e})") from None
        with client as c:
            yield c
        return
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as c:
        yield c


def fan_out(fn, items: list, workers: int, desc: str, progress: bool = True) -> list:
    """``[fn(i) for i in items]``, ``workers`` at a time on threads (each item a run of its own
    processes: the threads only wait), results in the items' order, so what is made of them does
    not depend on timing; a progress bar on stderr when it is a terminal."""
    import sys
    from concurrent.futures import ThreadPoolExecutor
    bar = None
    if progress and sys.stderr.isatty():
        from tqdm import tqdm
        bar = tqdm(total=len(items), desc=desc, unit="run", file=sys.stderr, leave=False)

    def one(item):
        r = fn(item)
        if bar is not None:
            bar.update(1)
        return r
    try:
        with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
            return list(pool.map(one, items))
    finally:
        if bar is not None:
            bar.close()
