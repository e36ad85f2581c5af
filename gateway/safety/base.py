"""What every interlock is, and the registry a new one joins (:func:`interlock`).

An interlock is one module: its settings (a frozen dataclass of :func:`hilconf.setting` fields,
with ``check(io, path)`` against the rig) and its :class:`Interlock` subclass, registered with
``@interlock("kind", SettingsClass)``. The built-in ones are the modules beside this one
(imported by the package); a lab's is found through the entry-point group ``hil.interlocks``
(:data:`ENTRY_POINTS`, imported when a rig is loaded).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.errors import ConfigError

#: kind -> (settings class, interlock class): what a ``[safety.<name>]`` table's ``kind`` chooses
INTERLOCKS: dict[str, tuple[type, type]] = {}
#: fault kind -> its bit in the record's per-sample ``faults`` word (``uint16``: at most 16 kinds), in
#: the order the interlocks registered (the built-ins first, so their bits never move)
FAULT_BITS: dict[str, int] = {}
MAX_FAULT_KINDS = 16
#: Event kinds besides the faults: interventions and the service's own events (recorded, counted).
ROUTINE_KINDS = ("non_finite", "clamped", "outward_blocked", "reset", "overrun", "controller",
                 "out_of_step", "retract", "resumed", "input_jump", "program_start", "hold_expired",
                 "slew_limited", "joined", "waiting", "bus_state")
#: the longest event kind the record holds (its events' ``kind`` is 24 bytes)
MAX_KIND_CHARS = 24
#: the entry-point group of interlocks in other packages: ``kind = "module"`` (the module registers)
ENTRY_POINTS = "hil.interlocks"


def interlock(kind: str, settings_cls: type):
    """Class decorator: register an :class:`Interlock` subclass as ``[safety.<name>] kind = KIND``."""
    def deco(cls):
        if not (isinstance(cls, type) and issubclass(cls, Interlock)):
            raise TypeError(f"@interlock({kind!r}) decorates an Interlock subclass, not {cls!r}")
        if not cls.fault or not cls.fault.isidentifier():
            raise TypeError(f"{cls.__name__}.fault must name the fault kind it latches (an identifier), got {cls.fault!r}")
        if cls.fault in ROUTINE_KINDS or len(cls.fault) > MAX_KIND_CHARS:
            raise ValueError(f"{cls.__name__}.fault {cls.fault!r}: not a routine event kind ({', '.join(ROUTINE_KINDS)}) "
                             f"and at most {MAX_KIND_CHARS} characters (the record's event kinds)")
        other = [c for _, c in INTERLOCKS.values() if c.fault == cls.fault and c is not cls]
        if other:
            raise ValueError(f"{cls.__name__}.fault {cls.fault!r} is {other[0].__name__}'s fault kind already: "
                             "each interlock latches its own")
        if kind in INTERLOCKS and INTERLOCKS[kind][1] is not cls:
            raise ValueError(f"interlock kind {kind!r} is registered already, by {INTERLOCKS[kind][1].__module__}")
        if cls.fault not in FAULT_BITS:
            if len(FAULT_BITS) >= MAX_FAULT_KINDS:
                raise ValueError(f"fault kind {cls.fault!r}: the record's faults word holds {MAX_FAULT_KINDS} kinds, "
                                 f"all taken ({', '.join(FAULT_BITS)})")
            FAULT_BITS[cls.fault] = 1 << len(FAULT_BITS)
        INTERLOCKS[kind] = (settings_cls, cls)
        return cls
    return deco


def fault_kinds() -> tuple[str, ...]:
    """Every fault kind an interlock can latch, in bit order."""
    return tuple(FAULT_BITS)


@dataclass(frozen=True)
class RigIO:
    """What interlock settings are checked against: input driver name -> kind, the DAC outputs."""

    inputs: dict
    outputs: tuple




# Each interlock's settings are declared once (unit, range, meaning) with hilconf.setting; the
# loader checks types and ranges, ``check(io, path)`` checks names against the rig and fills the
# defaults that depend on it (all outputs). The helpers below are for those checks.
def need_outputs(key: str, outs: tuple, io: RigIO) -> tuple:
    if not outs:
        return tuple(io.outputs)
    bad = [o for o in outs if o not in io.outputs]
    if bad:
        raise ConfigError(key, f"{bad[0]!r} is not an output of this rig; outputs: {', '.join(io.outputs)}")
    return tuple(outs)


def need_input(key: str, name: str, io: RigIO, kinds: tuple) -> None:
    if io.inputs.get(name) not in kinds:
        have = ", ".join(f"{i} ({k})" for i, k in io.inputs.items())
        raise ConfigError(key, f"{name!r} is not a {'/'.join(kinds)} input of this rig; inputs: {have}")


def in_codes(step_V: float, outputs, quantum_V: dict) -> list:
    """A step (V) per output in whole codes of its DAC (``quantum_V``: V a code; at least one code:
    a step below it would never move), so the quantised output steps no more than ``step_V``."""
    return [max(1, math.floor(step_V / quantum_V[o] + 1e-9)) * quantum_V[o] if quantum_V.get(o) else step_V
            for o in outputs]


def toward(v: float, target: float, step: float) -> float:
    """``v`` moved towards ``target`` by at most ``step``."""
    return target if abs(v - target) <= step else (v - step if v > target else v + step)


def at(path: str, name: str) -> str:
    """The dotted key of ``name`` in the table at ``path`` (for error messages)."""
    return f"{path}.{name}" if path else name



class Interlock:
    """One rule, with a fixed set of hooks the supervisor calls (it never asks which class an
    interlock is). Per sample, in this order:

    - :meth:`check` ``(k)``: on the measurements, latching through ``self.sup.latch``;
    - :meth:`command` ``(k, requested, controlled)``: on the command (None: none came);
    - :meth:`act` ``(f, u, k)``: while its fault ``f`` is latched, put ``f``'s outputs at the safe action;
    - :meth:`limit` ``(u, k)``: after every hold, refuse what must not be applied even unlatched.

    And on transitions: :meth:`still_present` (why a reset may not clear its fault), :meth:`cleared`
    (a reset cleared it), :meth:`input_jumped` (an input came back from silence elsewhere),
    :meth:`failed` (a part outside the loop failed: ``what`` is ``"controller"`` (it said so in
    its bye) or ``"recorder"`` (the record cannot be written)),
    :meth:`attach` (the gateway's frame dispatcher), :meth:`attach_transport` (its device bus). Only the hooks a class overrides are called
    per sample. Class attributes: ``fault`` (the fault kind it latches: a bit of the record's
    faults word), ``always`` (every rig has one, with default settings when its table is left out:
    at most one then), ``last`` (its :meth:`limit` runs after every other one's), ``ramps_to_safe``
    (its fault's :meth:`act` ramps rather than steps: the slew limit; the outputs a fault without
    it holds are in the supervisor's ``fault_held``). A fault latched in :meth:`limit` acts in the
    same sample."""

    fault = ""
    always = False
    last = False
    ramps_to_safe = False

    def __init__(self, name: str, settings, sup: "SafetySupervisor"):
        self.name = name
        self.s = settings
        self.sup = sup

    def check(self, k: int) -> None:
        pass

    def command(self, k: int, requested, controlled: bool) -> None:
        pass

    def limit(self, u: list, k: int) -> None:
        pass

    def cleared(self, f: "Fault", k: int) -> None:
        pass

    def input_jumped(self, k: int, name: str, detail: str, outputs) -> None:
        pass

    def failed(self, k: int, what: str, detail: str) -> None:
        pass

    def attach(self, dispatcher) -> None:
        pass

    def attach_transport(self, bus) -> None:
        pass

    def still_present(self, f: "Fault", k: int) -> str | None:
        return None

    def act(self, f: "Fault", u: list, k: int) -> None:
        sup = self.sup
        for i in f.outputs_i:
            u[i] = sup.safe[i]


@dataclass
class Fault:
    kind: str
    source: str
    k: int
    detail: str
    outputs: frozenset
    outputs_i: tuple = ()
    interlock: Interlock | None = None

    def __repr__(self) -> str:
        return f"Fault({self.key!r}, k={self.k}, {self.detail!r})"

    @property
    def key(self) -> str:
        return self.kind if not self.source else f"{self.kind}:{self.source}"
