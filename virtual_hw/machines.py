"""The virtual twins of the machines (:data:`drivers.machines.MACHINES`), by machine name.

Each entry is a loader ``(header, drivers, devices_section) -> VirtualRigConfig`` that reads the
rig's ``[devices.*]`` tables for that machine; ``hil virtual NAME`` offers one command per entry.
A new virtual machine is its plant module and one ``@virtual_machine("name")`` on its loader.
"""
from __future__ import annotations

from hilconf import Registry

VIRTUAL = Registry("virtual machine")


def virtual_machine(name: str, help: str = ""):
    return VIRTUAL.register(name, help)
