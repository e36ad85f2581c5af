"""Authenticated remote clients: ZeroMQ CURVE on the gateway's TCP endpoints, private ipc paths.

A gateway serving its control, status or observe endpoint on TCP serves it only with CURVE
(ZeroMQ's elliptic-curve encryption and authentication, RFC 26/CurveZMQ):

- ``hil keys init`` makes a key directory (mode 0700, default ``~/.config/hil/keys`` or
  ``$HIL_KEYS``) holding the gateway's key pair (``gateway.key``, ``gateway.key_secret``), a
  client's (``client.key``, ``client.key_secret``; more with ``--client NAME``), and
  ``clients/``, the public keys of the clients the gateway lets in (copy a lab member's
  ``NAME.key`` there to let them in, delete it to shut them out; a gateway reads the directory
  when it starts);
- the rig file names the gateway's public key, ``[gateway] curve_public_key = "..."`` (a client
  checks it is talking to that gateway, and the gateway checks its secret file matches it);
  ``curve_secret_file``, ``curve_clients_dir`` and ``client_secret_file`` default to the key
  directory's files;
- a client with no CURVE, or with a key not in ``clients/``, is refused in ZeroMQ's handshake
  (before any message reaches the gateway's handlers) and counted: ``hil status`` ->
  ``security.refused`` by reason (``unknown_key``: ZAP said no; ``handshake``: no or wrong
  mechanism), ``security.accepted``.

ipc endpoints are Unix sockets: whoever can open their directory can connect. They live in a
directory only the user can open (``<runtime dir>/hil-<uid>``, mode 0700,
:func:`hillink.protocol.runtime_dir`), and a gateway refuses to bind one elsewhere unless some
directory above it is private to the user (:func:`check_private_ipc`).
"""
from __future__ import annotations

import os
import shutil
import stat
import threading
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils.monitor import recv_monitor_message

from hillink.curve import CurveError, keys_dir, load_secret

#: The ZAP domain of the gateway's sockets (its allowed keys are configured for this domain).
ZAP_DOMAIN = "hil"


def init_keys(directory: str | Path | None = None, clients: tuple[str, ...] = ("client",), force: bool = False) -> dict:
    """Make the key directory (mode 0700): the gateway's key pair, each client's, ``clients/``
    with the clients' public keys. Existing gateway keys are kept unless ``force`` (a lab's
    clients know the public key; replacing it locks them out). Returns the public keys."""
    d = Path(directory) if directory else keys_dir()
    for name in clients:
        if not name or not all(c.isalnum() or c in "-_" for c in name) or name == "gateway":
            raise CurveError(f"client name {name!r}: letters, digits, '-' and '_' only, not 'gateway'")
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    cl = d / "clients"
    cl.mkdir(exist_ok=True)
    os.chmod(cl, 0o700)
    out = {"directory": str(d), "clients_dir": str(cl), "clients": {}}
    gw_pub, gw_sec = d / "gateway.key", d / "gateway.key_secret"
    if gw_sec.exists() and not force:
        out["gateway_kept"] = True
    else:
        zmq.auth.create_certificates(str(d), "gateway")
        out["gateway_kept"] = False
    os.chmod(gw_sec, 0o600)
    out["gateway_public_key"] = zmq.auth.load_certificate(str(gw_pub))[0].decode()
    for name in clients:
        if not (d / f"{name}.key_secret").exists() or force:
            zmq.auth.create_certificates(str(d), name)
        os.chmod(d / f"{name}.key_secret", 0o600)
        shutil.copyfile(d / f"{name}.key", cl / f"{name}.key")
        out["clients"][name] = zmq.auth.load_certificate(str(d / f"{name}.key"))[0].decode()
    return out


class _CountingAuthenticator(ThreadAuthenticator):
    """ZAP in a thread of the gateway (handshakes only, never per message), counting its answers."""

    def __init__(self, ctx):
        super().__init__(ctx)
        self.accepted = 0
        self.unknown_key = 0

    def _send_zap_reply(self, request_id, status_code, status_text, user_id="anonymous"):
        if status_code == b"200":
            self.accepted += 1
        else:
            self.unknown_key += 1
        super()._send_zap_reply(request_id, status_code, status_text, user_id)


