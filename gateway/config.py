"""Rig descriptions as the gateway reads them: ``[rig]``, ``[transport]`` and ``[drivers.*]``.

A rig is named after a built-in file in ``gateway/rigs/`` (``cnc-virtual``) or given as a path.
Top-level tables::

    [rig]        name, machine ("cnc" | "fef"), description, sample_period_s, heartbeat_every_samples
    [transport]  the carrier (see drivers.transport)
    [drivers.N]  one driver each (see drivers.build)
    [devices.N]  the virtual devices' physics (read and checked by virtual_hw, not here)

Every value is range-checked where it is read; an unknown key, a wrong type or a value out of its
range is refused with the dotted key and the allowed range, before anything is opened.
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.build import DriverSpecs, parse_drivers
from drivers.config import Section
from drivers.rigfile import (BUILTIN_RIGS_DIR, MACHINES, apply_overrides, list_rigs, parse_header,
                             parse_override, read_rig_data, rig_path)
from drivers.schema import Schema, load_schema
from drivers.transport import TransportConfig

RIGS_DIR = BUILTIN_RIGS_DIR

__all__ = ["RigConfig", "load_rig", "parse_rig", "list_rigs", "rig_path", "parse_override", "apply_overrides",
           "MACHINES", "RIGS_DIR"]


@dataclass(frozen=True)
class RigConfig:
    name: str
    machine: str
    description: str
    sample_period_s: float
    heartbeat_every: int
    transport: TransportConfig
    drivers: DriverSpecs
    source: str
    data: dict[str, Any] = field(repr=False, default_factory=dict)

    def bus_load(self, schema: Schema | None = None) -> dict:
        return self.drivers.bus_load(schema or load_schema(), self.transport.bitrate, self.sample_period_s)

    def resolved(self) -> dict[str, Any]:
        """The rig as loaded (overrides applied, defaults of the transport filled in)."""
        out = copy.deepcopy(self.data)
        out["transport"] = self.transport.describe()
        out.setdefault("rig", {})["source"] = self.source
        return out


def load_rig(name_or_path: str | Path, overrides: Sequence[str] = (), schema: Schema | None = None) -> RigConfig:
    """Read, override and check a rig description."""
    data, source = read_rig_data(name_or_path, overrides)
    return parse_rig(data, source, schema)


def parse_rig(data: dict, source: str = "<memory>", schema: Schema | None = None) -> RigConfig:
    schema = schema or load_schema()
    top = Section(data, "")
    h = parse_header(top, source)
    drivers = parse_drivers(top.get_section("drivers"), schema, h.sample_period_s, h.heartbeat_every)
    top.get_any("devices", None)  # device tables are read by virtual_hw (the virtual nodes)
    top.finish()
    return RigConfig(h.name, h.machine, h.description, h.sample_period_s, h.heartbeat_every, h.transport,
                     drivers, source, data)
