"""One gateway per rig: an advisory lock beside the gateway's endpoints.

A gateway takes ``<control endpoint>.lock`` (``fcntl.flock``, released by the kernel when the
process dies, however it dies) before it binds anything. A second gateway on the same endpoints
finds the lock held and is refused with the running one's PID and endpoints (read from the lock
file), so it never rebinds a running gateway's ipc paths. A lock that is free but whose file is
still there belongs to a dead gateway: its leftover ipc socket files are removed before binding.
At a clean stop the socket files and the lock file are removed.

The bus is locked too (``hil-bus-<carrier and channel>.lock`` in the runtime directory): a second
gateway given other endpoints but the same device bus (the shared-memory segment's name, the CAN
interface and channel, the ZeroMQ bridge's endpoint) is refused the same way, before it could
take over, or unlink, the first one's segment.
"""
from __future__ import annotations

import fcntl
import json
import os
import re

from hillink.protocol import Endpoints, runtime_dir


class GatewayRunning(RuntimeError):
    """Another gateway holds this rig's endpoints."""


def _ipc_path(ep: str) -> str | None:
    return ep[len("ipc://"):] if ep.startswith("ipc://") else None


def lock_path(eps: Endpoints) -> str:
    p = _ipc_path(eps.control)
    if p is not None:
        return p + ".lock"
    return os.path.join(runtime_dir(), "hil-" + re.sub(r"[^A-Za-z0-9.-]+", "_", eps.control) + ".lock")


def bus_key(transport) -> str:
    """What names a device bus (a ``drivers.transport.TransportConfig``): one gateway per bus."""
    t = transport
    if t.carrier == "shm":
        return f"shm:{t.name}"
    if t.carrier == "zmq":
        return f"zmq:{t.down}"
    return f"can:{t.interface}:{t.channel}" + (f":{t.port}" if t.port is not None else "")


def bus_lock_path(key: str) -> str:
    return os.path.join(runtime_dir(), "hil-bus-" + re.sub(r"[^A-Za-z0-9.-]+", "_", key)[:150] + ".lock")


def _take(path: str) -> tuple[int, dict | None]:
    """(descriptor, None) with ``path`` locked, or (-1, what its holder wrote) when it is held."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            info = json.loads(os.read(fd, 4096) or b"{}")
        except ValueError:
            info = {}
        os.close(fd)
        return -1, info
    return fd, None


class InstanceLock:
    """``bus``: the rig's device bus (``bus_key``), locked beside the endpoints (None: not)."""

    def __init__(self, eps: Endpoints, rig_name: str, bus: str | None = None):
        self.eps = eps
        self.rig_name = rig_name
        self.path = lock_path(eps)
        self.bus = bus
        self.bus_path = bus_lock_path(bus) if bus else None
        self._fd: int | None = None
        self._bus_fd: int | None = None
        self.cleaned: list[str] = []

    def _running(self, info: dict, why: str) -> GatewayRunning:
        return GatewayRunning(
            f"a gateway is already running {why} (rig {info.get('rig', self.rig_name)!r}): PID {info.get('pid', '?')}, "
            f"control {info.get('control', self.eps.control)}, status {info.get('status', self.eps.status)}, "
            f"observe {info.get('observe', self.eps.observe)}, bus {info.get('bus', self.bus)} (stop it, or give this "
            f"one other endpoints with --set gateway.control=... and another bus)")

    def acquire(self) -> None:
        fd, info = _take(self.path)
        if info is not None:
            raise self._running(info, "on these endpoints")
        if self.bus_path is not None:
            bfd, info = _take(self.bus_path)
            if info is not None:
                os.close(fd)
                raise self._running(info, f"on this device bus ({self.bus})")
            self._bus_fd = bfd
        # free: whatever ipc files are there are a dead gateway's
        for ep in (self.eps.control, self.eps.observe, self.eps.status):
            p = _ipc_path(ep)
            if p is not None and os.path.exists(p):
                try:
                    os.unlink(p)
                    self.cleaned.append(p)
                except OSError:
                    pass
        me = json.dumps({"pid": os.getpid(), "rig": self.rig_name, "control": self.eps.control,
                         "observe": self.eps.observe, "status": self.eps.status, "bus": self.bus}).encode()
        for d in (fd, self._bus_fd):
            if d is not None:
                os.ftruncate(d, 0)
                os.write(d, me)
        self._fd = fd

    def release(self) -> None:
        if self._fd is None:
            return
        for ep in (self.eps.control, self.eps.observe, self.eps.status):
            p = _ipc_path(ep)
            if p is not None:
                try:
                    os.unlink(p)
                except OSError:
                    pass
        try:
            os.unlink(self.path)
        except OSError:
            pass
        os.close(self._fd)          # closing the descriptor releases the lock
        self._fd = None
        if self._bus_fd is not None:
            try:
                os.unlink(self.bus_path)
            except OSError:
                pass
            os.close(self._bus_fd)
            self._bus_fd = None
