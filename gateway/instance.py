"""One gateway per rig: an advisory lock beside the gateway's endpoints.

A gateway takes ``<control endpoint>.lock`` (``fcntl.flock``, released by the kernel when the
process dies, however it dies) before it binds anything. A second gateway on the same endpoints
finds the lock held and is refused with the running one's PID and endpoints (read from the lock
file), so it never rebinds a running gateway's ipc paths. A lock that is free but whose file is
still there belongs to a dead gateway: its leftover ipc socket files are removed before binding.
At a clean stop the socket files and the lock file are removed.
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


class InstanceLock:
    def __init__(self, eps: Endpoints, rig_name: str):
        self.eps = eps
        self.rig_name = rig_name
        self.path = lock_path(eps)
        self._fd: int | None = None
        self.cleaned: list[str] = []

    def acquire(self) -> None:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                info = json.loads(os.read(fd, 4096) or b"{}")
            except ValueError:
                info = {}
            os.close(fd)
            raise GatewayRunning(
                f"a gateway is already running on rig {info.get('rig', self.rig_name)!r}: PID {info.get('pid', '?')}, "
                f"control {info.get('control', self.eps.control)}, status {info.get('status', self.eps.status)}, "
                f"observe {info.get('observe', self.eps.observe)} (stop it, or give this one other endpoints "
                f"with --set gateway.control=... )") from None
        # free: whatever ipc files are there are a dead gateway's
        for ep in (self.eps.control, self.eps.observe, self.eps.status):
            p = _ipc_path(ep)
            if p is not None and os.path.exists(p):
                try:
                    os.unlink(p)
                    self.cleaned.append(p)
                except OSError:
                    pass
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "rig": self.rig_name, "control": self.eps.control,
                                 "observe": self.eps.observe, "status": self.eps.status}).encode())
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
