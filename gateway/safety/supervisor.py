"""The safety supervisor and the ``[safety]`` table: what runs the interlocks every sample.

It owns all safety state (the interlocks, the latched faults, silence counts, the watchdog's
count, the resume slew) and calls the interlocks only through their hooks (:class:`Interlock`):
no interlock is special-cased here, so a new one is its own module and one registration.
"""
from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass, field

from drivers.config import Section
from drivers.errors import ConfigError
from hilconf import RegistryError, entry_points_of, load, load_entry_point

from .base import ENTRY_POINTS, FAULT_BITS, INTERLOCKS, ROUTINE_KINDS, Fault, Interlock, RigIO, fault_kinds, in_codes, toward

log = logging.getLogger("gateway.safety")

#: Event kinds that can recur often (stalls, a controller that keeps saturating): logged sparsely.
QUIET_KINDS = ("overrun", "clamped", "non_finite", "outward_blocked", "out_of_step", "hold_expired", "slew_limited")

DEFAULT_RESUME_SLEW_V_PER_S = 500.0
#: a command that comes this many periods or more after the last one (two or more without one:
#: held samples, slots the host skipped) slews from the held output at the resume slew
GAP_SLEW_PERIODS = 3
#: what ``held`` names for an output a reset released, until the resumed controller commands it
RESUMING = "resuming"
#: a command not renewed is held this many samples, then its outputs ramp to their safe values
#: (at ``resume_slew_V_per_s``): a realtime controller that misses a few deadlines rides through,
#: one that stopped answering does not leave a saturated command on the drive until the watchdog
DEFAULT_HOLD_COMMAND_SAMPLES = 5
#: An input that comes back from silence: its outputs were safe, so its axis coasts to rest from the
#: speed v0 it had, ``v0 tau`` on a first-order drive (tau ~10-20 ms here); ``v0 COAST_S`` allows
#: 1.5-3 tau. Further, plus JUMP_COUNTS counts of encoder noise, is a jump (a restarted device).
COAST_S = 0.03
JUMP_COUNTS = 10

_entry_points_loaded = False


def load_entry_points() -> None:
    """Import the installed packages' interlock modules (group :data:`ENTRY_POINTS`), once; each
    registers itself with ``@interlock``."""
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for ep in entry_points_of(ENTRY_POINTS):      # (sorted: a lab's fault bits do not depend on a folder's listing)
        try:
            load_entry_point(ep, "interlock")
        except RegistryError as exc:
            raise ConfigError("safety", str(exc)) from exc


def event_kinds() -> tuple[str, ...]:
    """Every event kind: the fault kinds (in bit order), then the routine ones."""
    return fault_kinds() + ROUTINE_KINDS


__all__ = ["FAULT_BITS", "SafetyConfig", "SafetySupervisor", "Event", "InterlockSpec", "event_kinds", "load_entry_points"]


@dataclass(frozen=True)
class InterlockSpec:
    name: str
    kind: str
    settings: object


