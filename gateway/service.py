"""The gateway service: the sample loop between the device nodes and one controller.

One sample k (docs/gateway.md), :meth:`GatewayService._sample`, reads as its steps:

    sync -> collect -> publish -> await command -> safety -> apply -> record

1. ``SYNC(k)`` on the device transport (:meth:`_sync`);
2. the device nodes answer and the drivers decode (:meth:`_measurements`; how long is waited is the
   clock's: lockstep until every live input and due heartbeat is in, realtime until
   ``measure_budget`` of the period);
3. ``Sample(k, t, values)`` to the controller (:meth:`_publish`, through :mod:`gateway.link`);
4. ``Command(k, values)`` back (the clock's ``await_command``: lockstep waits for it; realtime
   until ``command_deadline``, else the previous command holds (for ``[safety]
   hold_command_samples``, then it ramps to safe) and the miss is counted);
5. the safety supervisor decides what is applied (:meth:`_safety`);
6. the DAC frames go out (:meth:`_apply`); the nodes hold them for the next period;
7. the sample's :class:`~gateway.frame.Frame` (what was read, decided and written, and its
   timing) goes to the sinks (:meth:`_finish`: the record, the bus log, the observers), the safety
   events are drained (:meth:`_drain_events`, the one place), the statistics counted and the
   status socket answered: during the next sample's wait for its command, so it costs the loop
   nothing while the controller computes (the last frame is finished when the loop ends).

The realtime/lockstep differences are in two clock objects (:mod:`gateway.clock`), the
controller's socket and protocol in :class:`gateway.link.ControllerLink`. Nothing on this path
allocates more than a few small lists, logs per sample, or imports anything.
"""
from __future__ import annotations

import gc
import logging
import math
import os
import time
from dataclasses import dataclass, field

import zmq

from drivers.errors import TransportError
from drivers.schema import load_schema
from drivers.transport import open_transport
from drivers.transport.buslog import BusLog, LoggedTransport
from drivers.transport.buslog import check_path as check_bus_log
from drivers.transport.shm import reap_stale
from hilconf import shm
from hilconf.procstats import LoopCost, Profile
from hilconf.signals import StopOnSignals
from hillink.curve import keys_dir
from hillink.protocol import (
    LANE_SPIN_ALWAYS_US,
    LANE_SPIN_US,
    OutputInfo,
    ProtocolError,
    RigInfo,
    SignalInfo,
    pack,
    unpack,
)

from . import __version__
from .clock import CLOCK_SPIN_S, LockstepSampleClock, RealtimeSampleClock, realtime_setup, usable_cpus
from .config import RigConfig
from .curve import CurveServer, check_private_ipc
from .frame import BusLogSink, FramePair, ObserverSink, RecordSink, Sink
from .instance import InstanceLock, bus_key
from .link import ControllerLink, bounded_socket, brief
from .recorder import Recorder
from .safety import SafetySupervisor

log = logging.getLogger("gateway.service")
_EVENTS, _POLLIN = int(zmq.EVENTS), int(zmq.POLLIN)     # (pyzmq's enums cost ~1.5 us an operation)
#: the observer and status sockets are looked at every this many samples (~2 us a look), and
#: at least every SIDE_SOCKETS_NS (a lockstep loop waiting on a slow controller still answers)
SIDE_SOCKETS_EVERY = 8
SIDE_SOCKETS_NS = 2_000_000
MODES = ("realtime", "lockstep")
@dataclass
class LoopStats:
    samples: int = 0
    skipped: int = 0
    missed_commands: int = 0
    late_inputs: int = 0        # samples sent to the controller with a live input's frame missing
    bus_errors: int = 0
    # the last 10 000 of each (a gateway runs for hours: a list would grow ~100 MB an hour), in
    # array rings: a status request takes their percentiles in ~0.2 ms (sorting two 10 000-long
    # deques took ~4 ms inside the sample loop: a `hil status` or a scope cost skipped slots)
    late_ns: "Ring" = field(default_factory=lambda: Ring(10_000))
    turnaround_ns: "Ring" = field(default_factory=lambda: Ring(10_000))


