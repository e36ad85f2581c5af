"""Device nodes: what answers on the bus for a virtual rig.

A :class:`NodeHost` serves one virtual plant (the CNC or the FEF extruder), which may stand for
several device nodes (each with its own frames and its own ``NODE_STATUS_<NODE>`` heartbeat at 0x700 + node, as on a real
bus). The coupled physics of one machine is simulated in one process so that a lockstep run stays
deterministic; on the wire the nodes are separate.

Per frame received:

- a command frame addressed to the plant (``CNC_DAC``, ``RAM_DAC``) is checked against the schema
  and held (zero-order hold, as a DAC does) until the next one; a bad one is counted, reported in
  the next heartbeat as ``BAD_COMMAND``, and the previous command stays;
- ``SYNC(k)``: the plant advances by exactly one period with the held command (none for the first
  SYNC), then every node answers with its measurement frames, and the nodes whose heartbeat slot
  this is send their heartbeats. A SYNC counter that skips ahead means SYNCs were lost: the plant
  advances by the missed periods too (time passed for the real machine) and the nodes report
  ``SYNC_GAP``. Only up to ``[devices.sync] max_gap_samples`` (:class:`SyncPolicy`): a SYNC whose
  counter jumps further is refused, not advanced through (``SYNC_REFUSED``), unless the next SYNC
  follows it in sequence (the gateway really stalled that long: the node re-locks, advancing by the
  gap); a random forged counter rarely has its successor next. A SYNC(0) out of sequence (beyond
  that gap) after ``REJOIN_QUIET_S`` without SYNCs is a restarted gateway's join: the node counts
  from 0 again, its plant going on as it was;
- where the carrier says who sent a frame (the CAN stand-in), the node takes SYNC and its commands
  from the sender of the first SYNC only; any other sender's SYNC or command is counted, not used,
  and reported as ``SECOND_SENDER`` in the next heartbeat, until the master has sent no SYNC for
  ``MASTER_SILENT_S``: then a new sender's SYNC(0) (a restarted gateway) makes it the master. On a
  real CAN bus nothing tells senders apart: there a forged command reaches the device (docs/hostile-bus.md, "What the gateway cannot protect");
- anything else (other nodes' frames) is ignored.

Fault injection (``[devices.faults]`` in the rig file, :class:`FaultInjection`): ``lost_answers``
lists sample numbers whose answers are lost on the bus: the plant still advances (time goes on
for the real machine) but none of the nodes' frames for that SYNC is sent, so a controller can be
tested against a late or lost measurement, deterministically, in lockstep. ``heartbeat_delay_s``
sends every heartbeat that long after the measurements of its SYNC (a slow node CPU), which is how
the lockstep race of a first heartbeat taken in the next sample was reproduced.
"""
from __future__ import annotations

import gc
import logging
import time
from collections import Counter
from dataclasses import dataclass
from typing import Protocol

from drivers.dispatch import FrameDispatcher
from drivers.errors import TransportError
from drivers.node_status import ERROR_CODES, HEARTBEAT_BASE_ID, NODE_NUMBERS, NODE_STATES, heartbeat_message
from drivers.schema import SYNC_ID, Schema
from drivers.transport.base import Frame, Transport
from hilconf import SettingsError, setting
from hilconf.procstats import LoopCost, Profile
from hilconf.signals import StopOnSignals

log = logging.getLogger("virtual_hw.node")

OPERATIONAL = NODE_STATES.index("OPERATIONAL")
PRE_OPERATIONAL = NODE_STATES.index("PRE_OPERATIONAL")
ERR_NONE = ERROR_CODES.index("NONE")
ERR_SYNC_GAP = ERROR_CODES.index("SYNC_GAP")
ERR_BAD_COMMAND = ERROR_CODES.index("BAD_COMMAND")
ERR_SECOND_SENDER = ERROR_CODES.index("SECOND_SENDER")
#: With --idle-exit, how long a node waits at most for its first SYNC, s.
FIRST_SYNC_WAIT_S = 60.0
#: a SYNC(0) from a new sender is a restarted gateway's join once the master has been silent this long (s)
MASTER_SILENT_S = 0.5
#: a SYNC(0) out of sequence is a (re)started gateway's join only after SYNCs stopped this long (s)
REJOIN_QUIET_S = 0.05
ERR_SYNC_REFUSED = ERROR_CODES.index("SYNC_REFUSED")


