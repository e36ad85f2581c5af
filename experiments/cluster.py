"""The Dask cluster off-line work and regression cases are fanned out over: a private
``LocalCluster`` of single-threaded worker processes, or a lab's running scheduler."""
from __future__ import annotations

from contextlib import contextmanager

SCHEDULER_TIMEOUT_S = 10.0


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
            client = Client(scheduler, timeout=SCHEDULER_TIMEOUT_S)
        except (OSError, TimeoutError) as e:
            raise SchedulerError(f"cannot reach the Dask scheduler at {scheduler} within {SCHEDULER_TIMEOUT_S:g} s "
                                 f"({type(e).__name__}: {e})") from None
        with client as c:
            yield c
        return
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=":0",
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as c:
        yield c
