"""The link to the one controller process: its ZeroMQ ROUTER socket, the controller slot, and
the hello / command / bye protocol (:mod:`hillink.protocol`).

Per sample the loop calls :meth:`ControllerLink.publish` (the sample out) and
:meth:`ControllerLink.service` (handle what arrived, waiting up to a bound) until
:attr:`ControllerLink.command` is set or the clock gives up. Every refusal is answered with an
``error`` message that says what was wrong and what is allowed, never echoing the payload
(:func:`brief`); one bad message never stops the loop.

Bounded work: each :meth:`ControllerLink.service` handles at most :data:`MESSAGES_PER_SERVICE`
messages, and a sample at most :data:`STRANGER_MESSAGES_PER_SAMPLE` from connections that are not
the controller's (the rest dropped unread); a connection that is not the controller's gets at most :data:`STRANGER_REPLIES`
refusals a second (the rest are counted, unanswered), so a client flooding the endpoint
costs the loop a few hundred us a sample, never a stall. A controller the watchdog gave up on must
say hello again before its commands are taken (code ``lost``).
"""
from __future__ import annotations

import logging
import math
import os
import select
import time
from collections.abc import Callable
from dataclasses import dataclass

import zmq

from hillink.protocol import LANE_SPIN_US, MAX_TRACE, Lane, Packer, ProtocolError, RigInfo, lane_possible, pack, unpack

log = logging.getLogger("gateway.link")
_EVENTS, _POLLIN = int(zmq.EVENTS), int(zmq.POLLIN)     # (pyzmq's enums cost ~1.5 us an operation)
#: with a lane, the socket (hellos of other controllers, byes) is looked at every this many services
SOCKET_EVERY = 8
#: at most this many messages are handled per :meth:`ControllerLink.service` call (~3 us each): a
#: client that floods the socket leaves the rest queued (ZeroMQ's high-water mark then holds it
#: back), and the loop goes on to its safety checks on time
MESSAGES_PER_SERVICE = 64
#: messages from connections that are not the rig's controller handled per sample (a hello, an
#: observer: a few a second in use; ~5 us each); the rest of a
#: sample's are dropped unread (not even unpacked: counted in ``ignored_messages``), and with a lane
#: the socket is not looked at again until the next sample
STRANGER_MESSAGES_PER_SAMPLE = 8
#: a connection that is not the rig's controller is answered at most STRANGER_REPLIES times per
#: STRANGER_WINDOW_NS (its other refusals are dropped unanswered and counted in ``ignored_messages``)
STRANGER_REPLIES = 16
STRANGER_WINDOW_NS = 1_000_000_000
#: how many such connections' last answer times are kept (the table is cleared when it is full)
STRANGERS_KEPT = 1024

#: Largest message the gateway's sockets accept, bytes. The largest legal one is a hello naming
#: every output (a few hundred bytes) or a command of one float per output (~10 bytes each).
MAX_MESSAGE_BYTES = 16 * 1024


def _never() -> bool:
    return False


def brief(value, limit: int = 80) -> str:
    """``repr`` cut to ``limit`` characters: an error reply never echoes a payload."""
    r = repr(value)
    return r if len(r) <= limit else r[:limit] + f"... ({len(r)} characters)"


def bounded_socket(ctx: zmq.Context, kind: int) -> zmq.Socket:
    """A socket that drops (in ZeroMQ's I/O thread, unread) a sender of an oversized message:
    it costs the loop nothing and reaches no handler."""
    s = ctx.socket(kind)
    s.setsockopt(zmq.LINGER, 0)
    s.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
    return s


@dataclass
class ControllerSlot:
    identity: bytes
    name: str
    outputs: tuple[str, ...]
    since_k: int
    lost: bool = False          # the watchdog tripped on it: a new controller may take over
    commands: int = 0
    refused: int = 0
    trace: tuple[str, ...] = ()     # the names of the values it sends with each command
    bad_traces: int = 0
    lane: Lane | None = None        # its shared-memory lane, when it asked for one and got it
    hello_k: int = -1               # the sample of its last hello (the watchdog's count starts again there)


