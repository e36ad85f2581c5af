"""CURVE for the client end of the link (a controller, `hil status`, a scope on another machine):
the gateway's public key it checks, its own secret certificate, the key directory. The server end
(ZAP, the allowed clients, ``hil keys init``) is the gateway's, :mod:`gateway.curve`."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
import zmq.utils.z85

#: Z85 text of a CURVE public key: 40 characters.
KEY_CHARS = 40


def keys_dir() -> Path:
    """The key directory: ``$HIL_KEYS``, else ``~/.config/hil/keys``."""
    return Path(os.environ.get("HIL_KEYS") or Path.home() / ".config" / "hil" / "keys")


class CurveError(RuntimeError):
    """Keys missing, unreadable or not matching the rig file."""


@dataclass(frozen=True)
class CurveClient:
    """What a client needs to reach a CURVE endpoint: the server's public key (Z85) and its own
    secret certificate file."""

    server_public_key: str
    secret_file: str


def check_key(key: str, what: str) -> str:
    """``key`` if it is a CURVE public key (40 Z85 characters); else a ValueError naming ``what``."""
    if not isinstance(key, str) or len(key) != KEY_CHARS:
        raise ValueError(f"{what}: {key!r} is not a CURVE public key (40 Z85 characters, as `hil keys init` prints)")
    try:
        zmq.utils.z85.decode(key.encode())
    except Exception:
        raise ValueError(f"{what}: {key!r} is not Z85 text (as `hil keys init` prints)") from None
    return key


def load_secret(path: str, what: str) -> tuple[bytes, bytes]:
    """(public, secret) key of a certificate file; a missing or public-only one is a CurveError."""
    try:
        pub, sec = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise CurveError(f"{what} {path}: {exc}; make the keys with `hil keys init`") from None
    if sec is None:
        raise CurveError(f"{what} {path} holds no secret key (give the .key_secret file)")
    return pub, sec


def secure_client(sock: zmq.Socket, curve: CurveClient) -> None:
    """Make ``sock`` (before it connects) a CURVE client of the gateway whose key ``curve`` names."""
    pub, sec = load_secret(curve.secret_file, "client key")
    sock.curve_serverkey = curve.server_public_key.encode()
    sock.curve_publickey = pub
    sock.curve_secretkey = sec
