"""Transports: the carrier between the gateway and the device nodes, chosen by the rig file.

``[transport]`` of a rig description::

    carrier = "can"                 # "can" (python-can) or "zmq"
    interface = "socketcan"         # any python-can interface: socketcan, virtual, udp_multicast, ...
    channel = "can0"                # interface channel (udp_multicast: the IPv4 multicast group)
    port = 43113                    # udp_multicast only
    multicast_interface = "127.0.0.1"  # udp_multicast only: keep the stand-in bus on this host
    bitrate = 1000000               # bit/s, for bus-load figures (socketcan sets it with `ip link`)

    carrier = "zmq"
    down = "ipc:///tmp/hil-cnc-down"   # gateway -> nodes
    up = "ipc:///tmp/hil-cnc-up"       # nodes -> gateway

    carrier = "shm"                 # device nodes on the gateway's host (virtual rigs), Linux x86-64
    name = "hil-cnc"                # the segment /dev/shm/<name> (default: hil-<rig name>)
    spin_us = 300                   # a receive spins (yielding its core) this long before it sleeps
                                    # (default 300 us; a node at SCHED_FIFO/RR 50 us)

Any carrier::

    wait = "sleep"                  # how the processes on this host wait (the default), or "spin"

``wait``: ``"sleep"`` (the default, a shared machine): a waiting process spins briefly (the shm
carrier's ``spin_us``, the controller lane's 300 us, the realtime clock's last 200 us before a
slot), then sleeps, and waking it costs 50-500 us on a VM. ``"spin"``: none of them ever sleeps;
the gateway's realtime clock, the shm carrier's readers (gateway and nodes: ``spin_us`` is then
:data:`SPIN_ALWAYS_US`) and both ends of the controller's lane each keep a core busy, yielding it
to whatever else is runnable. For cores given to the loop (``hil bench loop --pin``: the gateway
on one, the node and the controller on another).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..config import Section
from ..errors import ConfigError
from .base import Frame, Transport
from .can import CanTransport
from .shm import RT_NODE_SPIN_US, SPIN_US, ShmTransport, check_name
from .zmq import ZmqTransport

CARRIERS = ("can", "zmq", "shm")
WAITS = ("sleep", "spin")
#: the shm carrier's spin with ``wait = "spin"`` (its range's top: longer than any receive waits)
SPIN_ALWAYS_US = 100_000.0


@dataclass(frozen=True)
class TransportConfig:
    carrier: str = "can"
    interface: str = "virtual"
    channel: str = "hil"
    port: int | None = None
    multicast_interface: str = "127.0.0.1"
    bitrate: int = 1_000_000
    down: str = ""
    up: str = ""
    options: dict[str, Any] = field(default_factory=dict)
    name: str = ""
    spin_us: float | None = None      # None: SPIN_US, a node at a realtime policy RT_NODE_SPIN_US
    wait: str = "sleep"

    @property
    def spinning(self) -> bool:
        """``wait = "spin"``: no process of the loop sleeps while it waits (module docstring)."""
        return self.wait == "spin"

    @classmethod
    def from_section(cls, sec: Section) -> "TransportConfig":
        carrier = sec.get_str("carrier", "can", choices=CARRIERS)
        wait = sec.get_str("wait", "sleep", choices=WAITS)
        bitrate = sec.get_int("bitrate", 1_000_000, minval=10_000, maxval=8_000_000)
        if carrier == "can":
            interface = sec.get_str("interface")
            channel = sec.get_str("channel")
            port = sec.get_int("port", None, minval=1024, maxval=65535) if interface == "udp_multicast" else None
            mif = sec.get_str("multicast_interface", "127.0.0.1") if interface == "udp_multicast" else ""
            opts = sec.get_any("options", {})
            if not isinstance(opts, dict):
                raise ConfigError(sec.key("options"), "expected a table of extra python-can arguments")
            sec.finish()
            return cls("can", interface, channel, port, mif, bitrate, options=dict(opts), wait=wait)
        if carrier == "shm":
            name = sec.get_str("name", "")        # default: hil-<rig name> (filled in by the rig loader)
            try:
                if name:
                    check_name(name)
            except ValueError as exc:
                raise ConfigError(sec.key("name"), str(exc)) from None
            spin = sec.get_float("spin_us", None, minval=0.0, maxval=SPIN_ALWAYS_US) if sec.has("spin_us") else None
            if wait == "spin" and sec.has("spin_us"):
                raise ConfigError(sec.key("spin_us"), f"{spin:g} us is not used with wait = \"spin\" (the readers never sleep); "
                                                      "give one of them")
            sec.finish()
            return cls("shm", interface="", channel="", bitrate=bitrate, name=name,
                       spin_us=SPIN_ALWAYS_US if wait == "spin" else spin, wait=wait)
        down = sec.get_str("down")
        up = sec.get_str("up")
        for k, v in (("down", down), ("up", up)):
            if not v.startswith(("ipc://", "tcp://", "inproc://")):
                raise ConfigError(sec.key(k), f"{v!r} is not a ZeroMQ endpoint; allowed: ipc://PATH, tcp://HOST:PORT, inproc://NAME")
            if v.startswith("tcp://*") or v.startswith("tcp://0.0.0.0"):
                raise ConfigError(sec.key(k), f"{v!r} listens on all interfaces; name an address (tcp://127.0.0.1:PORT)")
        sec.finish()
        return cls("zmq", bitrate=bitrate, down=down, up=up, wait=wait)

    def describe(self) -> dict[str, Any]:
        w = {"wait": self.wait} if self.spinning else {}
        if self.carrier == "zmq":
            return {"carrier": "zmq", "down": self.down, "up": self.up, "bitrate": self.bitrate, **w}
        if self.carrier == "shm":
            # (no spin_us unless the rig set one: the default, SPIN_US and a realtime node's
            # RT_NODE_SPIN_US, is no one number, and what is shown loads back as a rig)
            spin = {} if self.spin_us is None else {"spin_us": self.spin_us}
            return {"carrier": "shm", "name": self.name, **spin, "bitrate": self.bitrate, **w}
        d = {"carrier": "can", "interface": self.interface, "channel": self.channel, "bitrate": self.bitrate, **w}
        if self.port is not None:
            d["port"] = self.port
            d["multicast_interface"] = self.multicast_interface
        if self.options:
            d["options"] = dict(self.options)
        return d


def can_standin(group: str, port: int) -> list[str]:
    """``--set`` values that put a virtual rig's frames on the CAN stand-in (python-can's
    udp_multicast on this host, ``group``:``port``) instead of its shared-memory carrier: the
    python-can code path a real SocketCAN bus takes."""
    return ['transport.carrier="can"', 'transport.interface="udp_multicast"', f'transport.channel="{group}"',
            f"transport.port={port}", 'transport.multicast_interface="127.0.0.1"']


def open_transport(cfg: TransportConfig, role: str = "master") -> Transport:
    """Open the carrier ``cfg`` describes; ``role`` matters for ZeroMQ (master binds, node connects)."""
    if cfg.carrier == "zmq":
        return ZmqTransport(cfg.down, cfg.up, role=role)
    if cfg.carrier == "shm":
        return ShmTransport(cfg.name, role=role, spin_us=cfg.spin_us)
    opts = dict(cfg.options)
    if cfg.port is not None:
        opts["port"] = cfg.port
    return CanTransport(cfg.interface, cfg.channel, multicast_interface=cfg.multicast_interface or None, **opts)


__all__ = ["SPIN_ALWAYS_US", "WAITS", "can_standin", "Frame", "Transport", "CanTransport", "ZmqTransport", "ShmTransport", "TransportConfig", "open_transport", "CARRIERS"]