@dataclass(frozen=True)
class SafetyConfig:
    """``[safety]`` of a rig file: ``resettable``, ``resume_slew_V_per_s``, ``hold_command_samples`` and one
    ``[safety.<name>]`` table per interlock (``kind`` one of :data:`INTERLOCKS`; a table named
    after its kind may leave ``kind`` out). A rig always has the interlocks whose class says
    ``always``: a watchdog, a stale-input rule, a bus-intrusion rule, a controller-error rule and a
    recorder rule."""

    interlocks: tuple = ()
    resettable: tuple = field(default_factory=fault_kinds)
    resume_slew_V_per_s: float = DEFAULT_RESUME_SLEW_V_PER_S
    hold_command_samples: int = DEFAULT_HOLD_COMMAND_SAMPLES

    @classmethod
    def from_section(cls, sec: Section, inputs: dict[str, str], outputs: tuple[str, ...]) -> "SafetyConfig":
        """``inputs``: input driver name -> kind; ``outputs``: DAC names."""
        load_entry_points()
        io = RigIO(dict(inputs), tuple(outputs))
        kinds_ok = fault_kinds()
        res = sec.get_any("resettable", list(kinds_ok))
        if not isinstance(res, list) or any(r not in kinds_ok for r in res):
            raise ConfigError(sec.key("resettable"), f"expected a list from {', '.join(kinds_ok)}, got {res!r}")
        slew = sec.get_float("resume_slew_V_per_s", DEFAULT_RESUME_SLEW_V_PER_S, above=0.0, maxval=500.0)
        hold = sec.get_int("hold_command_samples", DEFAULT_HOLD_COMMAND_SAMPLES, minval=1, maxval=100_000)
        specs = []
        for name in list(sec._data):  # noqa: SLF001 - the table's own keys are the interlock names
            if name in ("resettable", "resume_slew_V_per_s", "hold_command_samples"):
                continue
            raw = sec._data[name]     # noqa: SLF001
            if not isinstance(raw, dict):
                raise ConfigError(sec.key(name), f"unknown key; allowed here: resettable, resume_slew_V_per_s, hold_command_samples, "
                                                 f"and one [safety.<name>] table per interlock (kind: {', '.join(INTERLOCKS)})")
            t = sec.get_section(name)
            if t.has("kind") or name not in INTERLOCKS:
                kind = t.get_str("kind", choices=tuple(INTERLOCKS))
            else:
                kind = name
            settings_cls, _ = INTERLOCKS[kind]
            specs.append(InterlockSpec(name, kind, t.load(settings_cls, io, skip=("kind",))))
        sec.finish()
        kinds = [s.kind for s in specs]
        always = [kind for kind, (_, il) in INTERLOCKS.items() if il.always]
        for i, once in enumerate(always):       # every rig has one of each (its defaults if left out)
            if kinds.count(once) > 1:
                raise ConfigError(sec.path, f"a rig has one {once} interlock, got {kinds.count(once)}")
            if once not in kinds:
                specs.insert(i, InterlockSpec(once, once, load(INTERLOCKS[once][0], {}, f"safety.{once}", io)))
        return cls(tuple(specs), tuple(res), slew, hold)

    def of_kind(self, kind: str) -> list:
        return [s.settings for s in self.interlocks if s.kind == kind]

    @property
    def watchdog_samples(self) -> int:
        """(What the gateway tells a controller of its deadline.)"""
        return self.of_kind("watchdog")[0].samples

    @property
    def feeds(self) -> dict:
        return self.of_kind("stale_inputs")[0].feeds


@dataclass
class Event:
    k: int
    kind: str
    detail: str
    latched: bool = False

    def to_dict(self) -> dict:
        return {"k": self.k, "kind": self.kind, "detail": self.detail, "latched": self.latched}


