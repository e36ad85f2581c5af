"""One sample as the loop reads, decides and writes it (:class:`Frame`), and what takes it once the
sample is over (the sinks: the record, the observers, the bus log), each with one ``on_sample``.

The loop keeps two frames and alternates between them (:class:`FramePair`): sample k fills one
while the other, sample k-1's, is handed to the sinks during sample k's wait for its command, so
nothing is allocated for a frame per sample and the sinks cost the loop nothing while the
controller computes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import zmq

from hillink.protocol import pack

_EVENTS, _POLLIN = int(zmq.EVENTS), int(zmq.POLLIN)     # (pyzmq's enums cost ~1.5 us an operation)


@dataclass(slots=True)
class Frame:
    """Sample ``k``: read (measurements), decided (the controller's command, the safety's outputs)
    and written (what the DACs hold), with its timing."""
    k: int = -1
    t_s: float = 0.0                          # k T, s
    late_ns: int = 0                          # how late the slot started (realtime), ns
    skipped: int = 0                          # sample slots skipped just before it
    values: list = field(default_factory=list)   # the measurements, in sample order (signals' units)
    ages: list | None = None                  # per signal, samples since measured; None: all fresh
    late_inputs: int = 0                      # live inputs that did not answer in time
    faults: list = field(default_factory=list)   # the latched faults when the sample was published
    requested: list | None = None             # the controller's command (V); None: none came
    controlled: bool = False                  # a controller holds the slot
    applied: list = field(default_factory=list)  # what the DACs hold over the next period (V, quantised)
    turnaround_ns: int = -1                   # sample out -> command in, ns (-1: no command)
    trace: list | None = None                 # the controller's own values sent with its command
    faults_word: int = 0                      # the latched faults as bits (the record's word)
    clipped: int = 0                          # per output (bit i), whether safety clipped it
    wall_ns: int = 0                          # when the sample ended (monotonic), ns
    side: bool = False                        # the side sockets (observers, status) are looked at after it


class FramePair:
    """Two frames, alternated: :attr:`current` is filled by the sample running, :attr:`finished`
    is the previous sample's until the sinks have had it (``None`` then)."""

    __slots__ = ("_a", "_b", "current", "finished")

    def __init__(self):
        self._a, self._b = Frame(), Frame()
        self.current, self.finished = self._a, None

    def finish(self) -> None:
        """The current sample is over: it waits for the sinks; the next sample fills the other frame."""
        self.finished = self.current
        self.current = self._b if self.current is self._a else self._a

    def take(self) -> Frame | None:
        """The finished frame for the sinks (once), or None."""
        f, self.finished = self.finished, None
        return f


class Sink:
    """Takes each finished sample; must not raise for one bad sample (the loop goes on)."""

    def on_sample(self, f: Frame) -> None:  # pragma: no cover - interface
        raise NotImplementedError


class RecordSink(Sink):
    """The record's row of each sample (and the controller's trace names when they arrive)."""

    def __init__(self, recorder, link, n_outputs: int, started_s: float):
        self.recorder, self.link, self.started_s = recorder, link, started_s
        self._no_request = [math.nan] * n_outputs         # (the recorder copies it: one list serves)

    def on_sample(self, f: Frame) -> None:
        self.recorder.append(f.k, f.t_s, f.values, f.requested if f.requested is not None else self._no_request,
                             f.applied, f.faults_word, f.clipped, f.requested is None and f.controlled,
                             (f.wall_ns / 1e9) - self.started_s, f.late_ns / 1000.0,
                             f.turnaround_ns / 1000.0 if f.turnaround_ns >= 0 else math.nan, f.skipped,
                             f.late_inputs, f.trace)
        if self.link.new_trace_names is not None:
            self.recorder.trace_names(self.link.new_trace_names)
            self.link.new_trace_names = None


class ObserverSink(Sink):
    """The observe socket (XPUB): each sample to the observers (``hil scope``, loggers) while any
    is subscribed; their (un)subscriptions are read when the side sockets are looked at."""

    def __init__(self, socket):
        self.socket = socket
        self.observers = 0

    def on_sample(self, f: Frame) -> None:
        sock = self.socket
        if self.observers or (f.side and sock.getsockopt(_EVENTS) & _POLLIN):
            while f.side and sock.getsockopt(_EVENTS) & _POLLIN:   # (un)subscriptions: b"\x01..." / b"\x00..."
                msg = sock.recv()
                self.observers += 1 if msg[:1] == b"\x01" else -1
            if self.observers > 0:
                msg = {"type": "sample", "k": f.k, "t": f.t_s, "x": f.values, "a": f.applied, "r": f.requested,
                       "faults": f.faults}
                if f.ages is not None:
                    msg["age"] = f.ages
                sock.send(pack(msg), zmq.NOBLOCK)


class BusLogSink(Sink):
    """The bus log's buffered frames to its file, once per sample."""

    def __init__(self, buslog):
        self.buslog = buslog

    def on_sample(self, f: Frame) -> None:
        self.buslog.flush()
