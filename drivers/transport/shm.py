"""Shared-memory carrier, for device nodes on the gateway's own host (virtual rigs).

The same frames as on CAN (an 11-bit id and 0-8 data bytes), through one shared-memory segment
``/dev/shm/<name>`` instead of a socket: no system call on a frame's way, and none on the
receiver's either while it spins. Linux on x86-64 only (the ring relies on x86's ordering of
stores; see *Memory order* below).

Layout (every counter 8 bytes, each in its own 64-byte line)::

    header   magic "HILSHM1\\0", version, ring capacity (frames), up rings, readers of the down ring;
             the up doorbell (8 bytes at 32: bumped by every node after it writes) and the master's
             waiting byte (at 40)
    down     the master's ring (SYNC and commands): one writer, up to READERS readers
    up[i]    one ring per node process (measurements, heartbeats): one writer, the master reads

A ring is ``seq`` (frames written so far, the futex word is its low 32 bits), one ``waiting``
word per reader, and ``CAPACITY`` slots of 16 bytes: id (2), length (1), spare (1), data (8).
A writer never waits for its readers, as on a bus: it fills the slot ``seq % CAPACITY``, then
stores ``seq + 1`` (the frames of one :meth:`ShmTransport.send_many` are published by one store,
so a node's answers to one SYNC wake the gateway once). A reader that fell ``CAPACITY`` frames
behind (it stalled) has lost the oldest: it skips to the oldest slot still there and hands up one
error :class:`~drivers.transport.base.Frame` saying how many were lost (the dispatcher counts it).

Waiting: a reader checks ``seq``; while nothing is new it spins for up to ``spin_us`` calling
``sched_yield`` (so a spinning process gives its core to the one with work: on this 2-core VM three
spinning processes pass a frame around in ~2 us a hop), then sets
its ``waiting`` word and sleeps on the futex (``FUTEX_WAIT`` on ``seq``, on the up doorbell for
the master); a writer that sees a ``waiting`` word set wakes the sleepers (``FUTEX_WAKE``). Each sleep is bounded (2 ms): a wake-up lost to the store/load reordering
x86 allows between the writer's ``seq`` store and its ``waiting`` load costs at most that, never a
hang.

Memory order: x86-64 keeps stores in order (slot before ``seq``) and loads in order (``seq``
before slot), which is all the ring needs; the counters are aligned 8-byte words stored and loaded
with one instruction, through a ``memoryview`` cast to ``"Q"`` (not ``struct.pack_into``: it
zero-fills the field before it writes the value, so a reader could see 0 in between). Not for
other architectures.

Attach: the master (the gateway) creates the segment afresh and removes it on close. A node
attaches to the segment when it exists (waiting for it while it does not), claims a free up ring
with an ``flock`` on ``/dev/shm/<name>.up<i>`` (held while the process lives, so a dead node's ring is
free again), and claims a reader slot the same way. A node that hears nothing for a while checks
whether the master made a new segment (a restarted gateway) and attaches to that.
"""
from __future__ import annotations

import ctypes
import errno
import fcntl
import mmap
import os
import struct
import time
from collections import deque

from hilconf.shm import WAIT_CAP_S as _WAIT_CAP_S
from hilconf.shm import Futex, available, reap_dead, runs_realtime

from ..errors import TransportError
from .base import Frame, Transport, check_outgoing

#: how long a receive spins before it sleeps by default, us (``transport.spin_us`` sets every
#: reader's): the gateway's, and a node's at normal priority. A node answers a SYNC in 39-112 us
#: here, and a reader that slept before a frame came wakes 45-500 us later (``hil bench loop
#: --duration 20``, normal priority, interleaved on 2026-12-22, the gateway at 50 us: 108-156
#: skipped slots and 330-407 late commands; at 300 us: 14-16 and 16-41)
SPIN_US = 300.0
#: a node's while it runs SCHED_FIFO or SCHED_RR (re-read once a second), us: a realtime spinner is
#: not preempted, and a node spinning 300 us beside a SCHED_FIFO controller left its core ~10 %
#: idle; it was then kept off it for ~50 ms once a second (most likely Linux's fair server giving a
#: starved normal-class task its share, not confirmed): a spurious ``stale_sensor``. At 50 us the
#: core was 19.5-19.8 % idle and nothing stalled (docs/lab-pc.md)
RT_NODE_SPIN_US = 50.0

MAGIC = b"HILSHM1\0"
VERSION = 1
#: frames per ring: at 5 frames per 1 ms sample, 200 ms of traffic a stalled reader may fall behind
CAPACITY = 1024
#: node processes that may attach (one up ring each), and readers of the down ring
UP_RINGS = 4
READERS = 4
LINE = 64
SLOT = 16
_REATTACH_IDLE_S = 0.5       # a node that heard nothing this long checks for a new segment

