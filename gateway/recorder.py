"""Recording: one HDF5 row per sample, written by a background thread, flushed every 50 ms.

Layout (h5py, SWMR, so a killed gateway leaves a file readers can open)::

    /samples/k            int64   sample number
    /samples/t_s          float64 sample time k*T, s
    /samples/signals      float64 [n, S]  every input in engineering units (attrs: names, units)
    /samples/requested    float64 [n, O]  the controller's command (NaN: none came)
    /samples/applied      float64 [n, O]  what went to the DACs after the safety supervisor, V
    /samples/faults       uint16  latched-fault bits (attrs: bits)
    /samples/clipped      uint8   per-output clamp bits
    /samples/missed       uint8   1 when no valid command came for this sample
    /timing/wall_s        float64 seconds since start (monotonic)
    /timing/late_us       float32 wake-up lateness of the SYNC (realtime), us
    /timing/turnaround_us float32 sample sent -> command received, us (NaN: none)
    /timing/overrun       uint16  sample slots skipped before this one (a stall)
    /timing/late_inputs   uint8   live inputs whose frame for this sample had not come when the
                                  sample went to the controller (it saw their previous value)
    /controller/trace     float64 [n, 8]  the controller's own values sent with its command
                                  (``hello.trace``), NaN where none came
    /controller/names     S40 [8]  their names (written when the controller connects; "" unused)
    /events               compound (k, kind, detail, latched): every safety intervention

``/samples`` is deterministic in lockstep (two runs give identical data); ``/timing`` is the wall
clock's. Attributes: the resolved rig (JSON), software version, mode, schema version.

The sample loop only writes a row into a preallocated ring (no allocation, no I/O); the writer
thread appends what is new to the file and flushes at least every 100 ms (every ``flush_s``).

A full disk does not corrupt the record: before each write the writer looks at the space left
(the filesystem's, or the file-size limit's); below ``RESERVE_BYTES`` it stops, marks the file
(``stopped``) and closes it while it can, and says why in ``failed`` (the service latches the
``recorder`` fault). The datasets grow together from ``rows``, the count of rows written whole in
every one, which moves on only once all are written; events leave the queue only once written. A
write that fails anyway (another error) stops recording the same way, the datasets cut back to
``rows`` where the file still takes it. What the loop serves after is counted, not recorded. Low
free space (below ``LOW_DISK_BYTES``) is a warning first, once.

Memory is bounded whatever the run's length: the ring is touched when it is made (its pages are
resident from the start, not taken one by one over the first minutes), and HDF5's chunk cache is
limited to ``CHUNK_CACHE_BYTES`` per dataset (with h5py's default of 1 MiB a recording gateway
grew ~4 MB a minute, for 30 minutes and more; measured in docs/hostile-bus.md).
"""
from __future__ import annotations

import json
import logging
import os
import resource
import shutil
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np

from hillink.protocol import MAX_TRACE
from .safety import FAULT_BITS

log = logging.getLogger("gateway.recorder")

EVENT_DTYPE = np.dtype([("k", "<i8"), ("kind", "S24"), ("detail", "S200"), ("latched", "u1")])
#: Trace columns kept per sample: as many as a controller may send.
TRACE_COLUMNS = MAX_TRACE
#: Rows per HDF5 chunk, and the chunk cache of each dataset: two chunks of the widest one
#: (the trace, 1024 x 8 float64 = 64 KiB), so the chunk being appended to stays cached. Larger
#: chunks cost resident memory that grows for minutes (heap fragmentation by HDF5's chunk
#: buffers): measured over 600 000 rows after the first 60 000, +3.0 MB with 4096-row chunks,
#: +6.6 MB with 16384, +0.5 MB with 1024.
CHUNK_ROWS = 1024
CHUNK_CACHE_BYTES = 2 * CHUNK_ROWS * TRACE_COLUMNS * 8
#: HDF5's metadata cache (the chunk indexes), bytes (its default may grow to 32 MiB).
METADATA_CACHE_BYTES = 1 << 20
#: Rows the ring holds (the writer may fall this far behind, ~65 s at 1 kHz, before rows are lost).
RING_ROWS = 1 << 16
#: free space on the record's filesystem below which the recorder warns (once), bytes; and how
#: often it looks, s
LOW_DISK_BYTES = 200 * 1024 * 1024
DISK_CHECK_S = 1.0
#: space kept free: below it the recorder stops and closes the file while it still can (libhdf5
#: cannot close a file whose writes failed, and crashes the process at exit over it), bytes. A
#: second's rows with their chunks and metadata take ~0.3 MB; the space left is the filesystem's
#: free space or the file-size limit (``ulimit -f``), whichever is less.
RESERVE_BYTES = 4 * 1024 * 1024