class Plant(Protocol):
    machine: str
    node_names: tuple[str, ...]
    command_messages: tuple[str, ...]

    def apply_command(self, message: str, values: tuple) -> None: ...
    def step(self) -> None: ...
    def measurements(self) -> list[tuple[int, bytes]]: ...
    def status(self) -> dict: ...


@dataclass(frozen=True)
class FaultInjection:
    """Faults the virtual nodes inject on the wire. ``lost_answers``: sample numbers (0 = the
    join's SYNC(0)) whose answers are not sent, at most 10000 of them."""

    lost_answers: tuple[int, ...] = setting((), minval=1, doc="samples whose answers are not sent (SYNC(0), the join, always is)")
    heartbeat_delay_s: float = setting(0.0, unit="s", minval=0.0, maxval=0.1, doc="heartbeats sent this long after the measurements")

    def __post_init__(self):
        if len(self.lost_answers) > 10000:
            raise SettingsError("lost_answers", f"{len(self.lost_answers)} entries; at most 10000 are allowed")
        object.__setattr__(self, "lost_answers", tuple(sorted(set(self.lost_answers))))



@dataclass(frozen=True)
class SyncPolicy:
    """``[devices.sync]``: how far a SYNC counter may jump ahead and still be advanced through."""

    max_gap_samples: int = setting(32, unit="samples", minval=1, maxval=127,
                                   doc="SYNCs that may be missing before one (a gateway stall); a larger jump is "
                                       "refused unless the next SYNC follows it in sequence")


class _CommandSink:
    """Receives one command message for the plant through the dispatcher (schema checks included)."""

    def __init__(self, host: "NodeHost", message: str):
        self.name = f"cmd:{message}"
        self.message = message
        self._host = host
        self.frames = 0

    def on_frame(self, values: tuple, k: int) -> None:
        self._host.plant.apply_command(self.message, values)
        self.frames += 1

    def reject(self, reason: str) -> None:
        self._host.pending_error = ERR_BAD_COMMAND