_SLOT = struct.Struct("<HBx8s")
_HEADER = struct.Struct("<8sIIIIi")     # magic, version, capacity, up rings, readers, creator pid
_DOORBELL = 32               # in the header line: the up doorbell, then the master's waiting byte
_MASTER_WAITING = 40

def _ring_size() -> int:
    return LINE + LINE * READERS + CAPACITY * SLOT


def segment_size() -> int:
    return LINE + _ring_size() * (1 + UP_RINGS)


def shm_path(name: str) -> str:
    return f"/dev/shm/{name}"


def segment_owner(path: str, name: str) -> int | None:
    """The pid that made a segment of this carrier or a controller lane (for :func:`reap_stale`)."""
    if ".new-" in name:                                  # a segment still being made
        tail = name.rsplit("-", 1)[1]
        return int(tail) if tail.isdigit() else None
    if name.startswith("hil-lane-"):                     # hil-lane-<endpoint>-<pid>-<n>
        parts = name.rsplit("-", 2)
        return int(parts[1]) if len(parts) == 3 and parts[1].isdigit() else None
    try:
        with open(path, "rb") as f:
            head = f.read(_HEADER.size)
    except OSError:
        return None
    if len(head) < _HEADER.size or head[:8] != MAGIC:
        return None
    return _HEADER.unpack(head)[5] or None


def reap_stale() -> list[str]:
    """Remove the carrier segments and controller lanes of processes that died without closing
    them (a gateway killed with SIGKILL); the gateway runs it when it starts."""
    return reap_dead(segment_owner)


def check_name(name: str) -> str:
    if not name or len(name) > 100 or not all(c.isalnum() or c in "-_." for c in name) or name.startswith("."):
        raise ValueError(f"shm name {name!r}: 1-100 letters, digits, '-', '_' or '.' (a file in /dev/shm), not starting with '.'")
    return name


class _Ring:
    """One ring in the mapping at ``base``; ``seq`` at ``base``, the waiting words after it."""

    def __init__(self, mm: mmap.mmap, base: int, addr: int):
        self.mm = mm
        self.seq_off = base
        self.seq_i = base // 8                        # in the 8-byte view
        self.wait_off = base + LINE
        self.slots_off = base + LINE + LINE * READERS
        self.futex = ctypes.c_void_p(addr + base)      # the low 32 bits of seq (little-endian)

    def seq(self) -> int:
        return memoryview(self.mm).cast("Q")[self.seq_i]


