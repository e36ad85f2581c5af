"""Shared-memory primitives for processes on one host: a futex, a segment, a message ring.

Used by the shared-memory frame carrier (:mod:`drivers.transport.shm`) and by the controller
link's shared-memory lane (:mod:`hillink.protocol`, :mod:`gateway.link`); it lives here because
controllers may not import ``drivers`` and the drivers may not import the gateway.

Linux on x86-64 only: x86 keeps stores in order and loads in order, which is all a
single-writer ring needs (the data is written before the counter that publishes it, and read
after it); counters are aligned 8-byte words read and written whole through a ``memoryview``
cast to ``"Q"`` (``struct.pack_into`` zero-fills a field before writing it, so a reader could
see 0 in between).

Waiting (:meth:`MessageRing.wait`, the frame carrier's receive): spin calling ``sched_yield``
(the core goes to whichever process has work: on a 2-core VM three processes pass a message
around in about 2 us a hop) for ``spin_ns``, then sleep on a futex word with a bounded timeout;
the writer wakes sleepers it sees waiting. (A spin that adapts, short after a long wait, was
tried: on this VM waking a sleeping process on an idle vCPU takes 50-500 us, and realtime
lateness got worse; ``hil bench loop``, docs/per-sample-path.md.) A wake-up lost to the
reordering x86 allows between a writer's store and its next load costs at most that bound
(:data:`WAIT_CAP_S`), never a hang.
"""
from __future__ import annotations

import ctypes
import mmap
import os
import platform
import struct
import time

SYS_FUTEX = {"x86_64": 202}.get(platform.machine())
FUTEX_WAIT, FUTEX_WAKE = 0, 1
#: the longest single futex sleep, s
WAIT_CAP_S = 0.002
LINE = 64


def store_order_refusal() -> str | None:
    """None when this machine keeps stores in order (x86-64), as a reader of a ring without locks
    needs (the shm carrier, the lane, the record's writer process); else why not."""
    if platform.machine() not in ("x86_64", "AMD64"):
        return f"a ring read without locks relies on x86-64's store order; this machine is {platform.machine()}"
    return None


def runs_realtime(pid: int = 0) -> bool:
    """Whether process ``pid`` (0: this one) runs SCHED_FIFO or SCHED_RR (``SCHED_RESET_ON_FORK``,
    which ``chrt -R`` adds to the policy, ignored)."""
    return os.sched_getscheduler(pid) & ~os.SCHED_RESET_ON_FORK in (os.SCHED_FIFO, os.SCHED_RR)


def available() -> str | None:
    """None when shared memory works here, else why not."""
    if SYS_FUTEX is None:
        return f"shared memory needs Linux on x86-64; this is {platform.system()} {platform.machine()}"
    if not os.path.isdir("/dev/shm"):
        return "shared memory needs /dev/shm"
    return None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:          # someone else's process: alive
        return True
    return True


def reap_dead(owner_of, directory: str = "/dev/shm", prefix: str = "hil-") -> list[str]:
    """Remove the segments (and their ``.upN``/``.rdN`` lock files) in ``directory`` whose
    creating process is dead (a gateway killed with SIGKILL leaves its segments behind).
    ``owner_of(path, name)`` says which process made a segment (None: not ours to judge).
    Returns the paths removed. Run when a gateway starts, as its stale ipc endpoints are."""
    try:
        names = set(os.listdir(directory))
    except OSError:
        return []
    removed = []
    for name in sorted(names):
        if not name.startswith(prefix):
            continue
        base, dot, suffix = name.rpartition(".")
        path = os.path.join(directory, name)
        if dot and suffix[:2] in ("up", "rd") and suffix[2:].isdigit():
            if base not in names:                    # a lock file whose segment is gone
                try:
                    os.unlink(path)
                    removed.append(path)
                except OSError:
                    pass
            continue
        pid = owner_of(path, name)
        if pid is None or _alive(pid):
            continue
        for p in [path] + [f"{path}.{w}{i}" for w in ("up", "rd") for i in range(8)]:
            try:
                os.unlink(p)
                removed.append(p)
            except OSError:
                pass
    return removed


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class Futex:
    """FUTEX_WAIT / FUTEX_WAKE on an address in a shared mapping (not private: across processes)."""

    def __init__(self):
        self._libc = ctypes.CDLL(None, use_errno=True)
        self._libc.syscall.restype = ctypes.c_long
        self._ts = _Timespec(0, 0)
        self._ts_ref = ctypes.byref(self._ts)

    def wait(self, addr: ctypes.c_void_p, expected: int, timeout_s: float) -> None:
        """Sleep while the 32-bit word at ``addr`` holds ``expected`` (at most ``timeout_s``)."""
        t = min(max(timeout_s, 0.0), WAIT_CAP_S)
        self._ts.tv_sec = int(t)
        self._ts.tv_nsec = int((t - int(t)) * 1e9)
        self._libc.syscall(SYS_FUTEX, addr, FUTEX_WAIT, ctypes.c_uint32(expected & 0xFFFFFFFF), self._ts_ref, None, 0)

    def wake(self, addr: ctypes.c_void_p, n: int = 1 << 30) -> None:
        self._libc.syscall(SYS_FUTEX, addr, FUTEX_WAKE, n, None, None, 0)


