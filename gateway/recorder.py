"""Recording: one HDF5 row per sample, written by a writer process (or thread), flushed every 50 ms.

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
appends what is new to the file every ``flush_s`` (50 ms) and flushes it.

The writer is a process of its own (``gateway.record_writer``; the gateway's ``[gateway]
record_writer``: ``"auto"``, the default, is the process on x86-64 and the thread elsewhere) that
maps the same ring (a memfd the gateway hands it). As a thread of the gateway it held Python's GIL through each block's h5py
calls (~4-7 ms every 50 ms on a 2-core 2 GHz Xeon): the loop waited for it, and a realtime run had
a 5-8 ms gap between served samples about once a second, which a stall monitor did not see (the
host was not late: the loop's own process was). The process also closes the file whole when the
gateway is killed (it sees its stdin end). ``writer="thread"`` keeps the writer in the calling
process (tests that step it by hand; a tool writing a record after the fact). A process
writer reads the ring without locks, relying on x86-64's store order (a row's stores before the
count's): it is refused on other machines.

A full disk does not corrupt the record: before each write the writer looks at the space left
(the filesystem's, or the file-size limit's); below ``RESERVE_BYTES`` it stops, marks the file
(``stopped``) and closes it while it can, and says why in ``failed`` (the service latches the
``recorder`` fault). The datasets grow together from ``rows``, the count of rows written whole in
every one, which moves on only once all are written; events are counted written only once
written (their ring of EVENT_ROWS may wrap under a writer that fell behind: the lost ones are
counted, in the file's ``events_lost`` too). A write that fails anyway (another error) stops recording the same way, the datasets cut back to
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
import mmap
import os
import resource
import select
import shutil
import subprocess
import sys
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np

from hilconf.shm import store_order_refusal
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
#: Events the ring holds (the writer may fall this many behind before events are lost, counted).
EVENT_ROWS = 4096
#: free space on the record's filesystem below which the recorder warns (once), bytes; and how
#: often it looks, s
LOW_DISK_BYTES = 200 * 1024 * 1024
DISK_CHECK_S = 1.0
#: space kept free: below it the recorder stops and closes the file while it still can (libhdf5
#: cannot close a file whose writes failed, and crashes the process at exit over it), bytes. A
#: second's rows with their chunks and metadata take ~0.3 MB; the space left is the filesystem's
#: free space or the file-size limit (``ulimit -f``), whichever is less.
RESERVE_BYTES = 4 * 1024 * 1024
#: How long the gateway waits for its writer process to start (imports and the file made) and to
#: close the file at the end, s (a loaded 2-core machine: numpy and h5py take ~0.5 s to import).
WRITER_START_S = 60.0
WRITER_CLOSE_S = 30.0

#: The ring's header: int64 counters the loop (N, EV_N, NAMES_SEQ) and the writer (the rest) keep.
H_N, H_EV_N, H_NAMES_SEQ, H_ROWS, H_WRITTEN, H_LOST, H_EVENTS_WRITTEN, H_EVENTS_LOST, H_LOW_DISK, H_FAILED, \
    H_CLOSED, H_PART = range(12)
HEADER_LEN = 16
FAILED_BYTES = 256


class RecordError(OSError):
    """The record cannot be made (its path, its folder, the writer process); says which and why."""


def _dataset(grp, name, dtype, cols=None):
    """An empty, growable dataset of ``grp`` in chunks of CHUNK_ROWS rows (``cols``: columns; None: one-dimensional)."""
    ch = CHUNK_ROWS
    shape, maxshape, chunks = ((0,), (None,), (ch,)) if cols is None else ((0, cols), (None, cols), (ch, max(cols, 1)))
    return grp.create_dataset(name, shape=shape, maxshape=maxshape, chunks=chunks, dtype=dtype)


def part_path(base: str | Path, part: int) -> Path:
    """Part ``part`` of a rotating record ``base``: ``run.h5`` -> ``run-0000.h5``, ``run-0001.h5``, ...
    (four digits: a day's parts sort by name)."""
    b = Path(base)
    return b.with_name(f"{b.stem}-{part:04d}{b.suffix}")


class Ring:
    """The rows the loop appends and the writer takes, in one buffer both map: anonymous memory
    (a writer thread) or a memfd the writer process maps too (``fd``). Columns as in the module
    doc; a header of counters (``H_*``); the events and the trace names the loop hands over."""

    COLUMNS = (("k", np.int64, None), ("t", np.float64, None), ("sig", np.float64, "S"), ("req", np.float64, "O"),
               ("app", np.float64, "O"), ("faults", np.uint16, None), ("clipped", np.uint8, None),
               ("missed", np.uint8, None), ("wall", np.float64, None), ("late", np.float32, None),
               ("turn", np.float32, None), ("overrun", np.uint16, None), ("late_in", np.uint8, None),
               ("trace", np.float64, TRACE_COLUMNS))

    def __init__(self, S: int, O: int, capacity: int, fd: int | None = None, fresh: bool = True):
        self.S, self.O, self.C = S, O, capacity
        parts = [(name, np.dtype(dt), (capacity,) if c is None else (capacity, {"S": S, "O": O}.get(c, c)))
                 for name, dt, c in self.COLUMNS]
        parts += [("hdr", np.dtype(np.int64), (HEADER_LEN,)), ("events", EVENT_DTYPE, (EVENT_ROWS,)),
                  ("names", np.dtype("S40"), (TRACE_COLUMNS,)), ("failed", np.dtype(np.uint8), (FAILED_BYTES,))]
        offsets, size = [], 0
        for name, dt, shape in parts:
            offsets.append(size)
            size += -(-int(np.prod(shape)) * dt.itemsize // 64) * 64
        self.size = size
        if fd is None:
            self.mem = mmap.mmap(-1, size)
        else:
            if fresh:
                os.ftruncate(fd, size)
            self.mem = mmap.mmap(fd, size)
        for (name, dt, shape), off in zip(parts, offsets):
            setattr(self, name, np.ndarray(shape, dt, self.mem, off))
        if fresh:                  # every page touched now (mapped lazily, they would be taken during the run)
            for name, _, _ in parts:
                getattr(self, name).fill(0)
            self.trace.fill(np.nan)
        self.arrays = tuple((name, getattr(self, name)) for name, _, _ in self.COLUMNS)

    def failed_text(self) -> str | None:
        if not self.hdr[H_FAILED]:
            return None
        return bytes(self.failed).rstrip(b"\0").decode("utf-8", "replace")

    def set_failed(self, why: str) -> None:
        b = why.encode("utf-8", "replace")[:FAILED_BYTES]
        self.failed[:] = 0
        self.failed[:len(b)] = np.frombuffer(b, np.uint8)
        self.hdr[H_FAILED] = 1


class RecordFile:
    """The writer's side: the HDF5 file and what of the ring is new to it. Used by the writer
    process (``gateway.record_writer``) or a writer thread; keeps its counts in the ring's header.
    ``fault_bits``: which bit is which fault kind, as the gateway knows them (a lab's interlocks,
    loaded from entry points in the gateway's process, are not known to a writer process's own
    ``FAULT_BITS``); default the built-in kinds and whatever this process has loaded."""

    def __init__(self, ring: Ring, path: str | Path, signal_names, signal_units, output_names, attrs: dict,
                 reserve_bytes: int = RESERVE_BYTES, fault_bits: dict[str, int] | None = None,
                 rotate_rows: int = 0, rotate_bytes: int = 0):
        self.ring, self.reserve_bytes = ring, reserve_bytes
        self.S, self.O, self.C = ring.S, ring.O, ring.C
        #: rotation (0: off): a new part once the current one holds ``rotate_rows`` rows or
        #: ``rotate_bytes`` bytes; every part is ``<stem>-NNNN<suffix>`` and readable on its own
        self.rotate_rows, self.rotate_bytes = int(rotate_rows), int(rotate_bytes)
        self.base = Path(path)
        self.part = 0
        self.path = part_path(self.base, 0) if self.rotating else self.base
        self.parts = [str(self.path)]
        self._layout = (list(signal_names), list(signal_units), list(output_names), dict(attrs),
                        FAULT_BITS if fault_bits is None else fault_bits)
        self.written = 0            # rows of the ring handled (written, or lost)
        self.rows = 0               # rows in the current file, whole in every dataset
        self.rows_before = 0        # rows in the parts closed before it
        self._served_before = 0     # ring rows handled before the current part
        self._events_lost_before = 0  # ... and events lost before it
        self.events_written = 0     # events written, in every part
        self._ev_rows = 0           # events in the current file
        self.events_taken = 0       # events of the ring handled (written, or lost)
        self.lost = 0
        self.events_lost = 0
        self.failed: str | None = None
        self.low_disk = False
        self.closed = False
        self._names_seq = 0
        self._disk_checked = 0.0
        self._new_file()
        #: bytes a row takes in the file (its chunks' share; their index and the metadata come on top)
        self._row_bytes = sum(a.itemsize * (a.size // self.C) for _, a in ring.arrays) + 64

    @property
    def rotating(self) -> bool:
        return bool(self.rotate_rows or self.rotate_bytes)

    def _new_file(self) -> None:
        """Open :attr:`path` and lay it out (the datasets, names, units, attributes), SWMR."""
        signal_names, signal_units, output_names, attrs, fault_bits = self._layout
        self._open_file()
        try:
            self._create_datasets(signal_names, signal_units, output_names, fault_bits)
            for key, value in attrs.items():
                self.f.attrs[key] = value if isinstance(value, (str, int, float)) else json.dumps(value, default=str)
            self.f.attrs["created"] = datetime.now(timezone.utc).isoformat()
            self.f.attrs["integrity_marks"] = 1     # (hil record summary checks closed_rows only where this is)
            if self.rotating:
                self.f.attrs["part"] = self.part
                if self.part:
                    self.f.attrs["previous_part"] = Path(self.parts[-2]).name
            self.f.swmr_mode = True
            self.f.flush()
        except Exception:           # (a record that cannot even be laid out is not left open)
            self.f.close()
            raise

    def _rotate_due(self) -> bool:
        if self.rotate_rows and self.rows >= self.rotate_rows:
            return True
        return bool(self.rotate_bytes) and os.stat(self.path).st_size >= self.rotate_bytes

    def _rotate(self) -> None:
        """Close the current part whole (its integrity marks, the next part's name) and open the next."""
        nxt = part_path(self.base, self.part + 1)
        self.f.attrs["next_part"] = nxt.name
        self._mark_closed(self.written)
        self.f.close()
        self.part += 1
        self.rows_before += self.rows
        self.rows, self._ev_rows, self._names_seq = 0, 0, 0
        self._served_before, self._events_lost_before = self.written, self.events_lost
        self.path = nxt
        self.parts.append(str(nxt))
        self._new_file()
        log.info("recorder: part %d: %s", self.part, nxt)

    def _mark_closed(self, served: int) -> None:
        """The integrity marks `hil record summary` checks, for the current file: its rows, the rows
        the loop served in its span (``served``: ring rows handled to its end), events lost."""
        self.f.attrs["closed_rows"] = self.rows
        self.f.attrs["served_rows"] = served - self._served_before      # (rows lost in it: served, not recorded)
        self.f.attrs["events_lost"] = self.events_lost - self._events_lost_before   # (this part's)

    def _open_file(self) -> None:
        """Create the HDF5 file (its folder too), its chunk cache CHUNK_CACHE_BYTES and metadata cache
        at most METADATA_CACHE_BYTES (bytes)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.f = h5py.File(self.path, "w", libver="latest", rdcc_nbytes=CHUNK_CACHE_BYTES)
        mdc = self.f.id.get_mdc_config()          # the metadata cache: at most METADATA_CACHE_BYTES
        mdc.set_initial_size, mdc.initial_size = True, METADATA_CACHE_BYTES // 2
        mdc.min_size, mdc.max_size = METADATA_CACHE_BYTES // 4, METADATA_CACHE_BYTES
        self.f.id.set_mdc_config(mdc)

    def _create_datasets(self, signal_names, signal_units, output_names, fault_bits: dict[str, int]) -> None:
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
        self._ds["faults"].attrs["bits"] = json.dumps(fault_bits)
        cg = self.f.create_group("controller")
        self._ds["trace"] = ds(cg, "trace", np.float64, TRACE_COLUMNS)
        self._trace_names = cg.create_dataset("names", shape=(TRACE_COLUMNS,), dtype="S40")
        self._ev = self.f.create_dataset("events", shape=(0,), maxshape=(None,), chunks=(256,), dtype=EVENT_DTYPE)
        self._ds["sig"].attrs["names"] = json.dumps(list(signal_names))
        self._ds["sig"].attrs["units"] = json.dumps(list(signal_units))
        for key in ("req", "app"):
            self._ds[key].attrs["names"] = json.dumps(list(output_names))

    # ---------------------------------------------------------------- one step
    def write_new(self) -> None:
        """Append what is new; at the first failure, stop recording cleanly (:meth:`_fail`)."""
        if self.failed is not None or self.closed:
            return
        try:
            left = self._space_left()
            pending = (int(self.ring.hdr[H_N]) - self.written) * self._row_bytes   # (a writer behind writes more at once)
            if left - pending < self.reserve_bytes:
                self._stop_recording(f"the record's disk is nearly full ({left / 1e6:.1f} MB left, "
                                     f"{self.reserve_bytes / 1e6:.1f} MB kept free)")
                return
            self._write_rows()
            seq = int(self.ring.hdr[H_NAMES_SEQ])
            if seq != self._names_seq:
                self._names_seq = seq
                self._trace_names[:] = self.ring.names.copy()
            self._write_events()
            self.f.flush()
            self._check_disk()
            if self.rotating and self._rotate_due():
                self._rotate()
        except Exception as exc:  # the loop must not die of it: recording stops, the service is told
            self._fail(exc)
        finally:
            self._publish()

    def _publish(self) -> None:
        h = self.ring.hdr
        h[H_ROWS], h[H_WRITTEN], h[H_LOST] = self.rows_before + self.rows, self.written, self.lost
        h[H_PART] = self.part
        h[H_EVENTS_WRITTEN], h[H_EVENTS_LOST], h[H_LOW_DISK] = self.events_written, self.events_lost, self.low_disk
        h[H_CLOSED] = self.closed
        if self.failed is not None and not h[H_FAILED]:
            self.ring.set_failed(self.failed)

    def _write_rows(self) -> None:
        hdr = self.ring.hdr
        n = int(hdr[H_N])
        lo = self.written
        if n - lo > self.C:                         # the writer fell a whole ring behind
            self.lost += n - lo - self.C
            lo = n - self.C
        if n <= lo:
            return
        i0, i1 = lo % self.C, n % self.C
        idx = np.arange(lo, n) % self.C if i1 <= i0 else slice(i0, i1)
        rows = [(key, arr[idx].copy()) for key, arr in self.ring.arrays]
        # the loop went on appending while the rows were copied: a row whose slot it reached again
        # (row r's slot is reused by row r + C, begun once n reached r + C) may be half new; such
        # rows are dropped and counted, never written torn
        first = max(lo, int(hdr[H_N]) - self.C + 1)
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
        """The ring's new events, counted written only once written (a failed write leaves them)."""
        hdr, E = self.ring.hdr, EVENT_ROWS
        n = int(hdr[H_EV_N])
        lo = self.events_taken
        if n - lo > E:                              # fallen a whole ring of events behind
            self.events_lost += n - lo - E
            lo = n - E
        if n <= lo:
            return
        batch = self.ring.events[np.arange(lo, n) % E].copy()
        first = max(lo, int(hdr[H_EV_N]) - E + 1)   # (overwritten while copied: dropped, counted)
        if first > lo:
            self.events_lost += min(first, n) - lo
            batch = batch[first - lo:]
        m = len(batch)
        if m:
            b = self._ev_rows
            self._ev.resize(b + m, axis=0)
            self._ev[b:] = batch
            self._ev_rows = b + m
            self.events_written += m
        self.events_taken = n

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
            self._mark_closed(int(self.ring.hdr[H_N]))
            self.f.close()
            self.closed = True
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
            if self._ev.shape[0] != self._ev_rows:
                self._ev.resize(self._ev_rows, axis=0)
            self.f.flush()
        except Exception:       # the disk may refuse even that: the readers' SWMR view stays what was flushed
            log.debug("recorder: could not cut the datasets back", exc_info=True)

    def close(self, ended: str | None = None) -> None:
        """The last rows, the integrity marks (``closed_rows``, ``served_rows``, ``events_lost``;
        ``ended``: why the gateway did not close it itself), the file closed."""
        self.write_new()
        if self.closed:
            return
        try:
            if self.failed is None:     # the integrity marks `hil record summary` checks
                self._mark_closed(int(self.ring.hdr[H_N]))
                if ended:
                    self.f.attrs["ended"] = ended
            self.f.close()
            self.closed = True
        except Exception as exc:  # (a full disk may refuse the last metadata: the file is as last flushed)
            if self.failed is None:
                self.failed = f"{type(exc).__name__}: {exc}"[:200]
            log.error("recorder: closing %s failed: %s", self.path, exc)
        finally:
            self._publish()


def _plain(attrs: dict) -> dict:
    return {k: v if isinstance(v, (str, int, float)) else json.dumps(v, default=str) for k, v in attrs.items()}


class Recorder:
    """The loop's side of a record: :meth:`append` writes one row into the ring (no allocation,
    no I/O, no lock), :meth:`event` one event; the writer (``writer="process"``, ``"thread"`` in this
    process, or ``"auto"``: the process on x86-64, else the thread) takes them to the file every
    ``flush_s`` seconds. A writer process leaves ``loop_cpus`` (the CPUs the gateway's loop is
    pinned to) and any realtime policy it inherited. ``status()`` and ``failed`` say what the file
    holds and why recording stopped, if it did."""

    def __init__(self, path: str | Path, signal_names, signal_units, output_names, attrs: dict,
                 capacity: int = RING_ROWS, flush_s: float = 0.05, reserve_bytes: int = RESERVE_BYTES,
                 writer: str = "auto", loop_cpus=(), rotate_rows: int = 0, rotate_bytes: int = 0):
        if writer not in ("auto", "process", "thread"):
            raise ValueError(f"writer {writer!r}: 'auto', 'process' or 'thread'")
        if writer == "auto":
            writer = "thread" if store_order_refusal() else "process"
        if writer == "process" and (why := store_order_refusal()):
            raise ValueError(f"writer 'process': {why}; use writer 'thread'")
        self.path = Path(path)
        self.S, self.O = len(signal_names), len(output_names)
        self.C = capacity
        self.flush_s = flush_s
        self.n = 0                  # rows appended by the loop
        self._ev_n = 0
        self._why: str | None = None     # why recording stopped, seen from this side (the writer gone)
        self._closing = False
        self._proc: subprocess.Popen | None = None
        self._file: RecordFile | None = None
        spec = dict(path=str(self.path.absolute()), signal_names=list(signal_names), signal_units=list(signal_units),
                    output_names=list(output_names), attrs=_plain(attrs), capacity=capacity, flush_s=flush_s,
                    reserve_bytes=reserve_bytes, fault_bits=dict(FAULT_BITS), loop_cpus=sorted(loop_cpus),
                    rotate_rows=int(rotate_rows), rotate_bytes=int(rotate_bytes))
        self.rotating = bool(rotate_rows or rotate_bytes)
        if writer == "thread":
            self.ring = Ring(self.S, self.O, capacity)
            self._file = RecordFile(self.ring, self.path, signal_names, signal_units, output_names, attrs, reserve_bytes,
                                    rotate_rows=rotate_rows, rotate_bytes=rotate_bytes)
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._writer, name="recorder", daemon=True)
            self._thread.start()
        else:
            self._start_process(spec)
        self._nan_trace = np.full(TRACE_COLUMNS, np.nan)
        r = self.ring
        self.k, self.t, self.sig, self.req, self.app = r.k, r.t, r.sig, r.req, r.app
        self.faults, self.clipped, self.missed, self.wall = r.faults, r.clipped, r.missed, r.wall
        self.late, self.turn, self.overrun, self.late_in, self.trace = r.late, r.turn, r.overrun, r.late_in, r.trace
        self._hdr, self._events = r.hdr, r.events

    def _start_process(self, spec: dict) -> None:
        """The ring in a memfd, the writer process started on it; returns once it made the file
        (or raises :class:`RecordError` with its reason)."""
        fd = os.memfd_create("hil-record", os.MFD_CLOEXEC)
        try:
            self.ring = Ring(self.S, self.O, self.C, fd)
            spec["size"] = self.ring.size
            env = dict(os.environ)
            root = str(Path(__file__).resolve().parent.parent)
            env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
            env["OPENBLAS_NUM_THREADS"] = env["OMP_NUM_THREADS"] = "1"     # (it computes nothing: no pool)
            # (a session of its own: a terminal's Ctrl-C or hang-up reaches the gateway, whose stop ends it)
            self._proc = subprocess.Popen([sys.executable, "-m", "gateway.record_writer", str(fd)], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, pass_fds=(fd,), env=env, start_new_session=True)
        except OSError as exc:
            raise RecordError(f"cannot record to {self.path}: the record's writer process could not be started: "
                              f"{exc}") from exc
        finally:
            os.close(fd)                                   # (both map it; nothing named is left behind)
        try:
            self._proc.stdin.write((json.dumps(spec) + "\n").encode())
            self._proc.stdin.flush()
            line = self._read_line(WRITER_START_S)
        except OSError as exc:
            line = f"ERROR the record's writer process could not be started: {exc}"
        if line != "READY":
            self._proc.kill()
            self._proc.wait(5)
            why = line[len("ERROR "):] if line.startswith("ERROR ") else \
                f"the record's writer process did not start within {WRITER_START_S:.0f} s ({line or 'no answer'})"
            raise RecordError(f"cannot record to {self.path}: {why}")

    def _read_line(self, timeout_s: float) -> str:
        out = self._proc.stdout
        ready, _, _ = select.select([out], [], [], timeout_s)
        return out.readline().decode("utf-8", "replace").strip() if ready else ""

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
        self._hdr[H_N] = self.n                     # (after the row: the writer takes rows below it)

    def trace_names(self, names) -> None:
        """The connected controller's trace names (the writer puts them in the file)."""
        names = list(names)[:TRACE_COLUMNS]
        self.ring.names[:] = [n.encode()[:40] for n in names] + [b""] * (TRACE_COLUMNS - len(names))
        self._hdr[H_NAMES_SEQ] += 1

    def event(self, k: int, kind: str, detail: str, latched: bool) -> None:
        if self.failed is not None:             # (recording stopped: nothing would take them)
            return
        self._events[self._ev_n % EVENT_ROWS] = (k, kind.encode()[:24], detail.encode("utf-8", "replace")[:200],
                                                 int(latched))
        self._ev_n += 1
        self._hdr[H_EV_N] = self._ev_n

    # ---------------------------------------------------------------- what the writer says
    @property
    def failed(self) -> str | None:
        """Why recording stopped (the writer's reason, or its process gone), or None."""
        why = self.ring.failed_text()
        if why is not None:
            return why
        if self._why is None and not self._closing:
            behind = self.n - self.written
            if self._proc is not None and self._proc.poll() is not None:
                self._why = f"the record's writer process ended (exit status {self._proc.returncode})"
            elif behind > self.C // 2:
                self._why = (f"the record's writer is {behind} rows behind (half its ring of {self.C}): stalled "
                             "(a disk that does not answer?)")
            if self._why is not None:
                log.error("recorder: %s: the rows served after are not recorded (%s)", self._why, self.path)
        return self._why

    @property
    def rows(self) -> int:
        return int(self._hdr[H_ROWS])

    @property
    def written(self) -> int:
        return int(self._hdr[H_WRITTEN])

    @property
    def lost(self) -> int:
        return int(self._hdr[H_LOST])

    @property
    def events_written(self) -> int:
        return int(self._hdr[H_EVENTS_WRITTEN])

    @property
    def low_disk(self) -> bool:
        return bool(self._hdr[H_LOW_DISK])

    def status(self) -> dict:
        """What the record holds against what the loop served (``unrecorded``: served, not in the file)."""
        rows = self.rows
        part = int(self._hdr[H_PART])
        rot = {"part": part, "part_path": str(part_path(self.path, part))} if self.rotating else {}
        return {"path": str(self.path), **rot, "rows": rows, "served": self.n, "lost": self.lost,
                "unrecorded": self.n - rows, "events": self.events_written, "events_lost": int(self._hdr[H_EVENTS_LOST]),
                "failed": self.failed, "low_disk": self.low_disk,
                "writer": "thread" if self._proc is None else f"process {self._proc.pid}"}

    # ---------------------------------------------------------------- a writer thread
    def _writer(self) -> None:
        while not self._stop.wait(self.flush_s):
            self._file.write_new()

    def _write_new(self) -> None:
        """One step of a writer thread, here (tests step it by hand)."""
        if self._file is None:
            raise RuntimeError("a recorder whose writer is a process is not stepped by hand")
        self._file.write_new()

    def close(self) -> None:
        """The writer's last rows and the file closed (waits for the writer, at most WRITER_CLOSE_S)."""
        if self._closing:
            return
        self._closing = True
        if self._proc is None:
            self._stop.set()
            self._thread.join(timeout=10)
            self._file.close()
            return
        try:
            self._proc.stdin.write(b"FINISH\n")      # (then its stdin's end: its last step, and it exits)
            self._proc.stdin.close()
        except OSError:
            pass
        try:
            rc = self._proc.wait(WRITER_CLOSE_S)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            rc = self._proc.wait(5)
            self._why = f"the record's writer did not close the file within {WRITER_CLOSE_S:.0f} s"
            log.error("recorder: %s (%s): it is as last flushed", self._why, self.path)
        if rc != 0 and self.ring.failed_text() is None and self._why is None:
            self._why = f"the record's writer process ended (exit status {rc})"
            log.error("recorder: %s (%s)", self._why, self.path)
        self._proc.stdout.close()