class ShmTransport(Transport):
    """One side of the shared-memory carrier: ``role`` ``"master"`` (the gateway: creates the
    segment, writes the down ring, reads every up ring) or ``"node"`` (attaches, writes its own up
    ring, reads the down ring). ``spin_us``: how long a receive spins before it sleeps (None:
    :data:`SPIN_US`, and for a node :data:`RT_NODE_SPIN_US` while it runs at a realtime policy)."""

    def __init__(self, name: str, role: str = "master", spin_us: float | None = None, attach_timeout_s: float = 0.0):
        if role not in ("master", "node"):
            raise ValueError(f"role {role!r} is not allowed; allowed: master, node")
        why = available()
        if why is not None:
            raise TransportError(f"the shm carrier cannot run here: {why}")
        self.name = check_name(name)
        self.role = role
        self.path = shm_path(name)
        self.description = f"shm:{role}:{name}"
        self._auto_spin = spin_us is None and role == "node"      # by the node's policy (recv)
        self._policy_at_ns = 0
        self.spin_ns = int((SPIN_US if spin_us is None else spin_us) * 1000)
        self._futex = Futex()
        self._mm: mmap.mmap | None = None
        self._u64 = None
        self._fd = -1
        self._locks: list[int] = []
        self._closed = False
        self._pending: deque = deque()   # frames read but not yet handed up, oldest first
        self._r_up = [0] * UP_RINGS      # the master's read position in each up ring
        self._r_down = 0
        self._heard_ns = 0               # a node: when it last heard a frame (or last looked for a new segment)
        self.lost = 0
        if role == "master":
            self._create()
        else:
            self._attach(attach_timeout_s)

    # ------------------------------------------------------------------ set-up
    def _map(self, fd: int) -> None:
        self._mm = mmap.mmap(fd, segment_size(), mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        buf = (ctypes.c_char * segment_size()).from_buffer(self._mm)
        self._buf_ref = buf
        addr = ctypes.addressof(buf)
        self._doorbell = ctypes.c_void_p(addr + _DOORBELL)
        self._u64 = memoryview(self._mm).cast("Q")    # the counters, one aligned load/store each
        rs = _ring_size()
        self.down = _Ring(self._mm, LINE, addr)
        self.ups = [_Ring(self._mm, LINE + rs * (1 + i), addr) for i in range(UP_RINGS)]
        self._down_only = ((self.down, -1),)
        self._up_all = tuple((u, i) for i, u in enumerate(self.ups))

    def _create(self) -> None:
        # made whole under a temporary name, then renamed into place (atomic): a node never
        # attaches to a segment whose header is not written yet; a dead master's is replaced
        tmp = f"{self.path}.new-{os.getpid()}"
        try:
            fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o600)
        except OSError as exc:
            raise TransportError(f"cannot create the shm segment {self.path}: {exc}") from exc
        self._fd = fd
        os.ftruncate(fd, segment_size())
        self._map(fd)
        _HEADER.pack_into(self._mm, 0, MAGIC, VERSION, CAPACITY, UP_RINGS, READERS, os.getpid())
        os.rename(tmp, self.path)
        self._ino = os.fstat(fd).st_ino
        self._reader = None

    def _attach(self, timeout_s: float) -> None:
        t_end = time.monotonic() + timeout_s
        while True:
            try:
                fd = os.open(self.path, os.O_RDWR)
                if os.fstat(fd).st_size >= segment_size():
                    break
                os.close(fd)
            except FileNotFoundError:
                pass
            if time.monotonic() >= t_end:
                self._fd = -1
                self._mm = None
                self._ino = None
                self._up = None
                self._reader = None
                return                              # not there yet: recv looks again when idle
            time.sleep(0.01)
        hdr = _HEADER.unpack_from(os.pread(fd, _HEADER.size, 0))
        if hdr[:5] != (MAGIC, VERSION, CAPACITY, UP_RINGS, READERS):
            os.close(fd)
            raise TransportError(f"{self.path} is not a HIL shm segment of this version ({hdr[0]!r} v{hdr[1]})")
        self._fd = fd
        self._ino = os.fstat(fd).st_ino
        self._map(fd)
        for lk in self._locks:
            os.close(lk)
        self._locks = []
        self._up = self._claim("up", UP_RINGS)
        self._reader = self._claim("rd", READERS)
        self._r_down = self.down.seq()               # a node hears what is sent from now on

    def _claim(self, what: str, n: int) -> int:
        for i in range(n):
            lk = os.open(f"{self.path}.{what}{i}", os.O_RDWR | os.O_CREAT, 0o600)
            try:
                fcntl.flock(lk, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(lk)
                continue
            self._locks.append(lk)
            return i
        raise TransportError(f"{self.path}: all {n} {'up rings' if what == 'up' else 'reader slots'} are taken "
                             f"(at most {n} node processes attach to one shm carrier)")

    def _reattach_if_new(self) -> None:
        """A node: attach to the master's segment if it (re)appeared."""
        try:
            ino = os.stat(self.path).st_ino
        except FileNotFoundError:
            return
        if ino != self._ino:
            self._release_map()
            self._attach(0.0)

    def _release_map(self) -> None:
        if self._mm is not None:
            self.down = None
            self.ups = []
            self._buf_ref = None
            self._doorbell = None
            self._u64.release()
            self._u64 = None
            try:
                self._mm.close()
            except BufferError:
                pass
            self._mm = None
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    @property
    def attached(self) -> bool:
        return self._mm is not None

    # ------------------------------------------------------------------ send
    def _ring_out(self) -> _Ring | None:
        if self._mm is None:
            return None
        return self.down if self.role == "master" else self.ups[self._up]

    def send(self, arbitration_id: int, data: bytes) -> None:
        check_outgoing(arbitration_id, data)
        ring = self._ring_out()
        if ring is None:
            return                                   # no master yet: the frame is lost, as on an idle bus
        u64 = self._u64
        s = u64[ring.seq_i]
        _SLOT.pack_into(self._mm, ring.slots_off + (s % CAPACITY) * SLOT, arbitration_id, len(data), data)
        u64[ring.seq_i] = s + 1
        self._wake(ring)

    def send_many(self, frames) -> None:
        """Several frames, published together (the reader wakes once for all of them)."""
        ring = self._ring_out()
        if ring is None:
            return
        mm, u64 = self._mm, self._u64
        s0 = s = u64[ring.seq_i]
        for fid, data in frames:
            check_outgoing(fid, data)
            _SLOT.pack_into(mm, ring.slots_off + (s % CAPACITY) * SLOT, fid, len(data), data)
            s += 1
        if s != s0:
            u64[ring.seq_i] = s
            self._wake(ring)

    def _wake(self, ring: _Ring) -> None:
        mm = self._mm
        if self.role == "node":                      # the master sleeps on the up doorbell
            self._u64[_DOORBELL // 8] += 1
            if mm[_MASTER_WAITING]:
                self._futex.wake(self._doorbell, 1)
            return
        off = ring.wait_off
        for i in range(READERS):
            if mm[off + i * LINE]:
                self._futex.wake(ring.futex)
                return

    # ------------------------------------------------------------------ receive
    def _take(self) -> bool:
        """Move what is new in the ring(s) this side reads into ``_pending``; True if anything."""
        mm, u64 = self._mm, self._u64
        if mm is None:
            return False
        if self.role == "node":
            rings = self._down_only
        else:
            rings = self._up_all
        got = False
        r_up = self._r_up
        for ring, i in rings:
            r = self._r_down if i < 0 else r_up[i]
            w = u64[ring.seq_i]
            if w == r:
                continue
            if w - r > CAPACITY:
                lost = w - r - CAPACITY
                self.lost += lost
                self._pending.append(Frame(-1, b"", 0.0, False, f"shm ring overrun: {lost} frame(s) lost (the reader fell "
                                                                f"more than {CAPACITY} frames behind)"))
                r = w - CAPACITY
            base = ring.slots_off
            for s in range(r, w):
                fid, n, data = _SLOT.unpack_from(mm, base + (s % CAPACITY) * SLOT)
                self._pending.append((fid, data[:n]))
            if u64[ring.seq_i] - r > CAPACITY:    # overwritten while read
                self._pending.append(Frame(-1, b"", 0.0, False, "shm ring overrun while reading: frames may be torn"))
            if i < 0:
                self._r_down = w
            else:
                self._r_up[i] = w
            got = True
        return got

    def _sleep_on(self, timeout_s: float) -> None:
        """Sleep until a writer wakes us or ``timeout_s`` (at most the cap) passes."""
        mm = self._mm
        if mm is None:
            time.sleep(min(timeout_s, 0.01))
            return
        if self.role == "node":
            flag, word = self.down.wait_off + self._reader * LINE, self.down.futex
        else:
            flag, word = _MASTER_WAITING, self._doorbell
        mm[flag] = 1
        try:
            # the value the futex must still hold to sleep: read before looking at the rings, so
            # a frame written after the look changes it (and one written before is seen)
            expect = self._u64[self.down.seq_i if self.role == "node" else _DOORBELL // 8] & 0xFFFFFFFF
            if not self._take():
                self._futex.wait(word, expect, timeout_s)
        finally:
            mm[flag] = 0

    def recv(self, timeout_s: float | None = 0.0) -> Frame | None:
        pend = self._pending
        if pend or self._take():
            f = pend.popleft()
            return f if isinstance(f, Frame) else Frame(f[0], f[1])
        if timeout_s is not None and timeout_s <= 0:
            return None
        if self.role == "node" and not self._heard_ns:
            self._heard_ns = time.monotonic_ns()
        ns = time.monotonic_ns
        now = ns()
        end = None if timeout_s is None else now + int(timeout_s * 1e9)
        if self._auto_spin and now >= self._policy_at_ns:     # (one system call a second)
            self._policy_at_ns = now + 1_000_000_000
            self.spin_ns = int((RT_NODE_SPIN_US if runs_realtime() else SPIN_US) * 1000)
        spin_end = now + self.spin_ns
        yield_ = os.sched_yield
        while True:
            if pend or self._take():
                if self.role == "node":
                    self._heard_ns = ns()
                f = pend.popleft()
                return f if isinstance(f, Frame) else Frame(f[0], f[1])
            now = ns()
            if end is not None and now >= end:
                return None
            # a node with no segment, or idle this long, looks for a (new) master's segment before
            # it spins on (a spin longer than the receive's time-out, transport.wait = "spin",
            # would otherwise never look); with none, there is nothing to spin for: it sleeps
            if self.role == "node" and (self._mm is None or now - self._heard_ns > _REATTACH_IDLE_S * 1e9):
                self._heard_ns = now                 # (looked again after another idle spell)
                self._reattach_if_new()
            if now < spin_end and self._mm is not None:
                yield_()
                continue
            left = _WAIT_CAP_S if end is None else (end - now) / 1e9
            self._sleep_on(left)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._release_map()
        for lk in self._locks:
            os.close(lk)
        self._locks = []
        if self.role == "master":
            try:                                     # ours still (not a newer master's that replaced it)
                mine = os.stat(self.path).st_ino == self._ino
            except FileNotFoundError:
                mine = False
            paths = [f"{self.path}.{w}{i}" for w in ("up", "rd") for i in range(max(UP_RINGS, READERS))]
            for p in ([self.path] + paths) if mine else []:
                try:
                    os.unlink(p)
                except FileNotFoundError:
                    pass
                except OSError as exc:
                    if exc.errno != errno.ENOENT:
                        raise
