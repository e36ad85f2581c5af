"""The controller link: a versioned protocol over ZeroMQ that both ends speak, and the client end
(:class:`GatewayClient`) controllers use. The gateway's end is :mod:`gateway.link`; ``controllers/``
imports this package and never the gateway (``tests/unit/test_imports.py``).

Sockets (endpoints from the rig's ``[gateway]`` table, default ``ipc://`` paths named after the rig):

- ``control``: the gateway binds a ROUTER; a controller connects a DEALER. Messages are msgpack
  maps, every one carrying ``"v": PROTOCOL_VERSION`` and ``"type"``:

  controller -> gateway
    ``hello``    ``{name, role: "controller"|"observer", outputs: [names] (default: all),
                 trace?: [names], lane?: true}``: up to ``MAX_TRACE`` names (``[A-Za-z0-9_.]``, at
                 most 40 characters, units in the name) of the controller's own values it sends
                 with each command, recorded beside the sample (``/controller`` in the record);
                 ``lane``: the controller runs on the gateway's host and asks for a shared-memory
                 lane (:class:`Lane`)
    ``command``  ``{k, u: [volts in output order] | {name: volts}, d?: [one number per trace
                 name]}``: the answer to ``sample`` k; a bad ``d`` is refused (an ``error`` with
                 ``refused: "trace"``) without refusing the command
    ``bye``      ``{error?: text}``: ``error``: the controller failed (its step raised, say): the
                 gateway latches ``controller_error`` (every output safe) and says why
  gateway -> controller
    ``welcome``  ``{rig: RigInfo.to_dict(), lane?: PATH}``: signals and outputs with units and
                 limits; ``lane``: the shared-memory lane granted: from now on the samples (and
                 the refusals of commands) come through it, and the commands go back through it;
                 hello and bye stay on the socket
    ``sample``   ``{k, t, x: [values in signal order], faults: [latched fault names],
                 a: [the volts the DACs held over the previous period, output order],
                 age?: [per signal, samples since its value was measured: 0 = answered this
                 SYNC, nil = never]}``; ``age`` is there only when some input did not answer
                 this SYNC in time (its value is then the last one received)
    ``error``    ``{reason, refused: the offending message's type, k?, code?}``: nothing was
                 changed; ``code: "late"``: a command that answered a sample the gateway had
                 already served (it held the previous command), the one refusal a working
                 controller meets on a loaded host; ``code: "lost"``: the watchdog gave up on
                 this controller, whose commands are refused until it says hello again
                 (:class:`GatewayClient` does, at most every 0.1 s)

- ``observe``: the gateway binds a PUB; observers (plotters, loggers) SUB to it and receive
  ``sample`` messages (``a``: the outputs applied over the sample, after the safety supervisor;
  ``r``: what the controller requested, nil when no command came), without commanding anything
  (``hil scope`` is one).
- ``status``: the gateway binds a REP; ``{"type": "status"}``, ``{"type": "reset"}`` and
  ``{"type": "start"}`` (``hil status``, ``hil reset``, ``hil pmac start``: start the PMAC program
  at the next sample, on a rig with a ``pmac_start`` output).

A message of the wrong version, type, shape or sample number is refused with an ``error`` to its
sender and changes nothing. A second controller asking for outputs already commanded is refused
while the first is connected.
"""
from __future__ import annotations

import math
import os
import tempfile
import time
import tomllib
from collections import deque
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import msgpack
import zmq

from hilconf import shm
from hilconf.rigpath import find_rig

from .curve import CurveClient, check_key, keys_dir, secure_client

PROTOCOL_VERSION = 1
#: Refusals a controller's link keeps (their count is kept whole).
ERRORS_KEPT = 100
_EVENTS, _POLLIN = int(zmq.EVENTS), int(zmq.POLLIN)     # (pyzmq's enums cost ~1.5 us an operation)
#: At most this many trace values per command (``hello.trace``, ``command.d``).
MAX_TRACE = 8
MESSAGE_TYPES = ("hello", "welcome", "sample", "command", "error", "bye", "status", "reset", "start")