class ControllerLink:
    """``event(k, kind, detail)`` reports connects and byes (the safety supervisor's events);
    ``current_k()`` is the sample being served (for those events)."""

    def __init__(self, ctx: zmq.Context, outputs: tuple[str, ...], rig_info: RigInfo, observe_endpoint: str,
                 event: Callable[[int, str, str], None], current_k: Callable[[], int], lane_spin_us: float = LANE_SPIN_US,
                 failed: Callable[[int, str], None] | None = None):
        """``lane_spin_us``: how long both ends of a lane spin before they sleep (the welcome tells
        the controller; ``LANE_SPIN_ALWAYS_US`` with ``transport.wait = "spin"``). ``failed(k,
        detail)``: the controller said it failed (its ``bye`` carried an ``error``)."""
        self.outputs = outputs
        self._out_set = frozenset(outputs)
        self.rig_info = rig_info
        self.observe_endpoint = observe_endpoint
        self._event = event
        self._k = current_k
        self._failed = failed
        self.sock = bounded_socket(ctx, zmq.ROUTER)
        self.sock.setsockopt(zmq.ROUTER_MANDATORY, 0)
        self._fd = None
        self.slot: ControllerSlot | None = None
        self.command: list | None = None     # the command of the sample being served, once it came
        self.trace: list | None = None       # the controller's trace values with that command (or None)
        self.new_trace_names: tuple | None = None   # set when a controller with trace names connects
        self.command_ns = 0
        self.published_ns = 0
        self.refused_messages = 0
        self.ignored_messages = 0            # strangers' messages left unanswered (rate limit, or unread)
        self.unread_messages = 0             # of them, dropped unread (a sample's share was spent)
        self._strangers: dict[bytes, list] = {}  # identity -> [its window's start ns, answers in it]
        self._stranger_budget = STRANGER_MESSAGES_PER_SAMPLE   # left this sample (reset by publish)
        self.said_bye = False                # the controller left by saying bye (not by dying)
        self._lanes = 0
        self._services = 0
        self._socket_hint = False
        self._via_lane = False               # the message being handled came through the lane
        self.lane_base: str | None = None    # /dev/shm/<name>: lanes are <name>-lane-N (set at bind)
        self.lane_spin_us = lane_spin_us
        self._pack = Packer()                # (the loop thread's: the samples)

    def bind(self, endpoint: str) -> None:
        self.sock.bind(endpoint)
        self._fd = self.sock.getsockopt(zmq.FD)
        if endpoint.startswith("ipc://") and lane_possible(endpoint):
            self.lane_base = "/dev/shm/" + "hil-lane-" + os.path.basename(endpoint[6:])

    def close(self) -> None:
        self._drop_lane(self.slot)
        self.sock.close(0)

    def _drop_lane(self, slot: ControllerSlot | None) -> None:
        if slot is not None and slot.lane is not None:
            slot.lane.close()
            slot.lane = None

    def _open_lane(self) -> Lane | None:
        """A new lane for a controller session (None: none possible, the socket serves)."""
        if self.lane_base is None:
            return None
        self._lanes += 1
        try:
            return Lane(f"{self.lane_base}-{os.getpid()}-{self._lanes}", create=True, spin_us=self.lane_spin_us)
        except OSError as exc:
            log.warning("no shared-memory lane for the controller (%s): the socket serves it", exc)
            return None

    def _send_to(self, identity: bytes, msg: dict) -> None:
        """An answer: through the lane when the message answered came through it (the socket
        when the answer is too big for a slot), else over the socket."""
        s = self.slot
        data = pack(msg)
        if self._via_lane and s is not None and s.lane is not None and s.identity == identity and s.lane.down.write(data):
            return
        self.sock.send_multipart((identity, data))

    @property
    def controlled(self) -> bool:
        """A controller holds the slot (and the watchdog has not given up on it)."""
        return self.slot is not None and not self.slot.lost

    def lose(self, k: int) -> None:
        """The watchdog gave up on the controller: its slot is free for a new one."""
        if self.controlled:
            self.slot.lost = True
            self._event(k, "controller", f"controller {self.slot.name!r} lost (watchdog): its slot is free")

    # ------------------------------------------------------------------ per sample
    def publish(self, msg: dict) -> None:
        """The sample to the controller (if one is connected); the command slot is cleared."""
        self.command = None
        self.trace = None
        self._stranger_budget = STRANGER_MESSAGES_PER_SAMPLE
        s = self.slot
        if s is not None:
            self.published_ns = time.monotonic_ns()
            data = self._pack(msg)
            if s.lane is None or not s.lane.down.write(data):
                self.sock.send_multipart((s.identity, data))

    def turnaround_ns(self) -> int:
        """Publish to command, ns; -1 without a command this sample."""
        return self.command_ns - self.published_ns if self.command is not None else -1

    def _socket_ready(self) -> bool:
        return bool(self.sock.getsockopt(_EVENTS) & _POLLIN)

    def _ready(self, timeout_s: float) -> bool:
        """Is a message waiting (on the lane or the socket)? Waits up to ``timeout_s`` (us
        resolution: ZeroMQ's own poll counts in whole ms, too coarse inside a 1 ms period).
        With a lane, the socket is looked at every ``SOCKET_EVERY`` calls and while waiting;
        ``_socket_hint`` says it was seen ready."""
        s = self.slot
        lane = s.lane if s is not None else None
        if lane is not None:
            self._services += 1
            if lane.up.pending():
                return True
            if self._stranger_budget <= 0:            # a flood spent this sample's: the lane only
                return timeout_s > 0 and lane.up.wait(timeout_s, lane.spin_ns, _never)
            if self._services % SOCKET_EVERY == 0 and self._socket_ready():
                self._socket_hint = True
                return True
            if timeout_s > 0 and lane.up.wait(timeout_s, lane.spin_ns, self._socket_ready):
                if not lane.up.pending():
                    self._socket_hint = True
                return True
            return False
        if self._socket_ready():
            return True
        if timeout_s <= 0:
            return False
        select.select([self._fd], [], [], timeout_s)
        return self._socket_ready()

    def service(self, timeout_s: float = 0.0, k: int | None = None) -> None:
        """Handle what arrived, waiting up to ``timeout_s`` for it; ``k``: the sample being served
        (None: none, so a command is refused). What came through a lane is answered through it,
        what came over the socket over the socket."""
        if k is None:                        # no sample served (waiting for a controller): a share a call
            self._stranger_budget = STRANGER_MESSAGES_PER_SAMPLE
        if not self._ready(timeout_s):
            return
        s = self.slot
        budget = MESSAGES_PER_SERVICE
        if s is not None and s.lane is not None:
            while budget > 0:
                budget -= 1
                data = s.lane.up.read()
                if data is None:
                    break
                self._via_lane = True
                try:
                    self._handle(s.identity, data, k)
                except Exception as exc:   # one bad message must never stop the sample loop
                    log.exception("controller message could not be handled")
                    self._refuse(s.identity, f"message could not be handled: {type(exc).__name__}: {exc}"[:300])
                finally:
                    self._via_lane = False
                if self.slot is not s or s.lane is None:
                    break
            if not self._socket_hint and self._services % SOCKET_EVERY:
                return
            self._socket_hint = False
        while budget > 0 and self._socket_ready():
            budget -= 1
            try:
                identity, data = self.sock.recv_multipart(zmq.NOBLOCK)[:2]
            except (zmq.Again, ValueError):
                return
            sl = self.slot                            # (a hello handled here may have changed it)
            if sl is None or identity != sl.identity:
                if self._stranger_budget <= 0:        # this sample's share for strangers is spent
                    self.ignored_messages += 1
                    self.unread_messages += 1
                    if sl is not None and sl.lane is not None:
                        return
                    continue
                self._stranger_budget -= 1
            try:
                self._handle(identity, data, k)
            except Exception as exc:   # one bad message must never stop the sample loop
                log.exception("controller message could not be handled")
                self._refuse(identity, f"message could not be handled: {type(exc).__name__}: {exc}"[:300])

    # ------------------------------------------------------------------ protocol
    def _refuse(self, identity: bytes, reason: str, refused: str | None = None, k: int | None = None,
                code: str | None = None) -> None:
        self.refused_messages += 1
        s = self.slot
        if s is None or s.identity != identity:           # a stranger: STRANGER_REPLIES answers a window
            now = time.monotonic_ns()
            seen = self._strangers.get(identity)
            if seen is None or now - seen[0] >= STRANGER_WINDOW_NS:
                if len(self._strangers) >= STRANGERS_KEPT:
                    self._strangers.clear()
                self._strangers[identity] = seen = [now, 0]
            if seen[1] >= STRANGER_REPLIES:
                self.ignored_messages += 1
                return
            seen[1] += 1
        msg = {"type": "error", "reason": reason, "refused": refused}
        if k is not None:
            msg["k"] = k
        if code is not None:
            msg["code"] = code
        self._send_to(identity, msg)

    def _handle(self, identity: bytes, data: bytes, k: int | None) -> None:
        try:
            msg = unpack(data)
        except ProtocolError as exc:
            self._refuse(identity, exc.reason)
            return
        t = msg["type"]
        if t == "hello":
            self._hello(identity, msg)
        elif t == "command":
            self._command(identity, msg, k)
        elif t == "bye":
            if self.slot is not None and self.slot.identity == identity:
                err = msg.get("error")
                if err is not None and self._failed is not None:
                    self._failed(self._k(), f"controller {self.slot.name!r}: {str(err)[:300]}")
                self._event(self._k(), "controller", f"controller {self.slot.name!r} said bye")
                self._drop_lane(self.slot)
                self.slot = None
                self.said_bye = True
        else:
            self._refuse(identity, f"a controller may send hello, command or bye, not {brief(t)}", None)

    def _hello(self, identity: bytes, msg: dict) -> None:
        role = msg.get("role", "controller")
        name = str(msg.get("name", "controller"))[:64]
        if role == "observer":
            self.sock.send_multipart((identity, pack({"type": "welcome", "rig": self.rig_info.to_dict(),
                                                      "observe": self.observe_endpoint})))
            return
        if role != "controller":
            self._refuse(identity, f"role {brief(role)} is not allowed; allowed: controller, observer", "hello")
            return
        outs = msg.get("outputs", list(self.outputs))
        if (not isinstance(outs, list) or not outs
                or any(not isinstance(o, str) or o not in self._out_set for o in outs)):
            self._refuse(identity, f"outputs {brief(outs)}: this rig's outputs are {', '.join(self.outputs)}", "hello")
            return
        if set(outs) != self._out_set:
            self._refuse(identity, f"a controller commands every output of this rig ({', '.join(self.outputs)}); "
                                   f"asked for {brief(outs)}", "hello")
            return
        trace = msg.get("trace", [])
        if (not isinstance(trace, list) or len(trace) > MAX_TRACE
                or any(not isinstance(n, str) or not n or len(n) > 40 or not all(c.isalnum() or c in "_." for c in n)
                       for n in trace) or len(set(trace)) != len(trace)):
            self._refuse(identity, f"trace {brief(trace)}: at most {MAX_TRACE} distinct names of letters, digits, '_' "
                                   "and '.', 1-40 characters each", "hello")
            return
        s = self.slot
        if s is not None and s.identity != identity and not s.lost:
            self._refuse(identity, f"outputs {', '.join(sorted(set(outs) & set(s.outputs)))} are commanded by controller "
                                   f"{s.name!r} (connected since sample {s.since_k}); refused while it is connected", "hello")
            return
        if s is None or s.identity != identity:
            self._drop_lane(s)
            self.slot = ControllerSlot(identity, name, tuple(outs), self._k(), trace=tuple(trace), hello_k=self._k())
            self.new_trace_names = tuple(trace)
            self._strangers.pop(identity, None)
            self._event(self._k(), "controller", f"controller {name!r} connected" + (f", taking over from {s.name!r}" if s else ""))
        elif s.lost:
            s.lost = False
            s.hello_k = self._k()        # (the watchdog's count against it starts again here)
            self._event(self._k(), "controller", f"controller {name!r} said hello again after the watchdog lost it")
        slot = self.slot
        welcome = {"type": "welcome", "rig": self.rig_info.to_dict()}
        if msg.get("lane") is True:
            if slot.lane is None:                     # (a repeated hello keeps its lane)
                slot.lane = self._open_lane()
            if slot.lane is not None:
                welcome["lane"] = slot.lane.path
                welcome["lane_spin_us"] = self.lane_spin_us     # (the controller's end spins as long)
        # the welcome goes over the socket: the controller attaches to the lane on reading it
        self.sock.send_multipart((identity, pack(welcome)))

    def _command(self, identity: bytes, msg: dict, k: int | None) -> None:
        s = self.slot
        if s is None or s.identity != identity:
            self._refuse(identity, "send hello first: this connection is not the rig's controller", "command")
            return
        if s.lost:
            s.refused += 1
            self._refuse(identity, f"command refused: the watchdog gave up on controller {s.name!r}; say hello again to "
                                   "take the slot back", "command", msg.get("k") if isinstance(msg.get("k"), int) else None,
                         "lost")
            return
        ck = msg.get("k")
        if k is None or ck != k or self.command is not None:
            what = "no sample is being served" if k is None else (
                f"sample {k} is already commanded" if ck == k else f"it answers sample {brief(ck)}, the gateway is serving sample {k}")
            s.refused += 1
            late = k is not None and isinstance(ck, int) and ck < k    # (it came after its sample was served)
            self._refuse(identity, f"command refused: {what}", "command", ck if isinstance(ck, int) else None,
                         "late" if late else None)
            return
        u = msg.get("u")
        n = len(self.outputs)
        if isinstance(u, dict):
            extra = set(u) - self._out_set
            if extra:
                s.refused += 1
                self._refuse(identity, f"unknown outputs {brief(sorted(map(str, extra)))}; outputs: {', '.join(self.outputs)}", "command", k)
                return
            u = [u.get(o, math.nan) for o in self.outputs]
        ok = isinstance(u, list) and len(u) == n
        if ok:
            cmd = []
            for v in u:                          # (a loop, not any(): this runs every sample)
                c = v.__class__
                if c is float:
                    cmd.append(v)
                elif c is int or (c is not bool and isinstance(v, (int, float))):
                    cmd.append(float(v))
                else:
                    ok = False
                    break
        if not ok:
            s.refused += 1
            self._refuse(identity, f"command 'u' must be {n} numbers (V) in the order {', '.join(self.outputs)}; got {brief(u)}", "command", k)
            return
        self.command = cmd
        self.command_ns = time.monotonic_ns()
        s.commands += 1
        d = msg.get("d")
        if d is not None:                    # (none: the trace is NaN for this sample)
            nt = len(s.trace)
            if (isinstance(d, list) and len(d) == nt
                    and not any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in d)):
                self.trace = d
            else:                            # the command stands; the trace is dropped and said so
                s.bad_traces += 1
                if s.bad_traces & (s.bad_traces - 1) == 0:
                    self._refuse(identity, f"trace 'd' must be {nt} numbers ({', '.join(s.trace) or 'no trace names were given'}); "
                                           f"got {brief(d)} ({s.bad_traces} so far); the command was taken", "trace", k)