class SafetySupervisor:
    """Owns all safety state: the interlocks, the latched faults, silence counts, the watchdog's
    count, the resume slew."""

    def __init__(self, cfg: SafetyConfig, outputs: tuple[str, ...], limits_V: dict[str, float],
                 safe_V: dict[str, float], inputs: dict, sample_period_s: float = 1e-3,
                 quantum_V: dict[str, float] | None = None):
        """``quantum_V``: each DAC's volts per code. The resume slew steps in whole codes, so the
        quantised output the DAC applies never steps by more than the slew limit either."""
        self.cfg = cfg
        self.T, self.quantum_V = sample_period_s, dict(quantum_V or {})   # (s, V a code: the interlocks read them)
        self.outputs = outputs
        self.n = len(outputs)
        self.limit = [limits_V[o] for o in outputs]
        self.safe = [safe_V[o] for o in outputs]
        self.index = {o: i for i, o in enumerate(outputs)}
        self.inputs = inputs
        self.latched: dict[str, Fault] = {}
        self.events: list[Event] = []          # drained by the service (record, status)
        self.event_counts: dict[str, int] = {k: 0 for k in event_kinds()}
        self.missed = 0                        # consecutive samples without a valid command
        self.last_applied = list(self.safe)
        self.clipped = [False] * self.n
        self.faults_word = 0
        self._clamping = [False] * self.n
        self._nonfinite = [False] * self.n
        #: samples served since each input's last frame (a slot skipped after a stall sent no SYNC,
        #: so it does not count against the device)
        self.silent: dict[str, int] = {n: 0 for n in inputs}
        self.untrusted: set[str] = set()       # jumped: not trusted until a reset has told the controller
        self.interlocks = [INTERLOCKS[s.kind][1](s.name, s.settings, self) for s in cfg.interlocks]
        # per sample, only the interlocks that override a hook are called for it
        self._checks = _overriding(self.interlocks, "check")
        self._commands = _overriding(self.interlocks, "command")
        self._limits = sorted(_overriding(self.interlocks, "limit"), key=lambda il: il.last)  # (last: the slew limit)
        # bumpless resume: per output, slewing from what was applied towards the request
        slew = cfg.resume_slew_V_per_s * sample_period_s
        q = self.quantum_V
        # (at least one code: a slew below it would never move)
        self.slew_V = in_codes(slew, outputs, q)
        self._slewing = [False] * self.n
        self._slew_left = [0] * self.n         # updates left of each output's slew (its own window)
        # the window after a gap lasts at most what crossing the whole range takes (40 updates at
        # +-10 V and 0.5 V an update)
        self._resume_updates = max(1, math.ceil(max((2.0 * lim / st for lim, st in zip(self.limit, self.slew_V) if st > 0),
                                                    default=1.0) - 1e-9))
        self.gap_slews = 0                     # gaps after which the outputs were rate-limited
        self._gap_left = 0                     # updates left of that
        self._held_prev, self.fault_held = [False] * self.n, [False] * self.n   # (fault_held: by a fault that steps to safe)
        self.hold_samples = cfg.hold_command_samples
        self._command_k = -1                   # the last sample a valid command came for
        self._held_n = 0                       # samples served since then without one (the host's stalls not counted)
        self._expiring = False                 # a held command ran out: its outputs ramp to safe
        self._latch_changes, self._held_seen = 0, 0    # bumped on every latch and clear: held is recomputed then only
        self._went_silent: dict[str, tuple] = {}
        self.held: dict[str, str] = {}         # output -> the fault holding it (only changes on transitions)
        self._nodes, self._input_nodes = None, {}      # the node monitor (watch_nodes), for lag_allowance
        self.waiting: dict[str, tuple[int, ...]] = {}  # inputs never heard (mark_absent) -> the outputs they hold
        self._waiting_out, self._join_by = (), {}      # all outputs waiting; (input, node answered) -> k stale
        self._resumed = False
        # outputs a reset released, safe until a command for the sample that said ``resumed``
        # (:meth:`take_resumed`), and that sample
        self._releasing: tuple[int, ...] = ()
        self._resume_k: int | None = None

    # ------------------------------------------------------------------ events
    def event(self, k: int, kind: str, detail: str, latched: bool = False) -> None:
        """Record an intervention (also the service's own: overruns, controllers, out of step)."""
        self.events.append(Event(k, kind, detail, latched))
        self.event_counts[kind] += 1
        n = self.event_counts[kind]
        # a fault (latched) is a WARNING; the routine events (a controller connected, an overrun, a
        # heartbeat out of step, a reset) are INFO: counted, in the record and `hil status`, shown with -v
        say = log.warning if latched else log.info
        if kind in QUIET_KINDS and n > 1:
            if n & (n - 1) == 0:            # the 2nd, 4th, 8th, ... so a stalling VM cannot flood the log
                say("safety [%s]: %d so far (latest at sample %d: %s)", kind, n, k, detail)
            return
        say("safety [%s] at sample %d: %s", kind, k, detail)

    def latch(self, k: int, interlock: Interlock, source: str, detail: str, outputs) -> bool:
        """Latch ``interlock``'s fault (once); True when it is new."""
        f = Fault(interlock.fault, source, k, detail, frozenset(outputs), tuple(self.index[o] for o in outputs), interlock)
        if f.key in self.latched:
            return False
        self.latched[f.key] = f
        self._latch_changes += 1
        self.event(k, f.kind, detail, latched=True)
        return True

    # ------------------------------------------------------------------ inputs
    def observe_inputs(self, k: int) -> tuple[int, int, int]:
        """Count silence after sample ``k``'s measurements: (live inputs late, inputs never heard,
        inputs heard before but not this sample). An encoder that comes back from silence further
        from where it went silent than its speed limit allows (a restarted device) is an
        ``input_jump`` event, and its stale fault is latched if it was not: its outputs stay held
        until a reset, whose next sample tells the controller ``resumed``."""
        silent = self.silent
        late = never = old = 0
        for name, d in self.inputs.items():
            if d.last_k == k:
                if silent[name]:
                    if name in self.waiting:
                        self._joined(k, name)
                    self._returned(k, name, d, silent[name])
                silent[name] = 0
            elif d.every_samples > 1 and d.last_k is not None and k - d.last_k < d.every_samples:
                continue                        # a periodic input between its reports: not silent
            else:
                if silent[name] == 0 and d.last_k is not None and hasattr(d, "position_mm"):
                    self._went_silent[name] = (d.position_mm, d.velocity_mm_s)   # where it fell silent
                if d.last_k is None:
                    never += 1                  # absent: no frame ever (a CNC without its dynamometer)
                else:
                    old += 1
                if silent[name] < d.stale_after_samples:
                    late += 1                   # live, but its answer to this SYNC has not come
                elif self._join_by and name in self._join_by:
                    self._overdue(k, name)
                silent[name] += 1
        return late, never, old

    def _returned(self, k: int, name: str, d, gap: int) -> None:
        x0 = self._went_silent.pop(name, None)
        if x0 is None or gap < d.stale_after_samples:
            return
        x0, v0 = x0
        jump = d.position_mm - x0
        # its outputs went safe while it was silent: from v0 the axis coasts to rest within COAST_S
        allowed = abs(v0) * min((gap + 1) * self.T, COAST_S) + JUMP_COUNTS * getattr(d, "resolution_mm", 0.0)
        if abs(jump) > allowed:
            self.event(k, "input_jump", f"{name} came back after {gap} silent samples {jump:+.4f} mm from where it went "
                                        f"silent at {v0:+.3f} mm/s (it could coast {allowed:.4f} mm): a restarted "
                                        f"device? its outputs are held until a reset")
            outs = self.cfg.feeds.get(name, self.outputs)
            for il in self.interlocks:
                il.input_jumped(k, name, f"{name} jumped {jump:+.4f} mm after {gap} silent samples", outs)
            self.untrusted.add(name)

    def failed(self, k: int, what: str, detail: str) -> None:
        """A part outside the loop failed: ``what`` = ``"controller"`` (its ``bye`` carried an error:
        ``controller_error``), ``"recorder"`` (the record cannot be written: ``recorder``) or
        ``"restart"`` (the gateway before this one did not end cleanly: ``unclean_restart``)."""
        for il in self.interlocks:
            il.failed(k, what, detail)

    def watch_nodes(self, nodes, input_nodes: dict) -> None:
        """The node monitor (``drivers.node_status.NodeMonitor``) and which nodes send each input:
        what :meth:`lag_allowance` reads."""
        self._nodes = nodes
        self._input_nodes = {n: tuple(nodes.nodes[i] for i in ns if i in nodes.nodes) for n, ns in input_nodes.items()}

    def lag_allowance(self, name: str, k: int) -> int:
        """Samples by which the frames of input ``name`` may have changed age lately (a node catching
        up after answering late): the spread of its nodes' recent heartbeat lags (0 without a node
        monitor; a steady lag is no allowance)."""
        nodes = self._nodes
        if nodes is None:
            return 0
        lag = 0
        for st in self._input_nodes.get(name, ()):
            v = nodes.recent_lag(st, k)
            if v > lag:
                lag = v
        return lag

    def watch_bus(self, dispatcher) -> None:
        """Hand the gateway's frame dispatcher to the interlocks that read it (``bus_intrusion``: its
        foreign-frame counts)."""
        for il in self.interlocks:
            il.attach(dispatcher)

    def watch_transport(self, transport) -> None:
        """Hand the gateway's device bus to the interlocks that read it (``can_bus``: the CAN
        controller's state, and its restart)."""
        for il in self.interlocks:
            il.attach_transport(transport)

    def mark_absent(self, name: str, k: int = 0, node_heard: bool = False) -> bool:
        """An input that did not answer the join: silent from the start (not waited for). One that
        feeds outputs holds them safe until its first frame (``held``: ``waiting for NAME``; no
        fault: a gateway started before its devices is not a failure; a ``waiting`` event), which
        releases them as a reset does (the controller is told ``resumed``; they slew from safe).
        Not where its node answered the join with other inputs (``node_heard``): an input its
        device does not send is a stale sensor. True when it holds outputs."""
        self.silent[name] = self.inputs[name].stale_after_samples
        outs = tuple(self.index[o] for o in self.cfg.feeds.get(name, ()))
        if outs and not node_heard:
            self.waiting[name] = outs
            self._waiting_changed()
            self.event(k, "waiting", f"{name} ({self.inputs[name].message}) has not answered: "
                                     f"{', '.join(self.outputs[i] for i in outs)} held safe until it does")
        return bool(outs) and not node_heard

    def read_by(self, name: str) -> list[str]:
        """The interlocks besides ``stale_inputs`` whose settings name input ``name`` (a speed or
        soft limit reading it): blind while it is silent."""
        def names(v) -> bool:
            if isinstance(v, dict):
                return name in v or any(names(x) for x in v.values())
            if isinstance(v, (list, tuple, set, frozenset)):
                return any(names(x) for x in v)
            return v == name
        return [s.name for s in self.cfg.interlocks if s.kind != "stale_inputs"
                and any(names(getattr(s.settings, f.name)) for f in dataclasses.fields(s.settings))]

    def _waiting_changed(self) -> None:
        self._waiting_out = tuple(sorted({i for outs in self.waiting.values() for i in outs}))
        self._latch_changes += 1               # (held is recomputed)

    def _joined(self, k: int, name: str) -> None:
        """Input ``name`` answered for the first time: the outputs no other input waits for go to
        the controller after it resumes, slewing from safe (:meth:`take_resumed`)."""
        outs = self.waiting.pop(name)
        self._join_by.pop(name, None)
        self._waiting_changed()
        mine = {id(st) for st in self._input_nodes.get(name, ())}      # (the nodes' status records)
        for other in self.waiting:          # an input its answering node still does not send: stale soon
            if mine & {id(st) for st in self._input_nodes.get(other, ())} and other not in self._join_by:
                self._join_by[other] = k + self.inputs[other].stale_after_samples
        released = set(outs) - set(self._waiting_out) - {i for f in self.latched.values() for i in f.outputs_i}
        self.event(k, "joined", f"{name} ({self.inputs[name].message}) answered for the first time"
                                + (f": {', '.join(self.outputs[i] for i in sorted(released))} released to the "
                                   f"controller once it resumes" if released else ""))
        if released:
            self._release(released)
        else:
            self._refresh_held()               # (the sample that says resumed shows what is held now)

    def _release(self, outputs: set[int]) -> None:
        """Release ``outputs`` to the controller once it resumes (a reset, a join): safe until its
        command for the sample that says ``resumed``, then a slew from safe."""
        self._resumed = True
        self._resume_k = None
        self._releasing = tuple(sorted(outputs | set(self._releasing)))
        self._refresh_held()                   # (a reply or sample shows what is held now, not before)

    def _overdue(self, k: int, name: str) -> None:
        """A waiting input whose node answered with its other inputs ``stale_after_samples`` ago:
        no longer waited for (the stale interlock latches it)."""
        if k >= self._join_by[name]:
            del self._join_by[name]
            self.waiting.pop(name, None)
            self._waiting_changed()

    def is_live(self, name: str) -> bool:
        return self.silent[name] < self.inputs[name].stale_after_samples

    # ------------------------------------------------------------------ per sample
    def take_resumed(self, k: int) -> bool:
        """True after a reset released held outputs: sample ``k``, being published, tells the
        controller to re-initialise; the released outputs stay safe until a command for the first
        such sample or a later one comes. The commands before were made by a controller that took
        its outputs for applied (a PID's integrator wound to 10 V while they were held): slewing
        towards them set the axis moving before the re-initialised controller's first command (0.67
        V steps after a reset under load, the PID's D term meeting the motion). Every sample says
        it again until then: a controller that never got the first (a message lost) still
        re-initialises before its command releases them; the runner re-initialises once per run of
        such samples (a resume slower than a period, repeated on each, would never command)."""
        if self._resumed:
            self._resumed = False
            self._resume_k = k
            return True
        return bool(self._releasing) and self._resume_k is not None

    def check(self, k: int, requested: list | None, controlled: bool = True) -> list[float]:
        """Volts to apply at sample ``k`` for the ``requested`` command (None: none came).

        ``controlled``: a controller is connected. Without one every output is safe, and the
        watchdog does not count (no controller is not a fault; a controller that stops is)."""
        # 1. interlocks on the measurements
        for il in self._checks:
            il.check(k)
        # 2. the command, or the watchdog
        for il in self._commands:
            il.command(k, requested, controlled)
        if requested is None and not controlled:
            u = list(self.safe)
        elif requested is None:
            u = self._hold(k)
        else:
            u = self._command(k, requested)
        # 3. which outputs a latched fault holds (changes only when a fault latches or clears);
        # one released since then starts to slew (once the resumed controller has commanded)
        if self._releasing and requested is not None and self._resume_k is not None and k >= self._resume_k:
            self._releasing = ()
            self._latch_changes += 1
        if self._held_seen != self._latch_changes:
            self._refresh_held()
        # 4. bumpless: slews (after a reset, after a gap) and the window after a gap
        if any(self._slewing):
            self._slew(u, requested is not None)
        if self._gap_left > 0:
            self._gap_left -= 1
            for i in range(self.n):
                step, prev = self.slew_V[i], self.last_applied[i]
                if u[i] - prev > step:
                    u[i] = prev + step
                elif prev - u[i] > step:
                    u[i] = prev - step
        # 5. latched faults hold their outputs at their safe action
        # (a reset's outputs not yet released first: a fault latched again acts over them, a retract)
        if self._releasing:
            for i in self._releasing:
                u[i] = self.safe[i]
        for i in self._waiting_out:              # (an input not heard yet holds what it feeds)
            u[i] = self.safe[i]
        word = 0
        for f in self.latched.values():
            word |= FAULT_BITS[f.kind]
            f.interlock.act(f, u, k)
        n_faults = len(self.latched)
        for il in self._limits:      # e.g. a soft limit after a reset: no command further out
            il.limit(u, k)
        if len(self.latched) != n_faults:     # a limit latched (the slew limit's): it acts in this sample
            word = self._act_new(list(self.latched.values())[n_faults:], u, k, word)
        self.faults_word = word
        self.last_applied = u
        return u

    def _command(self, k: int, requested: list) -> list[float]:
        """A command came for sample ``k``: checked; after a gap (held samples, an expired hold,
        slots the host skipped) each output slews from what the DAC held until it meets it, and for
        as many updates as the gap had periods moves at most a slew step an update even once met:
        the command's change over the gap, and the positions' catching up after it, are steps no
        controller asked for."""
        gap = k - self._command_k
        self._expiring = False
        if self._command_k >= 0 and gap >= GAP_SLEW_PERIODS:
            self._start_slew(range(self.n))
            self._gap_left = min(gap, self._resume_updates)
            self.gap_slews += 1
        self._command_k = k
        self._held_n = 0
        return self._checked_request(k, requested)

    def _slew(self, u: list, commanded: bool) -> None:
        """Each slewing output moves from what was applied towards ``u`` by at most its slew step
        (per update: the DAC held through a stall); it ends only where a command met it (a sample
        without one holds, and the ramp goes on from there when the next command comes), or after
        the updates crossing the whole range takes (a command that keeps swinging faster than the
        slew is not held back for ever; one that goes one way has met it by then). Each output
        counts its own updates: one released while another slews gets the whole window."""
        left = self._slew_left
        for i in range(self.n):
            if self._slewing[i]:
                left[i] -= 1
                if left[i] < 0:
                    self._slewing[i] = False
                    continue
                step = self.slew_V[i]
                prev = self.last_applied[i]
                d = u[i] - prev
                if -step <= d <= step:
                    if commanded:
                        self._slewing[i] = False
                else:
                    u[i] = prev + (step if d > 0 else -step)

    def _start_slew(self, outputs, fresh: bool = False) -> None:
        """Slew these outputs from what is applied until a command meets them (at most as many
        updates as crossing the whole range takes)."""
        for i in outputs:
            if fresh or not self._slewing[i]:        # (a gap slew begun while it was held counted down meanwhile)
                self._slew_left[i] = self._resume_updates
            self._slewing[i] = True

    def _hold(self, k: int) -> list[float]:
        """No command this sample: the last one applied, for ``hold_command_samples`` served
        samples (a slot the gateway itself skipped is not the controller's miss); then each output
        ramps towards its safe value at the resume slew rate, one step per update (the DAC held
        its value through a stall). The command that comes again slews from the output there, at
        the same rate: a host's stall of 13 ms while the axis moved made the next command 1.2 V
        from the held one, a step no controller asked for."""
        u = list(self.last_applied)
        self._held_n += 1
        if self._command_k < 0 or self._held_n <= self.hold_samples:
            return u
        if not self._expiring:
            self._expiring = True
            self.event(k, "hold_expired", f"no command since sample {self._command_k}: the outputs held for "
                                          f"{self.hold_samples} samples ramp to their safe values")
        for i in range(self.n):
            u[i] = toward(u[i], self.safe[i], self.slew_V[i])
        return u

    def _checked_request(self, k: int, requested: list) -> list[float]:
        """The requested volts with a non-finite value replaced by its output's safe value and one
        beyond its limit clamped to +-limit (V); each first occurrence is an event."""
        u = [0.0] * self.n
        for i in range(self.n):
            v = requested[i]
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                if not self._nonfinite[i]:
                    self.event(k, "non_finite", f"{self.outputs[i]} = {v!r} refused, safe {self.safe[i]:g} V applied")
                self._nonfinite[i] = True
                u[i] = self.safe[i]
                continue
            self._nonfinite[i] = False
            lim = self.limit[i]
            if v > lim or v < -lim:
                if not self._clamping[i]:
                    self.event(k, "clamped", f"{self.outputs[i]} = {v:.3f} V clamped to +-{lim:g} V")
                self._clamping[i] = True
                self.clipped[i] = True
                v = lim if v > 0 else -lim
            else:
                self._clamping[i] = False
                self.clipped[i] = False
            u[i] = v
        return u

    def _act_new(self, faults: list, u: list, k: int, word: int) -> int:
        """Faults latched by a limit hook (after the others acted): held now, acting in this sample."""
        self._refresh_held()
        for f in faults:
            word |= FAULT_BITS[f.kind]
            f.interlock.act(f, u, k)
        return word

    def _refresh_held(self) -> None:
        """``held`` from the latched faults and the outputs a reset has not released yet (only when
        a fault latched or cleared: the names may change with the same outputs held)."""
        self._held_seen = self._latch_changes
        held, hard = [False] * self.n, [False] * self.n
        for f in self.latched.values():
            ramps = f.interlock.ramps_to_safe
            for i in f.outputs_i:
                held[i] = True
                hard[i] = hard[i] or not ramps
        self.fault_held = hard
        for i in self._releasing:
            held[i] = True
        for i in self._waiting_out:
            held[i] = True
        self._update_held(held)

    def _update_held(self, held: list) -> None:
        for i in range(self.n):
            if self._held_prev[i] and not held[i]:
                self._start_slew((i,), fresh=True)   # released: slew from the safe value it held, a whole window
        self._held_prev = held
        self.held = {self.outputs[i]: next((f.key for f in self.latched.values() if i in f.outputs_i), None)
                     or next((f"waiting for {n}" for n, outs in self.waiting.items() if i in outs), RESUMING)
                     for i in range(self.n) if held[i]}

    def all_safe(self) -> list[float]:
        return list(self.safe)

    # ------------------------------------------------------------------ reset
    def reset(self, k: int) -> dict:
        """Clear the latched faults the rig allows and whose cause is gone; say why the rest stay."""
        cleared, kept = [], {}
        released: set[int] = set()
        for key, f in list(self.latched.items()):
            if f.kind not in self.cfg.resettable:
                kept[key] = "this rig does not allow it to be cleared"
                continue
            still = f.interlock.still_present(f, k)
            if still:
                kept[key] = still
                continue
            del self.latched[key]
            self._latch_changes += 1
            cleared.append(key)
            f.interlock.cleared(f, k)
            released.update(f.outputs_i)
        released -= {i for g in self.latched.values() for i in g.outputs_i}
        if cleared:
            self._release(released)
        self.event(k, "reset", f"cleared {cleared or 'nothing'}" + (f"; kept {kept}" if kept else ""))
        return {"cleared": cleared, "kept": kept}

    def status(self) -> dict:
        return {"latched": {k: {"kind": f.kind, "since_k": f.k, "detail": f.detail, "outputs": sorted(f.outputs)}
                            for k, f in self.latched.items()},
                "held": dict(self.held),
                "untrusted_inputs": sorted(self.untrusted),
                "waiting_for": sorted(self.waiting),
                "missed_commands_in_a_row": self.missed,
                "slews_after_gaps": self.gap_slews,
                "slewing": [self.outputs[i] for i in range(self.n) if self._slewing[i]],
                "event_counts": {k: v for k, v in self.event_counts.items() if v}}


def _overriding(interlocks: list, hook: str) -> list:
    """The interlocks whose class overrides ``hook`` (the rest would be called for nothing)."""
    base = getattr(Interlock, hook)
    return [il for il in interlocks if getattr(type(il), hook) is not base]