class ProtocolError(Exception):
    """A message that cannot be accepted; ``reason`` is what goes back to the sender."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(reason)


def pack(msg: dict) -> bytes:
    msg.setdefault("v", PROTOCOL_VERSION)
    return msgpack.packb(msg, use_bin_type=True)


class Packer:
    """:func:`pack` for one thread's per-sample messages: one ``msgpack.Packer`` kept, where
    ``packb`` builds one per call (0.55 against 1.26 us for a sample message here). Not
    thread-safe: each per-sample path owns its own."""

    __slots__ = ("_pack",)

    def __init__(self):
        self._pack = msgpack.Packer(use_bin_type=True).pack

    def __call__(self, msg: dict) -> bytes:
        msg.setdefault("v", PROTOCOL_VERSION)
        return self._pack(msg)


def unpack(data: bytes) -> dict:
    """Decode and check the envelope (a map, the right version, a known type)."""
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:
        raise ProtocolError(f"message is not msgpack: {type(exc).__name__}") from None
    if not isinstance(msg, dict):
        raise ProtocolError(f"message is a {type(msg).__name__}, expected a map with 'v' and 'type'")
    v = msg.get("v")
    if v != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {repr(v)[:40]} is not supported; this gateway speaks version {PROTOCOL_VERSION}")
    t = msg.get("type")
    if t not in MESSAGE_TYPES:
        raise ProtocolError(f"message type {repr(t)[:40]} is unknown; allowed: {', '.join(MESSAGE_TYPES)}")
    return msg


# ------------------------------------------------------------------------------ rig description
@dataclass(frozen=True)
class SignalInfo:
    name: str
    unit: str
    description: str = ""


@dataclass(frozen=True)
class OutputInfo:
    name: str
    unit: str
    minimum: float
    maximum: float
    safe: float
    description: str = ""


@dataclass(frozen=True)
class RigInfo:
    """What a controller is told on connect: the sample period, its inputs and its outputs."""

    name: str
    machine: str
    sample_period_s: float
    mode: str
    signals: tuple[SignalInfo, ...]
    outputs: tuple[OutputInfo, ...]
    parameters: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "RigInfo":
        return cls(d["name"], d["machine"], float(d["sample_period_s"]), d["mode"],
                   tuple(SignalInfo(**s) for s in d["signals"]), tuple(OutputInfo(**o) for o in d["outputs"]),
                   dict(d.get("parameters", {})))

    @property
    def signal_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.signals)

    @property
    def output_names(self) -> tuple[str, ...]:
        return tuple(o.name for o in self.outputs)

    def output(self, name: str) -> OutputInfo:
        for o in self.outputs:
            if o.name == name:
                return o
        raise KeyError(f"rig {self.name} has no output {name!r}; it has {', '.join(self.output_names)}")


class Sample:
    """One sample as a controller sees it: ``k``, ``t`` (s), the values by name (``s["x_mm"]``),
    the latched ``faults``, ``applied``: what the DACs actually held over the previous period
    (after the safety supervisor, or the previous command held when a command was late), V, and
    ``ages``: None when every input answered this SYNC, else per signal the samples since its
    value was measured (0 fresh, None never), see :meth:`age`; ``held``: output -> the latched
    fault holding it at its safe action, or ``"resuming"`` for one a reset released that waits
    for the controller's first command since ``resumed`` (empty when none is held); ``resumed``:
    True on the sample after a reset released held outputs, and on each after it until the
    controller's command for one of them came (a lost sample or a late command still leaves the
    controller told): a controller re-initialises its state on the first of a run of them (once:
    the runner does), and the released outputs stay safe until its command, then ramp from their
    safe values, slew-limited, to what it asks."""

    __slots__ = ("k", "t", "values", "faults", "applied", "ages", "held", "resumed", "_index")

    def __init__(self, k: int, t: float, values: list, index: dict[str, int], faults: list | None = None,
                 applied: list | None = None, ages: list | None = None, held: dict | None = None,
                 resumed: bool = False):
        self.k, self.t, self.values, self._index, self.faults = k, t, values, index, faults or []
        self.applied = applied
        self.ages = ages
        self.held = held or {}
        self.resumed = resumed

    def age(self, name: str) -> int | None:
        """Samples since ``name`` was measured: 0 when its device answered this SYNC; n when the
        value is the one measured at sample k - n (the answer was late or lost); None if it never
        came."""
        if self.ages is None:
            return 0
        return self.ages[self._index[name]]

    def __getitem__(self, name: str) -> float:
        return self.values[self._index[name]]

    def get(self, name: str, default: float | None = None):
        i = self._index.get(name)
        return default if i is None else self.values[i]

    def as_dict(self) -> dict[str, float]:
        return {n: self.values[i] for n, i in self._index.items()}


# ------------------------------------------------------------------------------ endpoints
@dataclass(frozen=True)
class Endpoints:
    control: str
    observe: str
    status: str
    #: a client's CURVE keys when the endpoints are TCP (:mod:`gateway.curve`); None on ipc
    curve: CurveClient | None = None

    @property
    def tcp(self) -> bool:
        return any(e.startswith("tcp://") for e in (self.control, self.observe, self.status))


def runtime_dir() -> str:
    """The user's private directory for ipc endpoints and locks: ``<XDG_RUNTIME_DIR or the temp
    directory>/hil-<uid>``, made with mode 0700 (others cannot connect to what is inside).
    ``HIL_RUNTIME_DIR`` names a shared one instead, used as it is: a service's (``/run/hil``, its
    group's to enter, where the gateway of a systemd unit and the lab's users meet)."""
    shared = os.environ.get("HIL_RUNTIME_DIR")
    if shared:
        if not os.path.isdir(shared):
            raise RuntimeError(f"HIL_RUNTIME_DIR={shared} is not a directory (the service's RuntimeDirectory: is the "
                               "gateway's unit running?)")
        return shared
    d = os.path.join(os.environ.get("XDG_RUNTIME_DIR") or tempfile.gettempdir(), f"hil-{os.getuid()}")
    try:
        os.mkdir(d, 0o700)
    except FileExistsError:
        st = os.stat(d)
        if st.st_uid != os.getuid():
            raise RuntimeError(f"{d} belongs to another user (uid {st.st_uid}); set XDG_RUNTIME_DIR to a directory of your own")
        if st.st_mode & 0o077:
            os.chmod(d, 0o700)
    return d


def default_endpoints(rig_name: str) -> Endpoints:
    base = f"ipc://{runtime_dir()}/hil-{rig_name}"
    return Endpoints(f"{base}-control", f"{base}-observe", f"{base}-status")


def check_endpoint(key: str, ep: str) -> str:
    if not ep.startswith(("ipc://", "tcp://", "inproc://")):
        raise ValueError(f"{key}: {ep!r} is not a ZeroMQ endpoint; allowed: ipc://PATH, tcp://127.0.0.1:PORT")
    if ep.startswith(("tcp://*", "tcp://0.0.0.0", "tcp://[::]")):
        raise ValueError(f"{key}: {ep!r} would listen on all interfaces; name an address, e.g. tcp://127.0.0.1:5555")
    return ep


def endpoints_from_table(rig_name: str, table: dict | None) -> Endpoints:
    """Endpoints from a rig's ``[gateway]`` table (``control``, ``observe``, ``status``; or
    ``tcp_port``). TCP endpoints need ``curve_public_key`` (the gateway's, ``hil keys init``);
    ``client_secret_file`` is this client's key (default: the key directory's ``client.key_secret``)."""
    d = default_endpoints(rig_name)
    table = table or {}
    port = table.get("tcp_port")
    if port is not None:
        if isinstance(port, bool) or not isinstance(port, int) or not 1024 <= port <= 65533:
            raise ValueError(f"gateway.tcp_port: {port!r} must be an integer in 1024..65533 (three ports from it)")
        d = Endpoints(f"tcp://127.0.0.1:{port}", f"tcp://127.0.0.1:{port + 1}", f"tcp://127.0.0.1:{port + 2}")
    eps = Endpoints(*(check_endpoint(f"gateway.{k}", table.get(k, getattr(d, k))) for k in ("control", "observe", "status")))
    if not eps.tcp:
        return eps
    key = table.get("curve_public_key")
    if key is None:
        raise ValueError("gateway.curve_public_key: the gateway serves TCP endpoints only with CURVE; run `hil keys init` "
                         "and put the gateway public key it prints here (ipc endpoints need none)")
    check_key(key, "gateway.curve_public_key")
    secret = str(table.get("client_secret_file") or keys_dir() / "client.key_secret")
    return replace(eps, curve=CurveClient(key, secret))


def rig_endpoints(rig: str, overrides: list[str] | None = None) -> Endpoints:
    """Endpoints of a rig, for processes that do not read the whole rig file (controllers).

    ``rig`` is a rig name (found as every process finds it: :func:`hilconf.rigpath.find_rig`) or a path; ``overrides`` may set ``gateway.*`` keys
    (``gateway.control=tcp://127.0.0.1:5555``); other keys are the gateway's business and ignored here.
    """
    path = find_rig(rig)                    # (RigNotFound is a ValueError: its message lists the rigs)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"rig file {path} is not a valid UTF-8 TOML file ({type(exc).__name__})") from None
    name = data.get("rig", {}).get("name", path.stem)
    table = dict(data.get("gateway", {}))
    for o in overrides or []:
        key, _, val = o.partition("=")
        if key.startswith("gateway."):
            try:
                table[key[8:]] = tomllib.loads(f"v = {val}")["v"]
            except tomllib.TOMLDecodeError:
                table[key[8:]] = val
        elif key == "rig.name":
            name = val.strip('"')
    return endpoints_from_table(name, table)


# ------------------------------------------------------------------------------ shared-memory lane
#: how long an end of the lane spins before it sleeps, us; the welcome says (``lane_spin_us``)
LANE_SPIN_US = 300.0
#: with ``transport.wait = "spin"``: longer than any wait (each wait is bounded by its time-out)
LANE_SPIN_ALWAYS_US = 3_600e6


class Lane:
    """The controller link's shared-memory lane: the same msgpack messages as on the socket, in a
    segment ``/dev/shm/...-lane-N`` the gateway creates for one controller session: ``down``
    (samples and refusals, gateway -> controller) and ``up`` (commands), each a
    :class:`hilconf.shm.MessageRing` of ``SLOTS`` messages of up to ``SLOT_BYTES - 4`` bytes.
    No system call per message while the receiver spins (``spin_us``), one futex wake-up when it
    slept. A message larger than a slot goes over the socket instead (both sides read both)."""

    SLOTS = 16
    SLOT_BYTES = 4096

    def __init__(self, path: str, create: bool, spin_us: float = LANE_SPIN_US):
        ring = shm.MessageRing.size(self.SLOTS, self.SLOT_BYTES)
        self.path = path
        self.seg = shm.Segment(path, 2 * ring, create)
        futex = shm.Futex()
        # a lane is made for one session: each end reads from its first message (the gateway may
        # write sample 0 before the controller has read the welcome and attached)
        self.down = shm.MessageRing(self.seg, 0, self.SLOTS, self.SLOT_BYTES, futex, from_start=True)
        self.up = shm.MessageRing(self.seg, ring, self.SLOTS, self.SLOT_BYTES, futex, from_start=True)
        self.spin_ns = int(spin_us * 1000)

    def close(self) -> None:
        self.seg.close()


def lane_possible(endpoint: str) -> bool:
    """A lane needs the gateway on this host (an ipc:// endpoint) and shared memory here."""
    return endpoint.startswith("ipc://") and shm.available() is None


# ------------------------------------------------------------------------------ client side
class GatewayError(Exception):
    """The gateway refused something or did not answer."""


class GatewayClient:
    """The controller's end of the link: connect, receive samples, send commands.

    ::

        link = GatewayClient(endpoints.control, name="pid")
        rig = link.connect()                     # RigInfo
        while (s := link.next_sample(1.0)) is not None:
            link.send_command(s.k, {"u_x": 1.0, "u_y": 0.0})
    """

    def __init__(self, endpoint: str, name: str, outputs: list[str] | None = None, role: str = "controller",
                 context: zmq.Context | None = None, trace: list[str] | None = None, lane: bool | None = None,
                 curve: CurveClient | None = None):
        """``lane``: ask for a shared-memory lane (default: when the endpoint is ipc:// and this
        host has shared memory; the gateway may still answer without one). ``curve``: the keys
        for a TCP endpoint (``Endpoints.curve``)."""
        self.endpoint = endpoint
        self.want_lane = (lane_possible(endpoint) if lane is None else lane) and role == "controller"
        self._pack = Packer()               # (send_command's, on the thread that runs the controller)
        self.lane: Lane | None = None
        self.name = name
        self.trace = list(trace) if trace else None
        self.role = role
        self.outputs = outputs
        self._ctx = context or zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.DEALER)
        self._sock.setsockopt(zmq.LINGER, 0)
        if curve is not None and endpoint.startswith("tcp://"):
            secure_client(self._sock, curve)
        self._sock.connect(endpoint)
        self.rig: RigInfo | None = None
        self._index: dict[str, int] = {}
        self._out_index: dict[str, int] = {}
        #: the gateway's refusals: the last ERRORS_KEPT of them (a controller runs for hours, and
        #: in realtime every late command is refused), their count, and the first one
        self.errors: deque = deque(maxlen=ERRORS_KEPT)
        self.refusals = 0
        self.late_refusals = 0               # of them, commands that came after their sample (code "late")
        self.first_error: dict | None = None
        self.rehellos = 0                    # hellos said again after the gateway's watchdog lost us (code "lost")
        self._hello: dict | None = None
        self._rehello_ns = 0

    def connect(self, timeout_s: float = 10.0, notice=None, notice_after_s: float = 3.0) -> RigInfo:
        """Say hello until the gateway answers (it may not be up yet); returns the rig. ``notice(s)``
        is called once when none has answered after ``notice_after_s`` (a user told early that no
        gateway is there yet, while the wait goes on: any start order works)."""
        deadline = time.monotonic() + timeout_s
        notice_at = time.monotonic() + notice_after_s if notice is not None else None
        hello = {"type": "hello", "name": self.name, "role": self.role}
        if self.outputs is not None:
            hello["outputs"] = list(self.outputs)
        if self.trace:
            hello["trace"] = list(self.trace)
        if self.want_lane:
            hello["lane"] = True
        self._hello = hello
        while True:
            self._sock.send(pack(dict(hello)))
            wait = min(0.5, max(0.0, deadline - time.monotonic()))
            if self._sock.poll(int(wait * 1000)):
                msg = unpack(self._sock.recv())
                if msg["type"] == "welcome":
                    if msg.get("lane") and self.want_lane:
                        self._attach_lane(str(msg["lane"]), msg.get("lane_spin_us", LANE_SPIN_US))
                    self.rig = RigInfo.from_dict(msg["rig"])
                    self._index = {n: i for i, n in enumerate(self.rig.signal_names)}
                    self._out_index = {n: i for i, n in enumerate(self.rig.output_names)}
                    return self.rig
                if msg["type"] == "error":
                    raise GatewayError(f"gateway refused {self.name}: {msg.get('reason')}")
            if time.monotonic() >= deadline:
                raise GatewayError(f"no gateway answered on {self.endpoint} within {timeout_s} s")
            if notice_at is not None and time.monotonic() >= notice_at:
                notice_at = None
                notice(notice_after_s)

    def _attach_lane(self, path: str, spin_us=LANE_SPIN_US) -> None:
        if not (isinstance(spin_us, (int, float)) and 0 <= spin_us <= LANE_SPIN_ALWAYS_US):
            raise GatewayError(f"the gateway's welcome gave lane_spin_us = {spin_us!r}; allowed: a number of us in "
                               f"[0, {LANE_SPIN_ALWAYS_US:g}]")
        if self.lane is not None:
            self.lane.close()
            self.lane = None
        try:
            self.lane = Lane(path, create=False, spin_us=float(spin_us))
        except OSError as exc:
            raise GatewayError(f"the gateway granted the lane {path}, which cannot be opened: {exc}") from None

    def _socket_ready(self) -> bool:
        return bool(self._sock.getsockopt(_EVENTS) & _POLLIN)

    def _sample_from(self, msg: dict) -> Sample | None:
        t = msg["type"]
        if t == "sample":
            return Sample(msg["k"], msg["t"], msg["x"], self._index, msg.get("faults"), msg.get("a"), msg.get("age"),
                          msg.get("held"), msg.get("resumed", False))
        if t == "error":
            self.errors.append(msg)
            self.refusals += 1
            code = msg.get("code")
            if code == "late":
                self.late_refusals += 1
            elif code == "lost":
                self._say_hello_again()
            elif self.first_error is None:
                self.first_error = msg
        return None                  # (a welcome to a hello said again: nothing to do)

    def _say_hello_again(self) -> None:
        """The gateway's watchdog gave up on us (a stall longer than its limit): its commands are
        refused until we say hello again (at most every 0.1 s; the slot's lane is kept)."""
        now = time.monotonic_ns()
        if self._hello is None or now - self._rehello_ns < 100_000_000:
            return
        self._rehello_ns = now
        self.rehellos += 1
        self._sock.send(pack(dict(self._hello)))

    def _next_on_lane(self, timeout_s: float | None) -> Sample | None:
        lane = self.lane
        end = None if timeout_s is None else time.monotonic() + timeout_s
        n = 0
        while True:
            data = lane.down.read()
            n += 1
            if data is None and n % 8 == 1 and self._socket_ready():   # an oversized sample
                data = self._sock.recv()
            if data is not None:
                s = self._sample_from(unpack(data))
                if s is not None:
                    return s
                continue
            left = 1.0 if end is None else end - time.monotonic()
            if left <= 0 or not lane.down.wait(min(left, 1.0), lane.spin_ns, self._socket_ready):
                if end is not None and time.monotonic() >= end:
                    return None

    def next_sample(self, timeout_s: float | None = 1.0) -> Sample | None:
        """The next sample, or None on time-out. Refusals from the gateway are counted in
        ``refusals`` (the last ``ERRORS_KEPT`` kept in ``errors``, the first in ``first_error``)."""
        if self.lane is not None:
            return self._next_on_lane(timeout_s)
        ms = -1 if timeout_s is None else int(timeout_s * 1000)
        while True:
            # EVENTS first: cheap when a message is already in (pyzmq's poll() builds a Poller)
            if not (self._sock.getsockopt(_EVENTS) & _POLLIN) and not self._sock.poll(ms):
                return None
            s = self._sample_from(unpack(self._sock.recv()))
            if s is not None:
                return s
            ms = 0 if timeout_s is not None else -1

    def send_command(self, k: int, volts: dict[str, float] | list[float], trace: list[float] | None = None) -> None:
        """``trace``: one number per name given as ``trace`` at construction (recorded)."""
        if isinstance(volts, dict):
            oi = self._out_index
            for n in volts:                  # (a loop: this runs every sample)
                if n not in oi:
                    raise ValueError(f"command names output {n!r}, which this rig does not have; its outputs: "
                                     f"{', '.join(self.rig.output_names)}")
            u = [float(volts[n]) if n in volts else math.nan for n in self.rig.output_names]
        else:
            u = [float(v) for v in volts]
        msg = {"type": "command", "k": k, "u": u}
        if trace is not None:
            msg["d"] = trace
        data = self._pack(msg)
        if self.lane is None or not self.lane.up.write(data):
            self._sock.send(data)

    def send_raw(self, data: bytes) -> None:
        """Send arbitrary bytes (tests and fault injection)."""
        self._sock.send(data)

    def recv_raw(self, timeout_s: float = 1.0) -> dict | None:
        if not self._sock.poll(int(timeout_s * 1000)):
            return None
        return unpack(self._sock.recv())

    def close(self, error: str | None = None) -> None:
        """Say bye (so a lockstep gateway stops waiting for us at once) and close. ``error``: the
        controller failed, and why (the gateway latches ``controller_error``)."""
        bye = {"type": "bye"} if error is None else {"type": "bye", "error": str(error)[:300]}
        try:
            self._sock.send(pack(bye), zmq.NOBLOCK)
        except zmq.ZMQError:
            pass
        self._sock.close(linger=200)
        if self.lane is not None:
            self.lane.close()
            self.lane = None


def request(endpoint: str, msg: dict, timeout_s: float = 2.0, curve: CurveClient | None = None) -> dict:
    """One request to a gateway's status socket (``hil status``, ``hil reset``); ``curve``: the
    keys for a TCP endpoint."""
    ctx = zmq.Context.instance()
    s = ctx.socket(zmq.REQ)
    s.setsockopt(zmq.LINGER, 0)
    if curve is not None and endpoint.startswith("tcp://"):
        secure_client(s, curve)
    s.connect(endpoint)
    try:
        s.send(pack(dict(msg)))
        if not s.poll(int(timeout_s * 1000)):
            raise GatewayError(f"no gateway answered on {endpoint} within {timeout_s} s (is `hil gateway` running?)")
        return unpack(s.recv())
    finally:
        s.close(0)


def wait_status(endpoint: str, pred, timeout_s: float = 20.0, every_s: float = 0.05, ask_timeout_s: float = 1.0,
                curve: CurveClient | None = None) -> tuple[dict | None, bool]:
    """Ask a gateway's status every ``every_s`` (each ask waiting up to ``ask_timeout_s``) until
    ``pred(status)`` holds or ``timeout_s`` passed: (the last status answered, None if none was;
    whether ``pred`` held). A gateway not answering yet is asked again; ``pred`` sees the
    ``status`` object of :func:`request`'s reply."""
    end = time.monotonic() + timeout_s
    last = None
    while True:
        try:
            last = request(endpoint, {"type": "status"}, ask_timeout_s, curve)["status"]
            if pred(last):
                return last, True
        except GatewayError:
            pass
        if time.monotonic() >= end:
            return last, False
        time.sleep(every_s)
