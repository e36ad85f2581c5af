"""systemd's notify protocol (``sd_notify(3)``), for a gateway run as a ``Type=notify`` unit.

systemd hands a service the path of a datagram socket in ``NOTIFY_SOCKET`` (``@`` first: an
abstract socket) and, with ``WatchdogSec=``, the watchdog period in ``WATCHDOG_USEC`` (and the
pid it is for in ``WATCHDOG_PID``). The service sends newline-separated ``KEY=VALUE`` lines:
``READY=1`` once it serves, ``WATCHDOG=1`` at least once per period (we send twice per period,
as sd_watchdog_enabled(3) advises), ``STATUS=...`` a line ``systemctl status`` shows, and
``STOPPING=1`` when it shuts down. The protocol is the documented one, a few lines over a Unix
datagram socket; no library is needed for it.

Without ``NOTIFY_SOCKET`` (a gateway started by hand) :meth:`Notifier.from_env` is None and
nothing is sent. A send that fails is logged once and never raised: the sample loop pings the
watchdog, and a full or vanished socket must not stop it.
"""
from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger(__name__)


class Notifier:
    """One service's notify socket. ``watchdog_s``: the unit's watchdog period (None: no
    ``WatchdogSec``); :attr:`ping_every_s` is half of it."""

    def __init__(self, address: str, watchdog_s: float | None = None):
        if not address or address[0] not in "/@":
            raise ValueError(f"NOTIFY_SOCKET {address!r}: a path (/run/...) or an abstract name (@...)")
        self.address = "\0" + address[1:] if address[0] == "@" else address
        self.watchdog_s = watchdog_s
        self.ping_every_s = None if watchdog_s is None else watchdog_s / 2.0
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.setblocking(False)
        self.sent = 0
        self.failed = 0

    @classmethod
    def from_env(cls, env=None) -> "Notifier | None":
        """The notifier systemd asked for, or None (not run by systemd, or a watchdog for another pid)."""
        env = os.environ if env is None else env
        address = env.get("NOTIFY_SOCKET")
        if not address:
            return None
        if address[0] not in "/@":          # (systemd 254+ may hand out vsock:...: not spoken here)
            log.warning("NOTIFY_SOCKET=%s is not a Unix socket path or abstract name: no READY or watchdog pings "
                        "(use Type=simple, or a unit on this host)", address)
            return None
        usec, pid = env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID")
        watchdog_s = None
        if usec and (not pid or pid == str(os.getpid())):
            try:
                watchdog_s = int(usec) / 1e6 if int(usec) > 0 else None
            except ValueError:
                log.warning("WATCHDOG_USEC=%r is not a number of microseconds: no watchdog pings", usec)
        return cls(address, watchdog_s)

    def notify(self, *lines: str) -> bool:
        """Send ``KEY=VALUE`` lines as one datagram; False (logged the first time) if it failed."""
        try:
            self._sock.sendto("\n".join(lines).encode(), self.address)
        except OSError as exc:
            self.failed += 1
            if self.failed == 1:
                log.warning("sd_notify to %s failed: %s (further failures are counted, not logged)",
                            self.address.replace("\0", "@"), exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str) -> bool:
        return self.notify("READY=1", f"STATUS={status}", f"MAINPID={os.getpid()}")

    def ping(self, status: str | None = None) -> bool:
        """The watchdog's keep-alive (with a new status line, if given)."""
        return self.notify("WATCHDOG=1", f"STATUS={status}") if status else self.notify("WATCHDOG=1")

    def stopping(self, status: str) -> bool:
        return self.notify("STOPPING=1", f"STATUS={status}")

    def close(self) -> None:
        self._sock.close()


__all__ = ["Notifier"]