class Segment:
    """A file in /dev/shm mapped shared: ``mm`` (bytes), ``u64`` (the same as 8-byte words),
    ``addr`` (its address, for futexes). The creator removes the file on :meth:`close`."""

    def __init__(self, path: str, size: int, create: bool):
        self.path, self.size, self.owner = path, size, create
        if create:
            if os.path.exists(path):
                os.unlink(path)
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
            os.ftruncate(fd, size)
        else:
            fd = os.open(path, os.O_RDWR)
            if os.fstat(fd).st_size < size:
                os.close(fd)
                raise FileNotFoundError(f"{path} is smaller than {size} bytes (not initialised yet)")
        self.fd = fd
        self.ino = os.fstat(fd).st_ino
        self.mm = mmap.mmap(fd, size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        self._c = (ctypes.c_char * size).from_buffer(self.mm)
        self.addr = ctypes.addressof(self._c)
        self.u64 = memoryview(self.mm).cast("Q")

    def word(self, offset: int) -> ctypes.c_void_p:
        return ctypes.c_void_p(self.addr + offset)

    def close(self) -> None:
        if self.mm is None:
            return
        self.u64.release()
        self._c = None
        try:
            self.mm.close()
        except BufferError:      # a view still held somewhere: the mapping goes with the process
            pass
        self.mm = None
        os.close(self.fd)
        if self.owner:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass


_LEN = struct.Struct("<I")


class MessageRing:
    """One writer, one reader, ``slots`` messages of at most ``slot_bytes - 4`` bytes each, at
    ``base`` in a segment: ``seq`` (messages written), the reader's waiting byte, the slots.

    The writer never waits: a reader more than ``slots`` messages behind has lost the oldest
    (:attr:`lost` counts them; the next read is the oldest still there)."""

    def __init__(self, seg: Segment, base: int, slots: int, slot_bytes: int, futex: Futex, from_start: bool = False):
        """``from_start``: the reader takes every message since the ring was made (a ring made
        for one session, read from its first message); else from what is written next."""
        self.seg, self.slots, self.slot_bytes, self.futex = seg, slots, slot_bytes, futex
        self.seq_i = base // 8
        self.wait_off = base + LINE
        self.data_off = base + 2 * LINE
        self.word = seg.word(base)
        self.r = 0 if from_start else seg.u64[self.seq_i]
        self.lost = 0

    @staticmethod
    def size(slots: int, slot_bytes: int) -> int:
        return 2 * LINE + slots * slot_bytes

    @property
    def max_message(self) -> int:
        return self.slot_bytes - _LEN.size

    def write(self, data: bytes) -> bool:
        """Publish one message; False (nothing written) when it is larger than a slot."""
        n = len(data)
        if n > self.slot_bytes - 4:
            return False
        seg = self.seg
        s = seg.u64[self.seq_i]
        off = self.data_off + (s % self.slots) * self.slot_bytes
        mm = seg.mm
        _LEN.pack_into(mm, off, n)
        mm[off + 4:off + 4 + n] = data
        seg.u64[self.seq_i] = s + 1
        if mm[self.wait_off]:
            self.futex.wake(self.word)
        return True

    def read(self) -> bytes | None:
        """The next message, or None when there is none (non-blocking)."""
        seg = self.seg
        w = seg.u64[self.seq_i]
        r = self.r
        if w == r:
            return None
        if w - r > self.slots:
            self.lost += w - r - self.slots
            r = w - self.slots
        off = self.data_off + (r % self.slots) * self.slot_bytes
        mm = seg.mm
        (n,) = _LEN.unpack_from(mm, off)
        data = mm[off + 4:off + 4 + min(n, self.slot_bytes - 4)]
        if seg.u64[self.seq_i] - r > self.slots:      # overwritten while it was read
            self.lost += 1
            self.r = r + 1
            return self.read()
        self.r = r + 1
        return data

    def pending(self) -> bool:
        return self.seg.u64[self.seq_i] != self.r

    def wait(self, timeout_s: float, spin_ns: int, also=None, also_every: int = 32) -> bool:
        """Wait until a message is there (True) or ``timeout_s`` passed (False): spin (yielding)
        for ``spin_ns``, then futex sleeps; ``also()``, if given, is looked at too, every
        ``also_every`` spins and after each sleep (another source of messages, slower to ask:
        True ends the wait)."""
        u64, i, r = self.seg.u64, self.seq_i, self.r
        if u64[i] != r:
            return True
        n = 0
        ns = time.monotonic_ns
        now = ns()
        end = now + int(timeout_s * 1e9)
        spin_end = now + spin_ns
        yield_ = os.sched_yield
        mm = self.seg.mm
        while True:
            if u64[i] != r:
                return True
            n += 1
            if also is not None and n % also_every == 1 and also():
                return True
            now = ns()
            if now >= end:
                return False
            if now < spin_end:
                yield_()
                continue
            n = 0
            mm[self.wait_off] = 1
            try:
                w = u64[i]
                if w != r:
                    return True
                self.futex.wait(self.word, w, (end - now) / 1e9)
            finally:
                mm[self.wait_off] = 0
