"""The safety supervisor: it stands between the controller and the actuators.

Every sample, after the measurements are in and before the command goes out:

1. **Interlocks** on the measurements, configured per rig (``[safety]``), each latching a fault:
   ``force_limit`` (extrusion force above ``max_force_N``, 800 N on the FEF: the outputs it feeds go
   to their safe values in this same sample), ``speed_limit`` (table speed above ``max_speed_mm_s``,
   25.4 mm/s: the vector speed of the CNC axes, or the PMAC feed on the FEF), ``soft_limit`` (a CNC
   axis outside its travel: everything stops; after a reset, a command that would drive that axis
   further out is refused until it is back inside), ``stale_sensor`` (an input driver silent for its
   ``stale_after_samples``: the outputs it feeds go safe).
2. **Watchdog**: no valid command for ``watchdog_samples`` consecutive samples latches ``watchdog``
   and puts every output to its safe value; below that the last applied command holds.
3. **Command checks**: a non-finite value is refused and that output's safe value applied; values
   are clamped to the DAC limits (+-10 V).

Latched faults hold their outputs safe until ``reset()`` (``hil reset``) clears them; a fault whose
condition is still present, or whose kind the rig does not allow to clear, stays. Every
intervention is an :class:`Event` (kept for the record and ``hil status``); events are made on
transitions, never per sample.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from drivers.config import Section
from drivers.errors import ConfigError

log = logging.getLogger("gateway.safety")

FAULT_KINDS = ("watchdog", "stale_sensor", "force_limit", "speed_limit", "soft_limit")
EVENT_KINDS = FAULT_KINDS + ("non_finite", "clamped", "outward_blocked", "reset", "overrun", "controller",
                             "out_of_step")
#: Event kinds that can recur often (stalls, a controller that keeps saturating): logged sparsely.
QUIET_KINDS = ("overrun", "clamped", "non_finite", "outward_blocked", "out_of_step")
#: Bit of each fault kind in the per-sample ``faults`` word of the record.
FAULT_BITS = {k: 1 << i for i, k in enumerate(FAULT_KINDS)}


@dataclass(frozen=True)
class SafetyConfig:
    """``[safety]`` of a rig file."""

    watchdog_samples: int = 10
    feeds: dict = field(default_factory=dict)            # input driver -> outputs it feeds
    max_force_N: float | None = None
    force_input: str | None = None
    max_speed_mm_s: float | None = None
    speed_inputs: tuple = ()                             # encoder drivers (vector speed)
    feed_input: str | None = None                        # pmac driver (table feed)
    soft_limits_mm: dict = field(default_factory=dict)   # encoder driver -> (lo, hi)
    resettable: tuple = FAULT_KINDS

    @classmethod
    def from_section(cls, sec: Section, inputs: dict[str, str], outputs: tuple[str, ...]) -> "SafetyConfig":
        """``inputs``: input driver name -> kind; ``outputs``: DAC names."""
        wd = sec.get_int("watchdog_samples", 10, minval=1, maxval=100_000)
        feeds_raw = sec.get_any("feeds", {})
        if not isinstance(feeds_raw, dict):
            raise ConfigError(sec.key("feeds"), "expected a table: input driver = [outputs it feeds]")
        feeds = {}
        for name, outs in feeds_raw.items():
            if name not in inputs:
                raise ConfigError(f"{sec.key('feeds')}.{name}", f"no input driver {name!r}; inputs: {', '.join(inputs)}")
            if not isinstance(outs, list) or any(o not in outputs for o in outs):
                raise ConfigError(f"{sec.key('feeds')}.{name}", f"expected a list of outputs from {', '.join(outputs)}, got {outs!r}")
            feeds[name] = tuple(outs)

        def _input(key, kinds):
            n = sec.get_str(key, None) if sec.has(key) else None
            if n is not None and inputs.get(n) not in kinds:
                raise ConfigError(sec.key(key), f"{n!r} is not a {'/'.join(kinds)} driver of this rig; inputs: {inputs}")
            return n

        force_input = _input("force_input", ("load_cell",))
        max_force = sec.get_float("max_force_N", None, above=0.0, maxval=1e6) if sec.has("max_force_N") else None
        if (force_input is None) != (max_force is None):
            raise ConfigError(sec.key("max_force_N"), "force_input and max_force_N go together")
        speed = sec.get_any("speed_inputs", [])
        if not isinstance(speed, list) or any(inputs.get(s) != "encoder" for s in speed):
            raise ConfigError(sec.key("speed_inputs"), f"expected a list of encoder drivers, got {speed!r}")
        feed_input = _input("feed_input", ("pmac_feed",))
        max_speed = sec.get_float("max_speed_mm_s", None, above=0.0, maxval=1e4) if sec.has("max_speed_mm_s") else None
        limits_raw = sec.get_any("soft_limits_mm", {})
        limits = {}
        for n, lim in (limits_raw or {}).items():
            if inputs.get(n) != "encoder":
                raise ConfigError(f"{sec.key('soft_limits_mm')}.{n}", f"{n!r} is not an encoder driver of this rig")
            if (not isinstance(lim, list) or len(lim) != 2 or not all(isinstance(v, (int, float)) for v in lim)
                    or not lim[0] < lim[1]):
                raise ConfigError(f"{sec.key('soft_limits_mm')}.{n}", f"expected [min_mm, max_mm] with min < max, got {lim!r}")
            limits[n] = (float(lim[0]), float(lim[1]))
        res = sec.get_any("resettable", list(FAULT_KINDS))
        if not isinstance(res, list) or any(r not in FAULT_KINDS for r in res):
            raise ConfigError(sec.key("resettable"), f"expected a list from {', '.join(FAULT_KINDS)}, got {res!r}")
        sec.finish()
        return cls(wd, feeds, max_force, force_input, max_speed, tuple(speed), feed_input, limits, tuple(res))


@dataclass
class Event:
    k: int
    kind: str
    detail: str
    latched: bool = False

    def to_dict(self) -> dict:
        return {"k": self.k, "kind": self.kind, "detail": self.detail, "latched": self.latched}


@dataclass
class Fault:
    kind: str
    source: str
    k: int
    detail: str
    outputs: frozenset

    @property
    def key(self) -> str:
        return self.kind if not self.source else f"{self.kind}:{self.source}"


class SafetySupervisor:
    def __init__(self, cfg: SafetyConfig, outputs: tuple[str, ...], limits_V: dict[str, float],
                 safe_V: dict[str, float], inputs: dict):
        self.cfg = cfg
        self.outputs = outputs
        self.n = len(outputs)
        self.limit = [limits_V[o] for o in outputs]
        self.safe = [safe_V[o] for o in outputs]
        self._oi = {o: i for i, o in enumerate(outputs)}
        self.inputs = inputs
        self.all_outputs = frozenset(outputs)
        self.latched: dict[str, Fault] = {}
        self.events: list[Event] = []          # drained by the service (record, status)
        self.event_counts: dict[str, int] = {k: 0 for k in EVENT_KINDS}
        self.missed = 0                        # consecutive samples without a valid command
        self.last_applied = list(self.safe)
        self.clipped = [False] * self.n
        self.faults_word = 0
        self._clamping = [False] * self.n
        self._nonfinite = [False] * self.n
        self._outward = [False] * self.n
        #: samples served since each input's last frame (kept by the service: a slot skipped after a
        #: stall sent no SYNC, so it does not count against the device)
        self.silent: dict[str, int] = {n: 0 for n in inputs}
        self._stale_inputs = [(n, d, tuple(self._oi[o] for o in cfg.feeds.get(n, ()))) for n, d in inputs.items()
                              if n in cfg.feeds]
        self._recovering: set[str] = set()     # soft limit reset while outside: inward moves only
        self._axis_outputs = {n: [self._oi[o] for o in cfg.feeds.get(n, ())] for n in cfg.soft_limits_mm}
        self._force_outputs = frozenset(o for o in cfg.feeds.get(cfg.force_input, outputs)) if cfg.force_input else frozenset()

    # ------------------------------------------------------------------ events
    def event(self, k: int, kind: str, detail: str, latched: bool = False) -> None:
        """Record an intervention (also the service's own: overruns, controllers, out of step)."""
        self.events.append(Event(k, kind, detail, latched))
        self.event_counts[kind] += 1
        n = self.event_counts[kind]
        if kind in QUIET_KINDS and n > 1:
            if n & (n - 1) == 0:            # the 2nd, 4th, 8th, ... so a stalling VM cannot flood the log
                log.warning("safety [%s]: %d so far (latest at sample %d: %s)", kind, n, k, detail)
            return
        log.warning("safety [%s] at sample %d: %s", kind, k, detail)

    def _latch(self, k: int, kind: str, source: str, detail: str, outputs) -> None:
        f = Fault(kind, source, k, detail, frozenset(outputs))
        if f.key not in self.latched:
            self.latched[f.key] = f
            self.event(k, kind, detail, latched=True)

    # ------------------------------------------------------------------ per sample
    def check(self, k: int, requested: list | None, controlled: bool = True) -> list[float]:
        """Volts to apply at sample ``k`` for the ``requested`` command (None: none came).

        ``controlled``: a controller is connected. Without one every output is safe, and the
        watchdog does not count (no controller is not a fault; a controller that stops is)."""
        cfg = self.cfg
        # 1. interlocks on the measurements
        for name, drv, _ in self._stale_inputs:
            if self.silent[name] >= drv.stale_after_samples:
                self._latch(k, "stale_sensor", name, f"{name} ({drv.message}) silent for {self.silent[name]} samples (limit {drv.stale_after_samples})",
                            cfg.feeds[name])
        if cfg.force_input is not None:
            f = self.inputs[cfg.force_input]
            if f.last_k is not None and f.force_N > cfg.max_force_N:
                self._latch(k, "force_limit", "", f"extrusion force {f.force_N:.0f} N above {cfg.max_force_N:g} N", self._force_outputs)
        if cfg.max_speed_mm_s is not None:
            if cfg.speed_inputs:
                v = math.sqrt(sum(self.inputs[n].velocity_mm_s ** 2 for n in cfg.speed_inputs))
                if v > cfg.max_speed_mm_s:
                    self._latch(k, "speed_limit", "", f"table speed {v:.2f} mm/s above {cfg.max_speed_mm_s:g} mm/s", self.all_outputs)
            if cfg.feed_input is not None:
                p = self.inputs[cfg.feed_input]
                if p.last_k is not None and p.feed_mm_s > cfg.max_speed_mm_s:
                    self._latch(k, "speed_limit", "", f"PMAC table feed {p.feed_mm_s:.2f} mm/s above {cfg.max_speed_mm_s:g} mm/s",
                                self._force_outputs or self.all_outputs)
        outside = {}
        for name, (lo, hi) in cfg.soft_limits_mm.items():
            x = self.inputs[name].position_mm
            if x < lo or x > hi:
                outside[name] = 1 if x > hi else -1
                if name not in self._recovering:
                    self._latch(k, "soft_limit", name, f"{name} at {x:.3f} mm outside [{lo:g}, {hi:g}] mm", self.all_outputs)
            else:
                self._recovering.discard(name)
        # 2. the command, or the watchdog
        if requested is None and not controlled:
            u = list(self.safe)
        elif requested is None:
            self.missed += 1
            if self.missed >= cfg.watchdog_samples:
                self._latch(k, "watchdog", "", f"no command for {self.missed} samples (limit {cfg.watchdog_samples})", self.all_outputs)
            u = list(self.last_applied)
        else:
            self.missed = 0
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
        # 3. latched faults hold their outputs safe
        word = 0
        if self.latched:
            for f in self.latched.values():
                word |= FAULT_BITS[f.kind]
                for o in f.outputs:
                    i = self._oi[o]
                    u[i] = self.safe[i]
        # soft limit after a reset: no command further out
        for name, direction in outside.items():
            for i in self._axis_outputs.get(name, ()):
                if (u[i] - self.safe[i]) * direction > 0:
                    if not self._outward[i]:
                        self.event(k, "outward_blocked", f"{self.outputs[i]} would drive {name} further outside its travel")
                    self._outward[i] = True
                    u[i] = self.safe[i]
                else:
                    self._outward[i] = False
        self.faults_word = word
        self.last_applied = u
        return u

    def all_safe(self) -> list[float]:
        return list(self.safe)

    # ------------------------------------------------------------------ reset
    def reset(self, k: int) -> dict:
        """Clear the latched faults the rig allows and whose cause is gone; say why the rest stay."""
        cleared, kept = [], {}
        for key, f in list(self.latched.items()):
            if f.kind not in self.cfg.resettable:
                kept[key] = "this rig does not allow it to be cleared"
                continue
            still = self._still_present(f, k)
            if still:
                kept[key] = still
                continue
            del self.latched[key]
            cleared.append(key)
            if f.kind == "soft_limit":
                self._recovering.add(f.source)
        if "watchdog" in cleared:
            self.missed = 0
        self.event(k, "reset", f"cleared {cleared or 'nothing'}" + (f"; kept {kept}" if kept else ""))
        return {"cleared": cleared, "kept": kept}

    def _still_present(self, f: Fault, k: int) -> str | None:
        cfg = self.cfg
        if f.kind == "stale_sensor" and self.silent[f.source] >= self.inputs[f.source].stale_after_samples:
            return f"{f.source} is still silent"
        if f.kind == "force_limit" and self.inputs[cfg.force_input].force_N > cfg.max_force_N:
            return f"force still {self.inputs[cfg.force_input].force_N:.0f} N"
        return None

    def status(self) -> dict:
        return {"latched": {k: {"kind": f.kind, "since_k": f.k, "detail": f.detail, "outputs": sorted(f.outputs)}
                            for k, f in self.latched.items()},
                "missed_commands_in_a_row": self.missed,
                "event_counts": {k: v for k, v in self.event_counts.items() if v}}
