"""The gateway service: the sample loop between the device nodes and one controller.

One sample k (DESIGN.md), in :meth:`GatewayService._sample`:

1. ``SYNC(k)`` on the device transport;
2. the device nodes answer; the drivers decode (lockstep: wait until every live input has its
   frame of sample k; realtime: until ``measure_budget`` of the period has passed);
3. ``Sample(k, t, values)`` to the controller (and to observers);
4. ``Command(k, values)`` back (lockstep: waited for; realtime: until ``command_deadline``, else the
   previous command holds and the miss is counted);
5. the safety supervisor decides what is applied;
6. the DAC frames go out; the nodes hold them for the next period;
7. one row to the record.

Nothing on this path allocates more than a few small lists, logs per sample, or imports anything.
"""
from __future__ import annotations

import gc
import logging
from collections import deque
import math
import select
import signal
import time
from dataclasses import dataclass, field

import zmq

from drivers.errors import TransportError
from drivers.schema import load_schema
from drivers.transport import open_transport

from . import __version__
from .clock import RealtimeClock, realtime_setup
from .config import RigConfig
from .protocol import OutputInfo, ProtocolError, RigInfo, SignalInfo, pack, unpack
from .instance import InstanceLock
from .safety import FAULT_KINDS, SafetySupervisor

log = logging.getLogger("gateway.service")
MODES = ("realtime", "lockstep")
#: Largest message the gateway's sockets accept, bytes. The largest legal one is a hello naming
#: every output (a few hundred bytes) or a command of one float per output (~10 bytes each).
MAX_MESSAGE_BYTES = 16 * 1024


def _brief(value, limit: int = 80) -> str:
    """``repr`` cut to ``limit`` characters: an error reply never echoes a payload."""
    r = repr(value)
    return r if len(r) <= limit else r[:limit] + f"... ({len(r)} characters)"


@dataclass
class ControllerSlot:
    identity: bytes
    name: str
    outputs: tuple[str, ...]
    since_k: int
    lost: bool = False          # the watchdog tripped on it: a new controller may take over
    commands: int = 0
    refused: int = 0


@dataclass
class LoopStats:
    samples: int = 0
    skipped: int = 0
    missed_commands: int = 0
    late_inputs: int = 0        # samples sent to the controller with a live input's frame missing
    refused_messages: int = 0
    bus_errors: int = 0
    # the last 10 000 of each (a gateway runs for hours: a list would grow ~100 MB an hour)
    late_ns: deque = field(default_factory=lambda: deque(maxlen=10_000))
    turnaround_ns: deque = field(default_factory=lambda: deque(maxlen=10_000))


