"""The machines a rig file may name (``[rig] machine``), by name.

A machine is what a rig *is* to the gateway and to the experiments: the drivers it must have to
be that machine (by name and kind), checked when a command that drives it starts, before anything
moves. Its virtual twin, if any, is registered apart in :data:`virtual_hw.machines.VIRTUAL`
(drivers never import virtual_hw; a real machine needs no twin). A new machine is one
:func:`MACHINES.add` here (and, for a virtual rig, one registration there).
"""
from __future__ import annotations

from dataclasses import dataclass

from hilconf import Registry

MACHINES = Registry("machine")


@dataclass(frozen=True)
class Machine:
    """``needs``: (driver name, kind) pairs every rig of this machine has; ``optional``: those a
    rig may add (a dynamometer on the CNC). The docstring's first line is its description."""

    name: str
    description: str
    needs: tuple[tuple[str, str], ...]
    optional: tuple[tuple[str, str], ...] = ()

    def missing(self, kinds: dict[str, str], only: tuple[str, ...] | None = None) -> list[str]:
        """The needed drivers (``name (kind)``) a rig with drivers ``kinds`` (name -> kind) lacks;
        ``only``: check just these names."""
        return [f"{n} ({k})" for n, k in self.needs if (only is None or n in only) and kinds.get(n) != k]


MACHINES.add("cnc", Machine("cnc", "two-axis table-top CNC: x/y encoders and DACs (+ a milling dynamometer)",
                            needs=(("x", "encoder"), ("y", "encoder"), ("u_x", "dac"), ("u_y", "dac")),
                            optional=(("forces", "dynamometer"),)),
             "two-axis table-top CNC")
MACHINES.add("fef", Machine("fef", "FEF ram extruder: ram encoder and DAC, load cell, PMAC feed and I/O",
                            needs=(("ram", "encoder"), ("force", "load_cell"), ("u_ram", "dac")),
                            optional=(("pmac", "pmac_feed"), ("pmac_start", "pmac_start"), ("line", "line_profile"))),
             "Freeze-form Extrusion Fabrication ram extruder")


def need(machine: str, kinds: dict[str, str], what: str, only: tuple[str, ...] | None = None) -> None:
    """Refuse (ValueError naming the missing drivers) a rig without what ``what`` drives."""
    missing = MACHINES.get(machine).missing(kinds, only)
    if missing:
        raise ValueError(f"{what} needs a {machine} rig ({MACHINES.help(machine)}); this rig lacks {', '.join(missing)}")