_FAILED = (getattr(zmq, "EVENT_HANDSHAKE_FAILED_PROTOCOL", 0) | getattr(zmq, "EVENT_HANDSHAKE_FAILED_NO_DETAIL", 0)
           | getattr(zmq, "EVENT_HANDSHAKE_FAILED_AUTH", 0))


class CurveServer:
    """The gateway's side: its key pair (checked against the rig's ``curve_public_key``), the
    allowed clients' directory, the ZAP thread, and a monitor of failed handshakes."""

    def __init__(self, ctx: zmq.Context, public_key: str, secret_file: str, clients_dir: str):
        self.ctx = ctx
        pub, sec = load_secret(secret_file, "gateway key")
        if pub.decode() != public_key:
            raise CurveError(f"the rig names gateway.curve_public_key {public_key!r}, but {secret_file} holds the key "
                             f"pair of {pub.decode()!r}; put that public key in the rig file (or use the matching file)")
        if not os.path.isdir(clients_dir) or not any(Path(clients_dir).glob("*.key")):
            raise CurveError(f"no allowed client keys in {clients_dir} (copy a client's NAME.key there; "
                             "`hil keys init` makes one)")
        self._pub, self._sec = pub, sec
        self.clients_dir = clients_dir
        self.auth = _CountingAuthenticator(ctx)
        self.auth.start()
        self.auth.configure_curve(domain=ZAP_DOMAIN, location=clients_dir)
        self.handshake_failed = 0
        self._monitors: list[zmq.Socket] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def secure(self, sock: zmq.Socket) -> None:
        """Make ``sock`` (before it binds) a CURVE server that only the allowed clients reach."""
        sock.curve_secretkey = self._sec
        sock.curve_publickey = self._pub
        sock.curve_server = True
        sock.zap_domain = ZAP_DOMAIN.encode()
        if _FAILED:
            self._monitors.append(sock.get_monitor_socket(_FAILED))

    def start(self) -> None:
        if self._monitors and self._thread is None:
            self._thread = threading.Thread(target=self._watch, name="curve-monitor", daemon=True)
            self._thread.start()

    def _watch(self) -> None:
        poller = zmq.Poller()
        for m in self._monitors:
            poller.register(m, zmq.POLLIN)
        while not self._stop.is_set():
            for m, _ in poller.poll(200):
                try:
                    ev = recv_monitor_message(m, zmq.NOBLOCK)
                except zmq.ZMQError:
                    continue
                if ev["event"] & (_FAILED & ~getattr(zmq, "EVENT_HANDSHAKE_FAILED_AUTH", 0)):
                    self.handshake_failed += 1

    def status(self) -> dict:
        return {"curve": True, "accepted": self.auth.accepted,
                "refused": {"unknown_key": self.auth.unknown_key, "handshake": self.handshake_failed},
                "clients_dir": self.clients_dir}

    def stop(self, socks=()) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2)
        for s in socks:
            try:
                s.disable_monitor()
            except zmq.ZMQError:
                pass
        for m in self._monitors:
            m.close(0)
        self.auth.stop()


def _private(path: Path, uid: int) -> bool:
    try:
        st = path.stat()
    except OSError:
        return False
    return st.st_uid == uid and not st.st_mode & 0o077


def check_private_ipc(endpoint: str) -> None:
    """An ipc endpoint must be in a directory other users cannot open: its directory, or one above
    it, owned by this user with no group or other permissions. Raises with the fix otherwise."""
    if not endpoint.startswith("ipc://"):
        return
    path = Path(endpoint[len("ipc://"):]).absolute()
    uid = os.getuid()
    for d in path.parents:
        if _private(d, uid):
            return
    parent = path.parent
    try:
        mode = oct(stat.S_IMODE(parent.stat().st_mode))
    except OSError:
        mode = "missing"
    raise RuntimeError(f"ipc endpoint {endpoint}: its directory {parent} (mode {mode}) and those above it can be opened "
                       "by other users, who could then connect to the gateway; use a directory of mode 0700 "
                       "(the default endpoints are in one: leave gateway.control/observe/status unset)")