class GatewayService:
    def __init__(self, rig: RigConfig, mode: str = "lockstep", record: str | None = None,
                 duration_s: float | None = None, max_samples: int | None = None,
                 rt_priority: int | None = None, cpu: int | None = None, wait_controller_s: float | None = None,
                 context: zmq.Context | None = None):
        if mode not in MODES:
            raise ValueError(f"mode {mode!r} is not allowed; allowed: {', '.join(MODES)}")
        self.rig = rig
        self.mode = mode
        self.T = rig.sample_period_s
        self.settings = rig.gateway
        self.schema = load_schema()
        self.ds = rig.drivers.build(self.schema)
        self.inputs = list(self.ds.inputs.values())
        self.outputs = tuple(self.ds.dacs)
        self.signal_info = tuple(SignalInfo(n, u) for d in self.inputs for n, u in d.sample_signals())
        self._n_signals = tuple(len(d.sample_signals()) for d in self.inputs)   # per input, for the ages
        self._nan_values = tuple((math.nan,) * n for n in self._n_signals)
        self._absent_ages: list | None = None
        self._absent_n = 0
        dacs = self.ds.dacs
        self.rig_info = RigInfo(rig.name, rig.machine, self.T, mode, self.signal_info,
                                tuple(OutputInfo(n, "V", -d.limit_V, d.limit_V, d.safe_code * d.volts_per_code)
                                      for n, d in dacs.items()),
                                {"schema_version": self.schema.version})
        self.safety = SafetySupervisor(rig.safety, self.outputs, {n: d.limit_V for n, d in dacs.items()},
                                       {n: d.safe_code * d.volts_per_code for n, d in dacs.items()}, self.ds.inputs, self.T,
                                       {n: d.volts_per_code for n, d in dacs.items()})
        self.max_samples = max_samples if max_samples is not None else (
            None if duration_s is None else int(round(duration_s / self.T)))
        self.record_path = record
        self.rt = (rt_priority, cpu)
        self.wait_controller_s = self.settings.wait_controller_s if wait_controller_s is None else wait_controller_s
        self._ctx = context or zmq.Context.instance()
        self.slot: ControllerSlot | None = None
        self.stats = LoopStats()
        self.k = 0
        self.recorder = None
        self._stop = False
        self._started = time.monotonic()
        self._cmd: list | None = None
        self._cmd_ns = 0
        self._pub_ns = 0
        self._outputs_index = {n: i for i, n in enumerate(self.outputs)}
        # what the DACs held over the previous period (they start at their safe values)
        self._applied_prev = [d.safe_code * d.volts_per_code for d in self.ds.dacs.values()]
        self._live: list = []
        self._recent: list = []
        self._observers = 0
        self._out_of_step = 0
        self.rt_got: dict = {}

    # ------------------------------------------------------------------ set-up
    def _open(self) -> None:
        eps = self.settings.endpoints
        self.lock = InstanceLock(eps, self.rig.name)
        self.lock.acquire()                        # one gateway per rig: refused before anything is bound
        for p in self.lock.cleaned:
            log.info("removed a dead gateway's endpoint %s", p)
        try:
            self.bus = open_transport(self.rig.transport, role="master")
        except Exception:
            self.lock.release()
            raise
        self.ctl = self._ctx.socket(zmq.ROUTER)
        self.obs = self._ctx.socket(zmq.XPUB)      # XPUB: it sees observers (un)subscribe
        self.stat = self._ctx.socket(zmq.REP)
        for s in (self.ctl, self.obs, self.stat):
            s.setsockopt(zmq.LINGER, 0)
            # a message larger than any legal one drops its sender's connection in ZeroMQ's I/O
            # thread, unread: it costs the loop nothing and reaches no handler
            s.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)
        self.ctl.setsockopt(zmq.ROUTER_MANDATORY, 0)
        try:
            self.ctl.bind(eps.control)
            self.obs.bind(eps.observe)
            self.stat.bind(eps.status)
        except zmq.ZMQError as exc:
            self._close_sockets()
            self.bus.close()
            self.lock.release()
            raise RuntimeError(f"cannot bind the gateway's endpoints ({eps.control}, {eps.observe}, {eps.status}): {exc}; "
                               "is another gateway running on this rig?") from exc
        if self.record_path:
            from .recorder import Recorder

            self.recorder = Recorder(self.record_path, [s.name for s in self.signal_info], [s.unit for s in self.signal_info],
                                     self.outputs, {"rig": self.rig.resolved(), "software_version": __version__,
                                                    "mode": self.mode, "schema_version": self.schema.version,
                                                    "sample_period_s": self.T, "rig_name": self.rig.name})
        self._ctl_fd = self.ctl.getsockopt(zmq.FD)

    def _close_sockets(self) -> None:
        for name in ("ctl", "obs", "stat"):
            s = getattr(self, name, None)
            if s is not None:
                s.close(0)

    def stop(self, *_args) -> None:
        self._stop = True

    # ------------------------------------------------------------------ run
    def run(self, on_ready=None) -> dict:
        """Run until stopped (SIGTERM/SIGINT), ``duration_s`` or ``max_samples``; returns the summary.

        ``on_ready(service)`` is called once the endpoints are bound (launchers wait for it)."""
        self._open()
        if on_ready is not None:
            on_ready(self)
        handlers = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                handlers[sig] = signal.signal(sig, self.stop)
            except ValueError:
                pass
        gc.collect()
        gc.freeze()
        try:
            if self.mode == "realtime":
                self.rt_got = realtime_setup(*self.rt)
                self._run_realtime()
            else:
                self._run_lockstep()
        finally:
            self._shutdown()
            for sig, h in handlers.items():
                signal.signal(sig, h)
            gc.unfreeze()
        return self.summary()

    def _shutdown(self) -> None:
        # actuators to their safe values (a few times: a frame can be lost on a busy bus)
        try:
            for _ in range(3):
                for fid, data in self.ds.safe_frames():
                    self.bus.send(fid, data)
        except Exception:  # the bus may be what failed
            log.exception("could not send the safe outputs at shutdown")
        if self.recorder is not None:
            for e in self.safety.events:
                self.recorder.event(e.k, e.kind, e.detail, e.latched)
            self.safety.events.clear()
            self.recorder.close()
        self.bus.close()
        self._close_sockets()
        self.lock.release()                        # and the ipc socket files with it

    def _done(self) -> bool:
        return self._stop or (self.max_samples is not None and self.k >= self.max_samples)

    def _run_lockstep(self) -> None:
        # wait for a controller (the run is deterministic only with one from sample 0)
        deadline = time.monotonic() + self.wait_controller_s
        while self.slot is None and time.monotonic() < deadline and not self._stop:
            self._service_sockets(wait_ms=20)
        self._join_devices()
        while not self._done():
            self._sample(self.k, None, 0, 0)
            self.k += 1

    def _join_devices(self) -> None:
        """Send SYNC(0) (again every 100 ms while nobody answers), give the other devices
        ``join_grace_s`` after the first answer, then discard what is still in flight, so that no
        answer to a repeated SYNC(0) is taken for the answer to a later SYNC."""
        sync = self.ds.sync_frame(0)
        t_end = time.monotonic() + max(self.settings.lockstep_timeout_s, 5.0)
        first = None
        next_send = 0.0
        while not self._stop:
            now = time.monotonic()
            if now >= t_end:
                break
            if first is None and now >= next_send:
                self.bus.send(*sync)
                next_send = now + 0.1
            f = self.bus.recv(0.01)
            if f is not None:
                self.ds.dispatcher.dispatch(f, 0)
            if first is None and any(d.last_k == 0 for d in self.inputs):
                first = time.monotonic()
            if first is not None and (all(d.last_k == 0 for d in self.inputs)
                                      or time.monotonic() - first > self.settings.join_grace_s):
                break
        quiet_until = time.monotonic() + 0.03
        give_up = time.monotonic() + 1.0           # a bus that never goes quiet (another master on it)
        while time.monotonic() < min(quiet_until, give_up) and not self._stop:
            f = self.bus.recv(0.005)
            if f is not None:
                self.ds.dispatcher.dispatch(f, 0)
                quiet_until = time.monotonic() + 0.03
        self._live = [d for d in self.inputs if d.last_k == 0]
        for n, d in self.ds.inputs.items():   # absent devices are not waited for
            if d.last_k != 0:
                self.safety.mark_absent(n)
                log.warning("input %s (%s) did not answer SYNC(0): treated as silent", n, d.message)
        # the declared nodes that answered the join send heartbeats from now on: each is due (and
        # waited for in lockstep) from its first slot; a node with no input here is expected too
        nodes = self.ds.nodes
        heard = {node for name, d in self.ds.inputs.items() if d.last_k == 0 for node in self.ds.input_nodes[name]}
        with_inputs = {node for ns in self.ds.input_nodes.values() for node in ns}
        for node, st in nodes.nodes.items():
            if node in heard or node not in with_inputs:
                nodes.expect(node, 0)
            else:
                log.warning("node %d (%s) did not answer SYNC(0): its heartbeats are not waited for", node, st.name)
        if not self._live:
            log.warning("no device answered SYNC(0) on %s; running with every input stale", self.bus.description)

    def _run_realtime(self) -> None:
        self._join_devices()
        clock = RealtimeClock(self.T)
        clock.start()
        k = 0
        while not self._done():
            k, late_ns, skipped = clock.wait(k)
            if skipped:
                self.stats.skipped += skipped
                self.safety.event(k, "overrun", f"{skipped} sample slot(s) skipped: the loop was late by more than T/2")
            self.k = k
            if self.max_samples is not None and k >= self.max_samples:
                break
            self._sample(k, clock.slot_start_ns(k), late_ns, skipped)
            k += 1
        self.k = k

    # ------------------------------------------------------------------ one sample
    def _sample(self, k: int, slot_ns: int | None, late_ns: int, skipped: int) -> None:
        realtime = slot_ns is not None
        T_ns = round(self.T * 1e9)
        bus, disp = self.bus, self.ds.dispatcher
        # 1. SYNC (an input has answered it when its frame count has moved on)
        if realtime or k:
            live = [d for n, d in self.ds.inputs.items() if self.safety.is_live(n)]
        else:
            live = self._live                      # lockstep sample 0: those that answered the join
        before = [d.frames for d in live]
        sid, sdata = self.ds.sync_frame(k)
        self._send(sid, sdata)
        # 2. measurements
        if realtime:
            until = slot_ns + round(self.settings.measure_budget * T_ns)
            while True:
                left = until - time.monotonic_ns()
                if left <= 0:
                    break
                f = bus.recv(left / 1e9)
                if f is None:
                    break
                disp.dispatch(f, k)
                if live and all(d.frames > b for d, b in zip(live, before)):
                    break
        else:
            t_end = time.monotonic() + self.settings.lockstep_timeout_s
            # the heartbeats due this sample too (a node sends its NODE_STATUS after its
            # measurements): waited for, so none straggles into the next sample
            due = self.ds.nodes.due(k)      # declared, expected nodes: first heartbeats included
            while any(d.frames <= b for d, b in zip(live, before)) or any(s.last_k != k for s in due):
                f = bus.recv(max(0.0, min(0.05, t_end - time.monotonic())))
                if f is not None:
                    disp.dispatch(f, k)
                elif time.monotonic() >= t_end:
                    break
            disp.poll(bus, k)
        late_inputs, never, old = self.safety.observe_inputs(k)
        if late_inputs:
            self.stats.late_inputs += 1
        # the controller is told how old each value is when one is not fresh: samples since its
        # frame, None if none ever came. Nothing is built when all are fresh, and the list for
        # "only the absent inputs" is built once (it does not change while they stay absent)
        if not (never or old):
            ages = None
        elif old:
            ages = self._ages(k)
        else:
            if self._absent_ages is None or self._absent_n != never:
                self._absent_ages, self._absent_n = self._ages(k), never
            ages = self._absent_ages
        nodes = self.ds.nodes
        if nodes.out_of_step != self._out_of_step:
            self._out_of_step = nodes.out_of_step
            lagging = {n: s.lag for n, s in nodes.nodes.items() if s.lag}
            self.safety.event(k, "out_of_step", f"node heartbeat(s) answered an earlier SYNC (node: lag in samples) {lagging}")
        # an input that never answered has no value: NaN (not its driver's initial 0.0)
        values = [v for d, nan in zip(self.inputs, self._nan_values)
                  for v in (d.sample_values() if d.last_k is not None else nan)]
        t = k * self.T
        # 3. the sample to the controller
        self._cmd = None
        slot = self.slot
        faults = list(self.safety.latched)
        held = self.safety.held
        resumed = self.safety.take_resumed()
        if slot is not None:
            self._pub_ns = time.monotonic_ns()
            msg = {"type": "sample", "k": k, "t": t, "x": values, "faults": faults, "a": self._applied_prev}
            if ages is not None:
                msg["age"] = ages
            if held:                            # output -> the fault holding it safe
                msg["held"] = held
            if resumed:                         # a reset released held outputs: re-initialise
                msg["resumed"] = True
            self.ctl.send_multipart((slot.identity, pack(msg)))
        # 4. the command
        if realtime:
            until = slot_ns + round(self.settings.command_deadline * T_ns)
            while self._cmd is None:
                left = until - time.monotonic_ns()
                if left <= 0:
                    break
                self._service_sockets(k=k, wait_ns=left)
        elif slot is not None and not slot.lost:
            t_end = time.monotonic() + self.settings.lockstep_timeout_s
            while self._cmd is None and not self._stop:
                left = t_end - time.monotonic()
                if left <= 0:
                    break
                self._service_sockets(wait_ms=max(1, int(left * 1000)), k=k)
        else:
            self._service_sockets(wait_ms=0, k=k)
        requested = self._cmd
        # a controller the watchdog gave up on holds no slot: no more misses are counted against it
        # (a reset then holds), and a new controller may take over
        controlled = self.slot is not None and not self.slot.lost
        if requested is None and controlled:
            self.stats.missed_commands += 1
        # 5. safety (no controller yet: every output safe, which is not a fault)
        applied = self.safety.check(k, requested, controlled)
        if controlled and "watchdog" in self.safety.latched and requested is None:
            self.slot.lost = True
            self.safety.event(k, "controller", f"controller {self.slot.name!r} lost (watchdog): its slot is free")
        # 6. out to the DACs
        for bank in self.ds.banks:
            self._send(bank.frame_id, bank.encode([applied[self._outputs_index[d.name]] for d in bank.dacs]))
        if realtime:
            # answers that came late (after the measurement window) belong to this sample: take
            # them now, off the next slot's critical path, so none passes for the next SYNC's
            # answer (lockstep waits for every answer, so it has none)
            disp.poll(bus, k)
        applied_q = [self.ds.dacs[n].volts for n in self.outputs]
        self._applied_prev = applied_q
        # 7. record, observers, status
        turn = (self._cmd_ns - self._pub_ns) if requested is not None else -1
        if self.recorder is not None:
            clipped = 0
            for i, c in enumerate(self.safety.clipped):
                if c:
                    clipped |= 1 << i
            self.recorder.append(k, t, values, requested if requested is not None else [math.nan] * len(self.outputs),
                                 applied_q, self.safety.faults_word, clipped, requested is None and controlled,
                                 (time.monotonic_ns() / 1e9) - self._started, late_ns / 1000.0,
                                 turn / 1000.0 if turn >= 0 else math.nan, skipped, late_inputs)
            if self.safety.events:
                for e in self.safety.events:
                    self.recorder.event(e.k, e.kind, e.detail, e.latched)
        if self.safety.events:
            self._recent_events(self.safety.events)
            self.safety.events.clear()
        # (EVENTS, not poll(): pyzmq's Socket.poll builds a Poller each call, ~20 us)
        if self.obs.getsockopt(zmq.EVENTS) & zmq.POLLIN or self._observers:
            while self.obs.getsockopt(zmq.EVENTS) & zmq.POLLIN:   # (un)subscriptions: b"\x01..." / b"\x00..."
                msg = self.obs.recv()
                self._observers += 1 if msg[:1] == b"\x01" else -1
            if self._observers > 0:
                msg = {"type": "sample", "k": k, "t": t, "x": values, "a": applied_q, "faults": faults}
                if ages is not None:
                    msg["age"] = ages
                self.obs.send(pack(msg), zmq.NOBLOCK)
        self.stats.samples += 1
        if realtime:
            self.stats.late_ns.append(late_ns)
        if turn >= 0:
            self.stats.turnaround_ns.append(turn)
        if self.stat.getsockopt(zmq.EVENTS) & zmq.POLLIN:
            self._answer_status(k)

    def _ages(self, k: int) -> list:
        """Per signal (sample order): samples since its input's last frame, None if none came."""
        return [d.age(k) for d, n in zip(self.inputs, self._n_signals) for _ in range(n)]

    def _send(self, fid: int, data: bytes) -> None:
        """Send on the device bus; a failed send (a full CAN TX queue, say) is counted and the
        loop goes on: the node holds its last command, and a silent device trips stale_sensor."""
        try:
            self.bus.send(fid, data)
        except TransportError as exc:
            self.stats.bus_errors += 1
            n = self.stats.bus_errors
            if n & (n - 1) == 0:
                log.warning("bus send failed (%d so far): %s", n, exc)

    def _recent_events(self, evs) -> None:
        """Keep the last 50 events for ``hil status``."""
        self._recent.extend(e.to_dict() for e in evs)
        del self._recent[:-50]

    # ------------------------------------------------------------------ controller socket
    def _ctl_ready(self, timeout_s: float) -> bool:
        """Is a message waiting on the control socket? Waits up to ``timeout_s`` (us resolution:
        ZeroMQ's own poll counts in whole ms, too coarse inside a 1 ms period)."""
        if self.ctl.getsockopt(zmq.EVENTS) & zmq.POLLIN:
            return True
        if timeout_s <= 0:
            return False
        select.select([self._ctl_fd], [], [], timeout_s)
        return bool(self.ctl.getsockopt(zmq.EVENTS) & zmq.POLLIN)

    def _service_sockets(self, wait_ms: int = 0, k: int | None = None, wait_ns: int | None = None) -> None:
        """Handle what arrived on the control socket, waiting up to ``wait_ms`` (or ``wait_ns``) for it."""
        if not self._ctl_ready(wait_ns / 1e9 if wait_ns is not None else wait_ms / 1000.0):
            return
        while True:
            try:
                identity, data = self.ctl.recv_multipart(zmq.NOBLOCK)[:2]
            except (zmq.Again, ValueError):
                return
            try:
                self._handle(identity, data, k)
            except Exception as exc:   # one bad message must never stop the sample loop
                log.exception("controller message could not be handled")
                self._refuse(identity, f"message could not be handled: {type(exc).__name__}: {exc}"[:300])

    def _refuse(self, identity: bytes, reason: str, refused: str | None = None, k: int | None = None) -> None:
        self.stats.refused_messages += 1
        msg = {"type": "error", "reason": reason, "refused": refused}
        if k is not None:
            msg["k"] = k
        self.ctl.send_multipart((identity, pack(msg)))

    def _handle(self, identity: bytes, data: bytes, k: int | None) -> None:
        try:
            msg = unpack(data)
        except ProtocolError as exc:
            self._refuse(identity, exc.reason)
            return
        t = msg["type"]
        if t == "hello":
            self._hello(identity, msg, k)
        elif t == "command":
            self._command(identity, msg, k)
        elif t == "bye":
            if self.slot is not None and self.slot.identity == identity:
                self.safety.event(self.k, "controller", f"controller {self.slot.name!r} said bye")
                self.slot = None
        else:
            self._refuse(identity, f"a controller may send hello, command or bye, not {_brief(t)}", None)

    def _hello(self, identity: bytes, msg: dict, k: int | None) -> None:
        role = msg.get("role", "controller")
        name = str(msg.get("name", "controller"))[:64]
        if role == "observer":
            self.ctl.send_multipart((identity, pack({"type": "welcome", "rig": self.rig_info.to_dict(),
                                                     "observe": self.settings.endpoints.observe})))
            return
        if role != "controller":
            self._refuse(identity, f"role {_brief(role)} is not allowed; allowed: controller, observer", "hello")
            return
        outs = msg.get("outputs", list(self.outputs))
        if not isinstance(outs, list) or not outs or any(o not in self.outputs for o in outs):
            self._refuse(identity, f"outputs {_brief(outs)}: this rig's outputs are {', '.join(self.outputs)}", "hello")
            return
        if set(outs) != set(self.outputs):
            self._refuse(identity, f"a controller commands every output of this rig ({', '.join(self.outputs)}); asked for {_brief(outs)}", "hello")
            return
        s = self.slot
        if s is not None and s.identity != identity and not s.lost:
            self._refuse(identity, f"outputs {', '.join(sorted(set(outs) & set(s.outputs)))} are commanded by controller "
                                   f"{s.name!r} (connected since sample {s.since_k}); refused while it is connected", "hello")
            return
        if s is None or s.identity != identity:
            self.slot = ControllerSlot(identity, name, tuple(outs), self.k)
            self.safety.event(self.k, "controller", f"controller {name!r} connected" + (f", taking over from {s.name!r}" if s else ""))
        else:
            s.lost = False
        self.ctl.send_multipart((identity, pack({"type": "welcome", "rig": self.rig_info.to_dict()})))

    def _command(self, identity: bytes, msg: dict, k: int | None) -> None:
        s = self.slot
        if s is None or s.identity != identity:
            self._refuse(identity, "send hello first: this connection is not the rig's controller", "command")
            return
        ck = msg.get("k")
        if k is None or ck != k or self._cmd is not None:
            what = "no sample is being served" if k is None else (
                f"sample {k} is already commanded" if ck == k else f"it answers sample {_brief(ck)}, the gateway is serving sample {k}")
            s.refused += 1
            self._refuse(identity, f"command refused: {what}", "command", ck if isinstance(ck, int) else None)
            return
        u = msg.get("u")
        n = len(self.outputs)
        if isinstance(u, dict):
            if set(u) - set(self.outputs):
                s.refused += 1
                self._refuse(identity, f"unknown outputs {_brief(sorted(map(str, set(u) - set(self.outputs))))}; outputs: {', '.join(self.outputs)}", "command", k)
                return
            u = [u.get(o, math.nan) for o in self.outputs]
        if not isinstance(u, list) or len(u) != n or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in u):
            s.refused += 1
            self._refuse(identity, f"command 'u' must be {n} numbers (V) in the order {', '.join(self.outputs)}; got {_brief(u)}", "command", k)
            return
        self._cmd = [float(v) for v in u]
        self._cmd_ns = time.monotonic_ns()
        s.commands += 1
        if s.lost:
            s.lost = False

    # ------------------------------------------------------------------ status
    def _answer_status(self, k: int) -> None:
        try:
            msg = unpack(self.stat.recv(zmq.NOBLOCK))
            t = msg["type"]
            if t == "status":
                reply = {"type": "status", "status": self.status()}
            elif t == "reset":
                reply = {"type": "reset", "result": self.safety.reset(k), "status": self.status()}
                if self.safety.events:
                    self._recent_events(self.safety.events)
                    if self.recorder is not None:
                        for e in self.safety.events:
                            self.recorder.event(e.k, e.kind, e.detail, e.latched)
                    self.safety.events.clear()
            else:
                reply = {"type": "error", "reason": f"the status socket answers status and reset, not {_brief(t)}"}
        except ProtocolError as exc:
            reply = {"type": "error", "reason": exc.reason}
        except zmq.Again:
            return
        except Exception as exc:       # a status request must never stop the sample loop
            log.exception("status request could not be answered")
            reply = {"type": "error", "reason": f"status request failed: {type(exc).__name__}: {exc}"[:300]}
        self.stat.send(pack(reply))

    def status(self) -> dict:
        s = self.slot
        st = self.stats
        lat = sorted(st.late_ns)
        turn = sorted(st.turnaround_ns)

        def pct(xs, p):
            return round(xs[int(p * (len(xs) - 1))] / 1000.0, 1) if xs else None

        return {
            "rig": self.rig.name, "machine": self.rig.machine, "mode": self.mode, "sample": self.k,
            "samples": st.samples, "sample_period_s": self.T, "uptime_s": round(time.monotonic() - self._started, 3),
            "controller": None if s is None else {"name": s.name, "connected": not s.lost, "since_k": s.since_k,
                                                  "commands": s.commands, "refused": s.refused},
            "safety": self.safety.status(),
            "faults": sorted(self.safety.latched),
            "recent_events": self._recent[-20:],
            "timing": {"skipped_slots": st.skipped, "missed_commands": st.missed_commands,
                       "refused_messages": st.refused_messages, "bus_send_errors": st.bus_errors,
                       "samples_with_late_inputs": st.late_inputs,
                       "out_of_step_heartbeats": self.ds.nodes.out_of_step,
                       "p50_late_us": pct(lat, 0.5), "p99_late_us": pct(lat, 0.99), "max_late_us": pct(lat, 1.0),
                       "p50_turnaround_us": pct(turn, 0.5), "p99_turnaround_us": pct(turn, 0.99)},
            "drivers": self.ds.status(self.k),
            "record": self.record_path,
            "realtime_setup": self.rt_got,
        }

    def summary(self) -> dict:
        st = self.status()
        st.pop("drivers", None)
        return st