class Ring:
    """The last ``n`` values appended (int64 ns), and their percentiles."""

    __slots__ = ("buf", "i", "full")

    def __init__(self, n: int):
        from array import array
        self.buf = array("q", bytes(8 * n))     # (an array's item store is ~10x cheaper than numpy's)
        self.i = 0
        self.full = False

    def append(self, v: int) -> None:
        self.buf[self.i] = v
        self.i += 1
        if self.i == len(self.buf):
            self.i, self.full = 0, True

    def values(self):
        import numpy as np
        v = np.frombuffer(self.buf, np.int64)                # (no copy)
        return v if self.full else v[:self.i]

    def percentiles_us(self, ps) -> list:
        """``ps`` (fractions) of what is held, us at 0.1 (None each when empty); the order
        statistic at ``int(p * (n - 1))``, as before."""
        import numpy as np
        v = self.values()
        n = len(v)
        if not n:
            return [None] * len(ps)
        idx = sorted({int(p * (n - 1)) for p in ps})
        part = np.partition(v, idx)
        return [round(float(part[int(p * (n - 1))]) / 1000.0, 1) for p in ps]


class GatewayService:
    #: systemd's notify socket (:class:`gateway.sdnotify.Notifier`), set before :meth:`run` by
    #: ``hil gateway`` under a ``Type=notify`` unit; None: nothing is sent
    notifier = None
    _ping_every = 0                 # samples between watchdog pings (0: none)
    _next_ping_k = 0
    _next_poll_k = 0
    _ping_due_s = 0.0               # (before the loop: the join's pings, by the clock)
    #: set before :meth:`run` (``--state-dir``) when the gateway before this one did not end
    #: cleanly (:class:`gateway.runmarker.RunMarker`): latched as ``unclean_restart`` at sample 0
    unclean_previous: str | None = None

    def __init__(self, rig: RigConfig, mode: str = "lockstep", record: str | None = None,
                 duration_s: float | None = None, max_samples: int | None = None,
                 rt_priority: int | None = None, cpu: int | None = None, wait_controller_s: float | None = None,
                 context: zmq.Context | None = None, stop_on_bye: bool = False, bus_log: str | None = None):
        if mode not in MODES:
            raise ValueError(f"mode {mode!r} is not allowed; allowed: {', '.join(MODES)}")
        self.rig = rig
        self.mode = mode
        self.T = rig.sample_period_s
        self.settings = rig.gateway
        self._init_drivers()
        self._init_safety()
        self.max_samples = max_samples if max_samples is not None else (
            None if duration_s is None else int(round(duration_s / self.T)))
        self.record_path = record
        self.bus_log_path = str(check_bus_log(bus_log)) if bus_log else None   # refused before anything opens
        self.buslog: BusLog | None = None
        self.rt = (rt_priority, cpu)
        self.stop_on_bye = stop_on_bye
        self.wait_controller_s = self.settings.wait_controller_s if wait_controller_s is None else wait_controller_s
        # lockstep always waits for a controller first; realtime when asked (a launcher starting the
        # controller beside it: its start-up, importing torch say, then runs before the loop, not
        # beside it on a core a node needs)
        self.wait_first = mode == "lockstep" or wait_controller_s is not None
        self._ctx = context or zmq.Context.instance()
        self.link: ControllerLink | None = None
        self.clock = None
        self.stats = LoopStats()
        self.k = 0
        self.recorder = None
        self._stop = False
        self._started = time.monotonic()
        self._init_loop_state()

    def _init_drivers(self) -> None:
        """Build the rig's drivers from the schema; the inputs, outputs and signals the loop reads them by."""
        self.schema = load_schema()
        self.ds = self.rig.drivers.build(self.schema)
        self.inputs = list(self.ds.inputs.values())
        self._input_items = tuple(self.ds.inputs.items())
        self.outputs = tuple(self.ds.dacs)
        self.signal_info = tuple(SignalInfo(n, u) for d in self.inputs for n, u in d.sample_signals())
        self._n_signals = tuple(len(d.sample_signals()) for d in self.inputs)   # per input, for the ages
        self._nan_values = tuple((math.nan,) * n for n in self._n_signals)
        self._absent_ages: list | None = None
        self._absent_n = 0

    def _init_safety(self) -> None:
        """The rig's description for controllers, and the safety supervisor over the outputs (V), watching the bus."""
        rig, dacs = self.rig, self.ds.dacs
        self.rig_info = RigInfo(rig.name, rig.machine, self.T, self.mode, self.signal_info,
                                tuple(OutputInfo(n, "V", d.min_V, d.limit_V, d.safe_code * d.volts_per_code)
                                      for n, d in dacs.items()),
                                {"schema_version": self.schema.version,
                                 "output_scales": {n: {"per_V": d.cfg.per_V, "unit": d.cfg.per_V_unit}
                                                   for n, d in dacs.items() if d.cfg.per_V is not None}})
        self.safety = SafetySupervisor(rig.safety, self.outputs, {n: d.limit_V for n, d in dacs.items()},
                                       {n: d.safe_code * d.volts_per_code for n, d in dacs.items()}, self.ds.inputs, self.T,
                                       {n: d.volts_per_code for n, d in dacs.items()})
        # the ids only the gateway sends: received, they are another sender's (bus_intrusion)
        self.ds.dispatcher.guard(self.ds.sent_ids())
        self.safety.watch_bus(self.ds.dispatcher)
        self.safety.watch_nodes(self.ds.nodes, self.ds.input_nodes or {})
        kept = [f for f in ("bus_off", "unclean_restart") if f not in rig.safety.resettable]
        if kept:                # (a lab's rig file from before they existed: its resettable list lacks them)
            log.warning("[safety] resettable does not list %s: `hil reset` cannot clear %s on this rig, only a restart "
                        "of the gateway (add %s to the list)", ", ".join(kept), "them" if len(kept) > 1 else "it",
                        ", ".join(f'"{f}"' for f in kept))

    def _init_loop_state(self) -> None:
        """The sample loop's per-output tables, the DACs' previous values (V) and its bookkeeping."""
        index = {n: i for i, n in enumerate(self.outputs)}
        # per DAC bank, the indices of its channels in the output order; the DACs in output order
        self._bank_outputs = [(b, [index[d.name] for d in b.dacs], b.every_samples) for b in self.ds.banks]
        self._dac_list = [self.ds.dacs[n] for n in self.outputs]
        # what the DACs held over the previous period (they start at their safe values)
        self._applied_prev = [d.safe_code * d.volts_per_code for d in self.ds.dacs.values()]
        self._recent: list = []
        self._out_of_step = 0
        self.rt_got: dict = {}
        self._start = self.ds.program_start        # the PMAC's program-start output, or None
        self._started_slot = None                  # the controller session the program was started for
        self._start_requested = False
        self.cost = LoopCost()                     # CPU and wake-ups per sample over the loop
        self._side_ns = 0                          # when the observer and status sockets were last looked at
        self._frames = FramePair()                 # this sample's frame, and the last one's until finished
        self._sinks: list[Sink] = []               # what takes each finished frame (set when opened)
        self._observe_sink: ObserverSink | None = None
        self._profile = Profile("gateway")
        self.curve = None                          # the CURVE server of TCP endpoints (gateway.curve)
        self._recorder_told = False                # the recorder's failure was handed to the safety supervisor

    # ------------------------------------------------------------------ set-up
    def _open(self) -> None:
        eps = self.settings.endpoints
        self.lock = InstanceLock(eps, self.rig.name, bus_key(self.rig.transport))
        self.lock.acquire()                        # one gateway per rig and bus: refused before anything is bound
        for p in self.lock.cleaned:
            log.info("removed a dead gateway's endpoint %s", p)
        if shm.available() is None:
            # shared-memory carrier segments and controller lanes of dead processes (SIGKILL)
            for p in reap_stale():
                log.info("removed a dead process's shared memory %s", p)
        try:
            self.bus = open_transport(self.rig.transport, role="master")
        except Exception:
            self.lock.release()
            raise
        if self.bus_log_path:
            t = self.rig.transport
            try:
                self.buslog = BusLog(self.bus_log_path, t.channel if t.carrier == "can" else t.carrier)
            except Exception:
                self.bus.close()
                self.lock.release()
                raise
            self.bus = LoggedTransport(self.bus, self.buslog)
        self.safety.watch_transport(self.bus)      # can_bus: the CAN controller's state, its restart
        self._poll_state = self.bus.poll_state if self.bus.polls_state else None
        self._poll_every = max(1, round(1.0 / self.T))
        # (transport.wait = "spin": the lane's ends never sleep)
        self.link = ControllerLink(self._ctx, self.outputs, self.rig_info, eps.observe, self.safety.event, lambda: self.k,
                                   LANE_SPIN_ALWAYS_US if self.rig.transport.spinning else LANE_SPIN_US,
                                   lambda k, detail: self.safety.failed(k, "controller", detail))
        # every socket bounded (MAX_MESSAGE_BYTES): an oversized message drops its sender unread
        self.obs = bounded_socket(self._ctx, zmq.XPUB)      # XPUB: it sees observers (un)subscribe
        self.stat = bounded_socket(self._ctx, zmq.REP)
        try:
            self._secure(eps)
            self.link.bind(eps.control)
            self.obs.bind(eps.observe)
            self.stat.bind(eps.status)
        except (zmq.ZMQError, RuntimeError) as exc:
            self._close_sockets()
            self.bus.close()
            self.lock.release()
            raise RuntimeError(f"cannot bind the gateway's endpoints ({eps.control}, {eps.observe}, {eps.status}): {exc}; "
                               "is another gateway running on this rig?") from exc
        if self.record_path:
            self.recorder = self._open_recorder()
        self._observe_sink = ObserverSink(self.obs)
        self._sinks = ([RecordSink(self.recorder, self.link, len(self.outputs), self._started)] if self.recorder else []) \
            + ([BusLogSink(self.buslog)] if self.buslog is not None else []) + [self._observe_sink]
        st = self.settings
        if self.mode == "realtime":
            # (transport.wait = "spin": the clock spins the whole period, it never sleeps)
            self.clock = RealtimeSampleClock(self.T, self.bus, self.ds.dispatcher, self.link,
                                             st.measure_budget, st.command_deadline,
                                             spin_s=self.T if self.rig.transport.spinning else CLOCK_SPIN_S)
        else:
            self.clock = LockstepSampleClock(self.bus, self.ds.dispatcher, self.ds.nodes, self.link,
                                             st.lockstep_timeout_s, lambda: self._stop)

    def _secure(self, eps) -> None:
        """TCP endpoints: CURVE (gateway.curve); ipc endpoints: a directory only this user opens."""
        for ep in (eps.control, eps.observe, eps.status):
            check_private_ipc(ep)
        tcp = [(ep, s) for ep, s in ((eps.control, self.link.sock), (eps.observe, self.obs), (eps.status, self.stat))
               if ep.startswith("tcp://")]
        if not tcp:
            return
        st = self.settings
        self.curve = CurveServer(self._ctx, st.curve_public_key, st.curve_secret_file or str(keys_dir() / "gateway.key_secret"),
                                 st.curve_clients_dir or str(keys_dir() / "clients"))
        for _, sock in tcp:
            self.curve.secure(sock)
        self.curve.start()

    def _close_sockets(self) -> None:
        if self.curve is not None:
            self.curve.stop([self.link.sock, self.obs, self.stat] if self.link is not None else [])
            self.curve = None
        if self.link is not None:
            self.link.close()
        for name in ("obs", "stat"):
            s = getattr(self, name, None)
            if s is not None:
                s.close(0)

    def stop(self, *_args) -> None:
        self._stop = True

    def _open_recorder(self) -> Recorder:
        attrs = {"rig": self.rig.resolved(), "software_version": __version__, "mode": self.mode,
                 "schema_version": self.schema.version, "sample_period_s": self.T, "rig_name": self.rig.name,
                 "wall_origin_monotonic_s": self._started, "record_writer": self.settings.record_writer}
        g = self.settings
        return Recorder(self.record_path, [s.name for s in self.signal_info], [s.unit for s in self.signal_info],
                        self.outputs, attrs, writer=g.record_writer, loop_cpus=self._loop_cpus(),
                        rotate_rows=int(round(g.record_rotate_s / self.T)), rotate_bytes=int(g.record_rotate_mb * 1e6))

    def _loop_cpus(self) -> tuple[int, ...]:
        """The CPUs the loop will run on, which the record's writer process keeps off: ``--cpu``'s,
        or the CPUs this process was confined to (``taskset``, a unit's ``CPUAffinity``), if not all."""
        if self.rt[1] is not None:
            return (self.rt[1],)
        mine = os.sched_getaffinity(0)
        return tuple(sorted(mine)) if mine != usable_cpus() else ()     # (isolcpus: isolated CPUs are not ours)

    # ------------------------------------------------------------------ run
    def run(self, on_ready=None) -> dict:
        """Run until stopped (SIGTERM/SIGINT), ``duration_s`` or ``max_samples``; returns the summary.

        ``on_ready(service)`` is called once the endpoints are bound (launchers wait for it)."""
        self._open()
        if on_ready is not None:
            on_ready(self)
        if self.notifier is not None and self.notifier.ping_every_s:   # (a systemd unit's watchdog)
            self._ping_every = max(1, int(self.notifier.ping_every_s / self.T))
        if self.unclean_previous:
            self.safety.failed(0, "restart", self.unclean_previous)
            self._drain_events()
        signals = StopOnSignals(self.stop).install()
        gc.collect()
        gc.freeze()
        try:
            if self.mode == "realtime":
                self.rt_got = realtime_setup(*self.rt)
            if self.wait_first:
                self._wait_for_controller()
            self._join_devices()
            if self.notifier is not None:     # a systemd unit (Type=notify): ready once it serves
                self.notifier.ready(self.status_line())
            self._loop()
        finally:
            self._shutdown()
            signals.restore()
            gc.unfreeze()
        return self.summary()

    def _shutdown(self) -> None:
        if self.notifier is not None:
            self.notifier.stopping(f"stopping at sample {self.k}, outputs safe; " + self.status_line())
        # actuators to their safe values (a few times: a frame can be lost on a busy bus)
        try:
            for _ in range(3):
                for fid, data in self.ds.safe_frames():
                    self.bus.send(fid, data)
        except Exception:  # the bus may be what failed
            log.exception("could not send the safe outputs at shutdown")
        try:
            self._finish()                         # (the loop ended by an exception: its last frame)
        except Exception:
            log.exception("the last record row could not be written")
        self._drain_events()
        if self.recorder is not None:
            try:
                self.recorder.close()
            except Exception:                      # (the lock, sockets and bus are released whatever the disk did)
                log.exception("the record could not be closed")
        self.bus.close()
        self._close_sockets()
        self.lock.release()                        # and the ipc socket files with it

    def _done(self) -> bool:
        return (self._stop or (self.max_samples is not None and self.k >= self.max_samples)
                or (self.stop_on_bye and self.link.said_bye))

    def _wait_for_controller(self) -> None:
        """Wait for a controller first: lockstep (the run is deterministic only with one from sample
        0), and realtime when asked (``wait_controller_s`` given: :attr:`wait_first`)."""
        deadline = time.monotonic() + self.wait_controller_s
        while self.link.slot is None and time.monotonic() < deadline and not self._stop:
            self.link.service(0.02)
            self._ping_before_loop("waiting for a controller")

    def _ping_before_loop(self, doing: str) -> None:
        """systemd's watchdog before the loop runs (waiting for a controller, the join): by the clock."""
        if self._ping_every and time.monotonic() >= self._ping_due_s:
            self._ping_due_s = time.monotonic() + self.notifier.ping_every_s
            self.notifier.ping(f"starting: {doing}")

    def _loop(self) -> None:
        clock = self.clock
        clock.start()
        k = 0
        self._profile.start()
        self.cost.start()
        while not self._done():
            k, late_ns, skipped = clock.next_slot(k)
            if skipped:
                self.stats.skipped += skipped
                self.safety.event(k, "overrun", f"{skipped} sample slot(s) skipped: the loop was late by more than T/2")
            self.k = k
            if self.max_samples is not None and k >= self.max_samples:
                break
            self._sample(k, late_ns, skipped)
            k += 1
        self._finish()
        self.cost.stop(self.stats.samples)
        self._profile.stop()
        self.k = k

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
            self._ping_before_loop("joining the devices")
            if first is None and any(d.last_k == 0 for d in self.inputs):
                first = time.monotonic()
            if first is not None and (all(d.last_k == 0 for d in self.inputs)
                                      or time.monotonic() - first > self.settings.join_grace_s):
                break
        self._drain_join()
        live = [d for d in self.inputs if d.last_k == 0]
        for n, d in self.ds.inputs.items():   # absent devices are not waited for
            if d.last_k != 0:
                node_heard = any(d2.last_k == 0 for n2, d2 in self.ds.inputs.items()
                                 if set(self.ds.input_nodes[n2]) & set(self.ds.input_nodes[n]))
                if self.safety.mark_absent(n, 0, node_heard):
                    log.warning("input %s (%s) has not answered yet: %s held safe until it does (state: waiting "
                                "for inputs; start its device, `hil virtual` for a virtual rig)", n, d.message,
                                ", ".join(self.rig.safety.feeds[n]))
                elif node_heard or self.safety.read_by(n):
                    log.warning("input %s (%s) did not answer SYNC(0): treated as silent%s", n, d.message,
                                f" ({', '.join(self.safety.read_by(n))} cannot see it)" if self.safety.read_by(n) else "")
                else:                         # (feeds no output, read by no interlock: a CNC without its dynamometer)
                    log.info("input %s (%s) did not answer SYNC(0): treated as silent (it feeds no output)", n, d.message)
        # the declared nodes that answered the join send heartbeats from now on: each is due (and
        # waited for in lockstep) from its first slot; a node with no input here is expected too
        nodes = self.ds.nodes
        heard = {node for name, d in self.ds.inputs.items() if d.last_k == 0 for node in self.ds.input_nodes[name]}
        with_inputs = {node for ns in self.ds.input_nodes.values() for node in ns}
        for node, st in nodes.nodes.items():
            if node in heard or node not in with_inputs:
                nodes.expect(node, 0)
            else:
                feeds = any(node in ns and name in self.rig.safety.feeds for name, ns in self.ds.input_nodes.items())
                (log.warning if feeds else log.info)("node %d (%s) did not answer SYNC(0): its heartbeats are not "
                                                     "waited for", node, st.name)
        if not live:
            log.warning("no device answered SYNC(0) on %s; running with every input stale", self.bus.description)
        # from the loop's SYNC(0) on, a device answers each SYNC once (the join repeats SYNC(0))
        self.ds.dispatcher.answer_once_per_sample()

    def _drain_join(self) -> None:
        """Take what is still in flight after the join until the bus is quiet 30 ms (at most 1 s:
        a bus that never goes quiet has another master on it)."""
        quiet_until = time.monotonic() + 0.03
        give_up = time.monotonic() + 1.0
        while time.monotonic() < min(quiet_until, give_up) and not self._stop:
            f = self.bus.recv(0.005)
            if f is not None:
                self.ds.dispatcher.dispatch(f, 0)
                quiet_until = time.monotonic() + 0.03

    # ------------------------------------------------------------------ one sample
    def _sample(self, k: int, late_ns: int, skipped: int) -> None:
        live, before = self._sync(k)
        self.clock.collect(k, live, before)
        values, ages, late_inputs = self._measurements(k)
        faults = list(self.safety.latched)
        self._publish(k, values, ages, faults)
        self._finish()                          # the previous sample's frame, while the controller works
        self.clock.await_command(k)
        requested = self.link.command
        controlled = self.link.controlled
        applied = self._safety(k, requested, controlled)
        if self._start is not None:
            self._program_start(k, requested is not None and controlled)
        self._apply(applied, k)
        self.clock.after_apply(k)
        self._fill(self._frames.current, k, values, ages, faults, requested, controlled, late_ns, skipped, late_inputs)
        self._frames.finish()
        if self._poll_state is not None and k >= self._next_poll_k:
            self._next_poll_k = k + self._poll_every
            self._poll_state()                  # an adapter's status word (pcan), once a second
        if self._ping_every and k >= self._next_ping_k:         # (k jumps over skipped slots: >=, not %)
            self._next_ping_k = k + self._ping_every
            self.notifier.ping(self.status_line())     # systemd's watchdog: the loop is alive

    def _sync(self, k: int) -> tuple[list, list]:
        """SYNC(k); the live inputs and their frame counts (an input has answered when its count moved on)."""
        silent = self.safety.silent        # (safety.is_live and InputDriver.due, inlined)
        live = [d for n, d in self._input_items if silent[n] < d.stale_after_samples
                and (d.every_samples == 1 or k % d.every_samples == 0)]
        before = [d.frames for d in live]
        self._send(*self.ds.sync_frame(k))
        return live, before

    def _measurements(self, k: int) -> tuple[list, list | None, int]:
        """(values in sample order, ages or None when all are fresh, live inputs late)."""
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
        return values, ages, late_inputs

    def _publish(self, k: int, values: list, ages: list | None, faults: list) -> None:
        msg = {"type": "sample", "k": k, "t": k * self.T, "x": values, "faults": faults, "a": self._applied_prev}
        if ages is not None:
            msg["age"] = ages
        held = self.safety.held
        if held:                                # output -> the fault holding it safe
            msg["held"] = held
        if self.safety.take_resumed(k):         # a reset released held outputs: re-initialise
            msg["resumed"] = True
        self.link.publish(msg)

    def _safety(self, k: int, requested: list | None, controlled: bool) -> list:
        # a controller the watchdog gave up on holds no slot: no more misses are counted against it
        # (a reset then holds), and a new controller may take over
        if requested is None and controlled:
            self.stats.missed_commands += 1
        # no controller yet: every output safe, which is not a fault
        applied = self.safety.check(k, requested, controlled)
        # (one that said hello, again or taking over a lost slot, is given the watchdog's samples
        # from its hello, then the watchdog's count of misses in a row: lost at once, it could
        # never come back without a reset; lost at one late command, it could not stay)
        slot = self.link.slot
        if controlled and requested is None and slot is not None and "watchdog" in self.safety.latched \
                and min(self.safety.missed, k - slot.hello_k) >= self.rig.safety.watchdog_samples:
            self.link.lose(k)
        return applied

    def _program_start(self, k: int, commanded: bool) -> None:
        """Start the PMAC program (``[drivers.*] kind = "pmac_start"``): on ``hil pmac start``, and
        with ``start_on = "controller"`` at the first sample a new controller session commands. The
        frame goes out with this sample's commands; the program's first step is the next period."""
        st = self._start
        slot = self.link.slot
        if self._start_requested or (commanded and st.cfg.start_on == "controller" and slot is not self._started_slot):
            why = "requested" if self._start_requested else f"controller {slot.name!r} started"
            self._start_requested = False
            self._started_slot = slot
            run = st.start(k)
            self.safety.event(k, "program_start", f"PMAC program run {run} ({why})")

    def _apply(self, applied: list, k: int) -> None:
        for bank, where, every in self._bank_outputs:
            if every == 1 or k % every == 0:       # (a periodic bank between its frames: the node holds the last)
                self._send(bank.frame_id, bank.encode([applied[i] for i in where]))
        if self._start is not None:
            f = self._start.frame()
            if f is not None:
                self._send(*f)
        self._applied_prev = [d.volts for d in self._dac_list]    # as quantised by the DACs

    def _fill(self, f, k: int, values: list, ages, faults: list, requested, controlled: bool, late_ns: int,
              skipped: int, late_inputs: int) -> None:
        """Sample ``k``'s frame, taken when the sample ends (the sinks get it during the next
        sample's wait for its command: :meth:`_sample`)."""
        clipped = 0
        if self.recorder is not None:          # (only a record keeps it)
            for i, c in enumerate(self.safety.clipped):
                if c:
                    clipped |= 1 << i
        f.k, f.t_s, f.late_ns, f.skipped, f.late_inputs = k, k * self.T, late_ns, skipped, late_inputs
        f.values, f.ages, f.faults, f.requested, f.controlled = values, ages, faults, requested, controlled
        f.applied, f.turnaround_ns, f.trace = self._applied_prev, self.link.turnaround_ns(), self.link.trace
        f.faults_word, f.clipped, f.wall_ns = self.safety.faults_word, clipped, time.monotonic_ns()

    def _finish(self) -> None:
        """The last sample's frame to the sinks; the safety events drained; the statistics; the
        status socket answered when the side sockets are due."""
        f = self._frames.take()
        if f is None:
            return
        f.side = side = f.k % SIDE_SOCKETS_EVERY == 0 or f.wall_ns - self._side_ns > SIDE_SOCKETS_NS
        if side:
            self._side_ns = f.wall_ns
        for sink in self._sinks:
            sink.on_sample(f)
        self._drain_events()
        st = self.stats
        st.samples += 1
        if self.mode == "realtime":
            st.late_ns.append(f.late_ns)
        if f.turnaround_ns >= 0:
            st.turnaround_ns.append(f.turnaround_ns)
        if side:
            rec = self.recorder
            if rec is not None and rec.failed is not None and not self._recorder_told:
                self._recorder_told = True          # (the writer stopped: the recorder fault)
                self.safety.failed(f.k, "recorder", rec.failed)
            if self.stat.getsockopt(_EVENTS) & _POLLIN:
                self._answer_status(f.k)

    def _drain_events(self) -> None:
        """The safety events since the last drain: into the record and the recent list (``hil
        status``). The one place they are taken (after each sample, a reset, the shutdown)."""
        evs = self.safety.events
        if evs:
            if self.recorder is not None:
                for e in evs:
                    self.recorder.event(e.k, e.kind, e.detail, e.latched)
            self._recent_events(evs)
            evs.clear()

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

    # ------------------------------------------------------------------ status
    def _answer_status(self, k: int) -> None:
        try:
            msg = unpack(self.stat.recv(zmq.NOBLOCK))
            t = msg["type"]
            if t == "status":
                reply = {"type": "status", "status": self.status()}
            elif t == "start":
                if self._start is None:
                    reply = {"type": "error", "reason": f"rig {self.rig.name} has no program-start output "
                                                        "(a [drivers.*] table with kind = \"pmac_start\")"}
                else:
                    self._start_requested = True
                    reply = {"type": "start", "run": self._start.run + 1, "status": self.status()}
            elif t == "reset":
                reply = {"type": "reset", "result": self.safety.reset(k), "status": self.status()}
                self._drain_events()
            else:
                reply = {"type": "error", "reason": f"the status socket answers status, reset and start, not {brief(t)}"}
        except ProtocolError as exc:
            reply = {"type": "error", "reason": exc.reason}
        except zmq.Again:
            return
        except Exception as exc:       # a status request must never stop the sample loop
            log.exception("status request could not be answered")
            reply = {"type": "error", "reason": f"status request failed: {type(exc).__name__}: {exc}"[:300]}
        self.stat.send(pack(reply))

    def status_line(self) -> str:
        """The state in one line (systemd's STATUS=, ``systemctl status``)."""
        s = self.link.slot if self.link is not None else None
        state = ("waiting for inputs: " + ", ".join(self.safety.waiting)) if self.safety.waiting else "serving"
        return (f"{state}; sample {self.k}; faults: {', '.join(sorted(self.safety.latched)) or 'none'}; "
                f"controller: {'none' if s is None or s.lost else s.name}")

    def status(self) -> dict:
        s = self.link.slot if self.link is not None else None
        st = self.stats
        p50_late, p99_late, max_late = st.late_ns.percentiles_us((0.5, 0.99, 1.0))
        p50_turn, p99_turn = st.turnaround_ns.percentiles_us((0.5, 0.99))

        return {
            "rig": self.rig.name, "machine": self.rig.machine, "mode": self.mode, "sample": self.k,
            "state": ("waiting for inputs: " + ", ".join(self.safety.waiting)) if self.safety.waiting else "serving",
            "samples": st.samples, "sample_period_s": self.T, "uptime_s": round(time.monotonic() - self._started, 3),
            "controller": None if s is None else {"name": s.name, "connected": not s.lost, "since_k": s.since_k,
                                                  "commands": s.commands, "refused": s.refused},
            "safety": self.safety.status(),
            "faults": sorted(self.safety.latched),
            "recent_events": self._recent[-20:],
            "timing": {"skipped_slots": st.skipped, "missed_commands": st.missed_commands,
                       "refused_messages": self.link.refused_messages if self.link is not None else 0,
                       "ignored_messages": self.link.ignored_messages if self.link is not None else 0,
                       "unread_messages": self.link.unread_messages if self.link is not None else 0,
                       "bus_send_errors": st.bus_errors,
                       "samples_with_late_inputs": st.late_inputs,
                       "out_of_step_heartbeats": self.ds.nodes.out_of_step,
                       "p50_late_us": p50_late, "p99_late_us": p99_late, "max_late_us": max_late,
                       "p50_turnaround_us": p50_turn, "p99_turnaround_us": p99_turn},
            "drivers": self.ds.status(self.k),
            "bus": self._bus_status(),
            "security": self.curve.status() if self.curve is not None else {"curve": False},
            "program": None if self._start is None else self._start.status(),
            "record": self.record_path,
            "recording": self.recorder.status() if self.recorder is not None else None,
            "bus_log": None if self.buslog is None else {"path": self.bus_log_path, "frames": self.buslog.frames},
            "realtime_setup": self.rt_got,
            "process": self.cost.report(st.samples),
            "carrier": self.rig.transport.describe(),
        }

    def _bus_status(self) -> dict:
        d = self.ds.dispatcher
        st = getattr(getattr(self, "bus", None), "bus_state", None)
        return {"foreign_frames": d.foreign_total, "foreign_ids": d.foreign_ids(), "first_foreign_k": d.foreign_first_k,
                "last_foreign_k": d.foreign_last_k, "rejected": d.rejections(),
                "can": None if st is None else st.status()}

    def summary(self) -> dict:
        st = self.status()
        st.pop("drivers", None)
        return st