class NodeHost:
    def __init__(self, plant: Plant, schema: Schema, heartbeat_every: int = 10,
                 faults: FaultInjection | None = None, sync: SyncPolicy | None = None):
        self.plant = plant
        self.sync_policy = sync or SyncPolicy()
        self._max_gap = self.sync_policy.max_gap_samples
        self._refused_counter: int | None = None     # the last SYNC counter refused as a jump
        self._master_sync_t = float("-inf")          # monotonic s of the last SYNC taken
        self.master: str | None = None               # the sender of the first SYNC (where the carrier tells)
        self.foreign: Counter[str] = Counter()       # frames from a second sender, by message
        self.faults = faults or FaultInjection()
        self._lost = frozenset(self.faults.lost_answers)
        self.schema = schema
        self.heartbeat_every = heartbeat_every
        self.sinks = [_CommandSink(self, m) for m in plant.command_messages]
        self.dispatcher = FrameDispatcher(schema, self.sinks, logger=log)
        self._sync = schema.message("SYNC")
        self._guarded = frozenset([SYNC_ID, *(schema.message(m).frame_id for m in plant.command_messages)])
        self.node_numbers = tuple(NODE_NUMBERS[n] for n in plant.node_names)
        # each node its own heartbeat id, 0x700 + node (as CANopen)
        self._heartbeats = tuple((NODE_NUMBERS[n], schema.message(heartbeat_message(n))) for n in plant.node_names)
        self.k = -1                       # samples answered - 1
        self.state = PRE_OPERATIONAL
        self.pending_error = ERR_NONE
        self.sync_gaps = 0
        self.missed_syncs = 0
        self.counts: Counter[str] = Counter()
        self.cost = LoopCost()            # from the first SYNC to the last before going idle
        self._profile = Profile("device")

    def handle(self, frame: Frame) -> list[tuple[int, bytes]]:
        """Process one received frame; returns the frames to send in answer (in order)."""
        sender = frame.sender
        if (sender is not None or self.master is not None) and frame.arbitration_id in self._guarded:
            if self.master is None and frame.arbitration_id == SYNC_ID:
                self.master = sender
            elif sender != self.master and not self._takes_over(frame, sender):   # a second sender
                codec = self.schema.by_id(frame.arbitration_id)
                self.foreign[codec.name if codec is not None else "?"] += 1
                self.pending_error = ERR_SECOND_SENDER
                return []
        if frame.error is None and frame.arbitration_id == SYNC_ID and not frame.is_extended_id:
            try:
                (counter,) = self._sync.decode(frame.data)
            except Exception:
                self.dispatcher.dispatch(frame, max(self.k, 0))
                return []
            return self._on_sync(counter)
        self.dispatcher.dispatch(frame, max(self.k, 0))
        return []

    def _takes_over(self, frame: Frame, sender: str | None) -> bool:
        """A restarted gateway is a new sender: its join's SYNC(0) is taken, and it becomes the
        master, once the master has sent no SYNC for :data:`MASTER_SILENT_S` (a second sender
        while the master runs is still refused)."""
        if frame.arbitration_id != SYNC_ID or frame.data[:1] != b"\x00" or frame.error is not None:
            return False
        if time.monotonic() - self._master_sync_t < MASTER_SILENT_S:
            return False
        log.info("SYNC(0) from a new sender after %.1f s without the gateway's SYNC: following it (a restarted gateway)",
                 time.monotonic() - self._master_sync_t)
        self.master = sender
        self.counts["new_masters"] += 1
        return True

    def _on_sync(self, counter: int) -> list[tuple[int, bytes]]:
        now = time.monotonic()
        quiet_s, self._master_sync_t = now - self._master_sync_t, now
        expected = (self.k + 1) & 0xFF
        gap = (counter - expected) & 0xFF
        if self.k < 0:
            self.k = 0 if counter == 0 else counter   # join at the bus's sample number (mod 256)
            self.state = OPERATIONAL
        elif counter == 0 and self.k & 0xFF and gap >= self._max_gap and quiet_s >= REJOIN_QUIET_S:
            # a restarted gateway's join, after SYNCs stopped (a jump to 0 the rig allows is a stall
            # through the wrap; a stray SYNC(0) in a running stream is refused as any jump): the
            # plant goes on as it was, no step, no reset; the node counts from 0 again
            self.k = 0
            self._refused_counter = None
            self.counts["rejoins"] += 1
        else:
            if self._max_gap <= gap < 128:              # a jump further than the rig allows
                relock = self._refused_counter is not None and counter == (self._refused_counter + 1) & 0xFF
                if not relock:
                    self._refused_counter = counter
                    self.counts["refused_syncs"] += 1
                    self.pending_error = ERR_SYNC_REFUSED
                    return []
            self._refused_counter = None
            if gap and gap < 128:                       # SYNCs lost on the way: time went on
                self.sync_gaps += 1
                self.missed_syncs += gap
                self.pending_error = ERR_SYNC_GAP
                for _ in range(gap):
                    self.plant.step()
                self.k += gap
            elif gap:                                   # a repeated/old SYNC: answer again, no step
                self.counts["repeated_syncs"] += 1
                return self.plant.measurements()
            self.plant.step()
            self.k += 1
        self.counts["syncs"] += 1
        if self.k in self._lost:
            self.counts["lost_answers"] += 1           # injected: the answer is lost on the bus
            return []
        out = self.plant.measurements()
        slot = (self.k & 0xFF) % self.heartbeat_every      # the counter: all a node joining late knows
        for n, codec in self._heartbeats:
            if n % self.heartbeat_every == slot:
                out.append((codec.frame_id, codec.encode_raw((n, self.state, self.pending_error, self.k & 0xFF))))
                self.pending_error = ERR_NONE
        return out

    def status(self) -> dict:
        return {"k": self.k, "syncs": self.counts["syncs"], "lost_answers": self.counts["lost_answers"], "sync_gaps": self.sync_gaps,
                "missed_syncs": self.missed_syncs, "refused_syncs": self.counts["refused_syncs"],
                "repeated_syncs": self.counts["repeated_syncs"], "rejoins": self.counts["rejoins"],
                "new_masters": self.counts["new_masters"],
                "second_sender": dict(self.foreign), "rejected": self.dispatcher.rejections(),
                "plant": self.plant.status(), "process": self.cost.report(self.counts["syncs"])}

    def serve(self, transport: Transport, duration_s: float | None = None, idle_exit_s: float | None = None,
              max_samples: int | None = None, first_sync_s: float | None = None) -> dict:
        """Answer on ``transport`` until SIGTERM/SIGINT, ``duration_s``, ``idle_exit_s`` without a
        SYNC after the first, or ``max_samples`` SYNCs. With ``idle_exit_s``, a node that never
        hears a first SYNC gives up after ``first_sync_s`` (default max(60 s, idle_exit_s): a
        gateway that died before its join must not leave the node running for ever). Returns
        :meth:`status`."""
        stop = StopOnSignals().install()
        gc.collect()
        gc.freeze()                       # the plant and the imports: never scanned by the collector again
        t_end = None if duration_s is None else time.monotonic() + duration_s
        if idle_exit_s is not None:
            first_sync_s = max(FIRST_SYNC_WAIT_S, idle_exit_s) if first_sync_s is None else first_sync_s
        join_by = None if first_sync_s is None else time.monotonic() + first_sync_s
        try:
            self._serve_loop(transport, stop, t_end, idle_exit_s, join_by, first_sync_s, max_samples)
        finally:
            if not self.cost.ended:
                self.cost.stop(self.counts["syncs"])
            self._profile.stop()
            gc.unfreeze()
            stop.restore()
        return self.status()

    def _serve_loop(self, transport: Transport, stop: StopOnSignals, t_end: float | None, idle_exit_s: float | None,
                    join_by: float | None, first_sync_s: float | None, max_samples: int | None) -> None:
        """Receive and answer frames until a stop, ``t_end`` or ``join_by`` (monotonic s), idle or ``max_samples``."""
        last_sync = None
        while not stop.requested:
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            if idle_exit_s is not None and last_sync is not None and now - last_sync > idle_exit_s:
                break
            if last_sync is None and join_by is not None and now > join_by:
                self.counts["no_first_sync"] += 1
                log.warning("no SYNC within %.0f s of starting: giving up (is the gateway running?)", first_sync_s)
                break
            try:
                f = transport.recv(0.05)
            except TransportError as exc:        # the carrier, not one frame: say so, go on
                self._recv_failed(exc)
                continue
            if f is None:
                if last_sync is not None and not self.cost.ended:
                    self.cost.stop(self.counts["syncs"])    # idle: the loop's span ends here
                continue
            is_sync = f.arbitration_id == SYNC_ID and f.error is None
            try:
                out = self.handle(f)
            except Exception:  # a plant bug must not kill the node silently mid-run
                log.exception("node host failed on frame 0x%03X", f.arbitration_id)
                self.pending_error = ERROR_CODES.index("INTERNAL")
                continue
            delay = self.faults.heartbeat_delay_s
            if not delay:
                if out:
                    transport.send_many(out)     # one publication where the carrier allows
            else:
                for fid, data in out:
                    if delay and fid >= HEARTBEAT_BASE_ID:
                        time.sleep(delay)
                        delay = 0.0
                    transport.send(fid, data)
            if is_sync:
                if last_sync is None:
                    self._profile.start()
                    self.cost.start(self.counts["syncs"] - 1)
                elif self.cost.ended:
                    self.cost.resume()
                last_sync = time.monotonic()
                if max_samples is not None and self.counts["syncs"] >= max_samples:
                    break

    def _recv_failed(self, exc: TransportError) -> None:
        """Count a failed receive, log it at the 1st, 2nd, 4th, 8th ... failure, wait 0.01 s."""
        self.counts["transport_errors"] += 1
        if self.counts["transport_errors"] & (self.counts["transport_errors"] - 1) == 0:
            log.error("receive failed (%d so far): %s", self.counts["transport_errors"], exc)
        time.sleep(0.01)