def _dataset(grp, name, dtype, cols=None):
    """An empty, growable dataset of ``grp`` in chunks of CHUNK_ROWS rows (``cols``: columns; None: one-dimensional)."""
    ch = CHUNK_ROWS
    shape, maxshape, chunks = ((0,), (None,), (ch,)) if cols is None else ((0, cols), (None, cols), (ch, max(cols, 1)))
    return grp.create_dataset(name, shape=shape, maxshape=maxshape, chunks=chunks, dtype=dtype)


class Recorder:
    def __init__(self, path: str | Path, signal_names, signal_units, output_names, attrs: dict,
                 capacity: int = RING_ROWS, flush_s: float = 0.05, reserve_bytes: int = RESERVE_BYTES):
        self.path = Path(path)
        self.S, self.O = len(signal_names), len(output_names)
        self.C = capacity
        self.flush_s = flush_s
        self.reserve_bytes = reserve_bytes
        self._init_ring(capacity)
        self._names: list | None = None
        self.n = 0                  # rows appended by the loop
        self.written = 0            # rows of the ring handled by the writer (written, or lost)
        self.rows = 0               # rows in the file, whole in every dataset
        self.events_written = 0
        self.lost = 0
        self.failed: str | None = None   # why recording stopped (a failed write), or None
        self.low_disk = False
        self._disk_checked = 0.0
        self._events: list = []
        self._stop = threading.Event()
        self._closed = False
        self._open_file()
        try:
            self._create_datasets(signal_names, signal_units, output_names)
            for key, value in attrs.items():
                self.f.attrs[key] = value if isinstance(value, (str, int, float)) else json.dumps(value, default=str)
            self.f.attrs["created"] = datetime.now(timezone.utc).isoformat()
            self.f.attrs["integrity_marks"] = 1     # (hil record summary checks closed_rows only where this is)
            self.f.swmr_mode = True
            self.f.flush()
        except Exception:           # (a record that cannot even be laid out is not left open)
            self.f.close()
            raise
        self._rings = (("k", self.k), ("t", self.t), ("sig", self.sig), ("req", self.req), ("app", self.app),
                       ("faults", self.faults), ("clipped", self.clipped), ("missed", self.missed), ("wall", self.wall),
                       ("late", self.late), ("turn", self.turn), ("overrun", self.overrun), ("late_in", self.late_in),
                       ("trace", self.trace))
        #: bytes a row takes in the file (its chunks' share; their index and the metadata come on top)
        self._row_bytes = sum(a.itemsize * (a.size // self.C) for _, a in self._rings) + 64
        self._thread = threading.Thread(target=self._writer, name="recorder", daemon=True)
        self._thread.start()

    def _init_ring(self, capacity: int) -> None:
        """Allocate the ring of ``capacity`` rows, one array per column, and touch every page of it."""
        self.k = np.zeros(capacity, np.int64)
        self.t = np.zeros(capacity, np.float64)
        self.sig = np.zeros((capacity, self.S), np.float64)
        self.req = np.zeros((capacity, self.O), np.float64)
        self.app = np.zeros((capacity, self.O), np.float64)
        self.faults = np.zeros(capacity, np.uint16)
        self.clipped = np.zeros(capacity, np.uint8)
        self.missed = np.zeros(capacity, np.uint8)
        self.wall = np.zeros(capacity, np.float64)
        self.late = np.zeros(capacity, np.float32)
        self.turn = np.zeros(capacity, np.float32)
        self.overrun = np.zeros(capacity, np.uint16)
        self.late_in = np.zeros(capacity, np.uint8)
        self.trace = np.full((capacity, TRACE_COLUMNS), np.nan)
        self._nan_trace = np.full(TRACE_COLUMNS, np.nan)
        for a in (self.k, self.t, self.sig, self.req, self.app, self.faults, self.clipped, self.missed, self.wall,
                  self.late, self.turn, self.overrun, self.late_in):
            a.fill(0)               # (np.zeros maps pages lazily: touch them now, not during the run)

    def _open_file(self) -> None:
        """Create the HDF5 file (its folder too), its chunk cache CHUNK_CACHE_BYTES and metadata cache
        at most METADATA_CACHE_BYTES (bytes)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.f = h5py.File(self.path, "w", libver="latest", rdcc_nbytes=CHUNK_CACHE_BYTES)
        mdc = self.f.id.get_mdc_config()          # the metadata cache: at most METADATA_CACHE_BYTES
        mdc.set_initial_size, mdc.initial_size = True, METADATA_CACHE_BYTES // 2
        mdc.min_size, mdc.max_size = METADATA_CACHE_BYTES // 4, METADATA_CACHE_BYTES
        self.f.id.set_mdc_config(mdc)

    def _create_datasets(self, signal_names, signal_units, output_names) -> None:
        """Create the file's groups and empty datasets (the layout in the module doc), with their names and units."""
        g = self.f.create_group("samples")
        tg = self.f.create_group("timing")
        ds = _dataset
        self._ds = {
            "k": ds(g, "k", np.int64), "t": ds(g, "t_s", np.float64), "sig": ds(g, "signals", np.float64, self.S),
            "req": ds(g, "requested", np.float64, self.O), "app": ds(g, "applied", np.float64, self.O),
            "faults": ds(g, "faults", np.uint16), "clipped": ds(g, "clipped", np.uint8), "missed": ds(g, "missed", np.uint8),
            "wall": ds(tg, "wall_s", np.float64), "late": ds(tg, "late_us", np.float32),
            "turn": ds(tg, "turnaround_us", np.float32), "overrun": ds(tg, "overrun", np.uint16),
            "late_in": ds(tg, "late_inputs", np.uint8),
        }
        # which bit is which fault kind (a lab's interlocks add kinds after the built-in six)
        self._ds["faults"].attrs["bits"] = json.dumps(FAULT_BITS)
        cg = self.f.create_group("controller")
        self._ds["trace"] = ds(cg, "trace", np.float64, TRACE_COLUMNS)
        self._trace_names = cg.create_dataset("names", shape=(TRACE_COLUMNS,), dtype="S40")
        self._ev = self.f.create_dataset("events", shape=(0,), maxshape=(None,), chunks=(256,), dtype=EVENT_DTYPE)
        self._ds["sig"].attrs["names"] = json.dumps(list(signal_names))
        self._ds["sig"].attrs["units"] = json.dumps(list(signal_units))
        for key in ("req", "app"):
            self._ds[key].attrs["names"] = json.dumps(list(output_names))

    # ---------------------------------------------------------------- the loop's side
    def append(self, k, t, signals, requested, applied, faults, clipped, missed, wall, late_us, turnaround_us, overrun,
               late_inputs=0, trace=None):
        i = self.n % self.C
        if trace is None:
            self.trace[i] = self._nan_trace
        else:
            row = self.trace[i]
            row[:] = np.nan
            row[:len(trace)] = trace
        self.k[i] = k
        self.t[i] = t
        self.sig[i] = signals
        self.req[i] = requested
        self.app[i] = applied
        self.faults[i] = faults
        self.clipped[i] = clipped
        self.missed[i] = missed
        self.wall[i] = wall
        self.late[i] = late_us
        self.turn[i] = turnaround_us
        self.overrun[i] = overrun
        self.late_in[i] = late_inputs
        self.n += 1

    def trace_names(self, names) -> None:
        """The connected controller's trace names (written by the writer thread)."""
        self._names = list(names)[:TRACE_COLUMNS]

    def event(self, k: int, kind: str, detail: str, latched: bool) -> None:
        if self.failed is not None:             # (recording stopped: nothing would take them off the queue)
            return
        self._events.append((k, kind.encode()[:24], detail.encode("utf-8", "replace")[:200], int(latched)))

    # ---------------------------------------------------------------- the writer thread
    def _writer(self) -> None:
        while not self._stop.wait(self.flush_s):
            self._write_new()

    def _write_new(self) -> None:
        """Append what is new; at the first failure, stop recording cleanly (:meth:`_fail`)."""
        if self.failed is not None:
            return
        try:
            left = self._space_left()
            pending = (self.n - self.written) * self._row_bytes     # (a writer that fell behind writes more at once)
            if left - pending < self.reserve_bytes:
                self._stop_recording(f"the record's disk is nearly full ({left / 1e6:.1f} MB left, "
                                     f"{self.reserve_bytes / 1e6:.1f} MB kept free)")
                return
            self._write_rows()
            if self._names is not None:
                names, self._names = self._names, None
                self._trace_names[:] = np.array([n.encode()[:40] for n in names] + [b""] * (TRACE_COLUMNS - len(names)),
                                                dtype="S40")
            self._write_events()
            self.f.flush()
            self._check_disk()
        except Exception as exc:  # the loop must not die of it: recording stops, the service is told
            self._fail(exc)

    def _write_rows(self) -> None:
        n = self.n
        lo = self.written
        if n - lo > self.C:                         # the writer fell a whole ring behind
            self.lost += n - lo - self.C
            lo = n - self.C
        if n <= lo:
            return
        i0, i1 = lo % self.C, n % self.C
        idx = np.arange(lo, n) % self.C if i1 <= i0 else slice(i0, i1)
        rows = [(key, arr[idx].copy()) for key, arr in self._rings]
        # the loop went on appending while the rows were copied: a row whose slot it reached again
        # (row r's slot is reused by row r + C, begun once n reached r + C) may be half new; such
        # rows are dropped and counted, never written torn
        first = max(lo, self.n - self.C + 1)
        lost = 0
        if first > lo:
            lost = min(first, n) - lo
            rows = [(key, a[first - lo:]) for key, a in rows]
        m = n - max(first, lo)
        if m > 0:
            base = self.rows
            for key, a in rows:                     # every dataset from the same whole count
                d = self._ds[key]
                d.resize(base + m, axis=0)
                d[base:base + m] = a
            self.rows = base + m                    # only once all are written
        self.lost += lost
        self.written = n

    def _write_events(self) -> None:
        """The queued events, taken off the queue only once written."""
        q = self._events
        m = len(q)
        if not m:
            return
        b = self.events_written
        self._ev.resize(b + m, axis=0)
        self._ev[b:] = np.array(q[:m], dtype=EVENT_DTYPE)
        self.events_written = b + m
        del q[:m]                                   # (the loop may have appended more meanwhile)

    def _space_left(self) -> int:
        """Bytes the record may still grow by: the filesystem's free space, or the file-size limit's
        (``RLIMIT_FSIZE``) room, whichever is less."""
        free = shutil.disk_usage(self.path.parent).free
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if limit != resource.RLIM_INFINITY:
            free = min(free, limit - os.stat(self.path).st_size)
        return free

    def _stop_recording(self, why: str) -> None:
        """Stop while the file can still be closed: mark it ``stopped`` (why) and close it."""
        self.failed = why
        log.error("recorder: %s: recording stopped at %d rows (%s)", why, self.rows, self.path)
        try:
            self.f.attrs["stopped"] = why
            self.f.attrs["closed_rows"] = self.rows
            self.f.attrs["served_rows"] = self.n
            self.f.close()
            self._closed = True
        except Exception:
            log.exception("recorder: %s could not be closed", self.path)

    def _check_disk(self) -> None:
        now = time.monotonic()
        if now - self._disk_checked < DISK_CHECK_S:
            return
        self._disk_checked = now
        free = self._space_left()
        if free < LOW_DISK_BYTES and not self.low_disk:
            self.low_disk = True
            log.warning("recorder: %.1f MB free on the record's filesystem (%s): recording stops when it is full",
                        free / 1e6, self.path.parent)

    def _fail(self, exc: BaseException) -> None:
        """Stop recording: cut every dataset back to the rows and events written whole, and say why."""
        self.failed = f"{type(exc).__name__}: {exc}"[:200]
        log.error("recorder: write to %s failed (%s): recording stopped at %d rows; the record is readable up "
                  "to there", self.path, self.failed, self.rows)
        try:
            for d in self._ds.values():
                if d.shape[0] != self.rows:
                    d.resize(self.rows, axis=0)
            if self._ev.shape[0] != self.events_written:
                self._ev.resize(self.events_written, axis=0)
            self.f.flush()
        except Exception:       # the disk may refuse even that: the readers' SWMR view stays what was flushed
            log.debug("recorder: could not cut the datasets back", exc_info=True)

    def status(self) -> dict:
        """What the record holds against what the loop served (``unrecorded``: served, not in the file)."""
        return {"path": str(self.path), "rows": self.rows, "served": self.n, "lost": self.lost,
                "unrecorded": self.n - self.rows, "events": self.events_written, "failed": self.failed,
                "low_disk": self.low_disk}

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=10)
        self._write_new()
        if self._closed:
            return
        try:
            if self.failed is None:     # the integrity marks `hil record summary` checks
                self.f.attrs["closed_rows"] = self.rows
                self.f.attrs["served_rows"] = self.n
            self.f.close()
        except Exception as exc:  # (a full disk may refuse the last metadata: the file is as last flushed)
            if self.failed is None:
                self.failed = f"{type(exc).__name__}: {exc}"[:200]
            log.error("recorder: closing %s failed: %s", self.path, exc)
