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
from drivers.errors import ConfigError
from drivers.transport import TransportConfig

from .protocol import Endpoints, endpoints_from_table
from .safety import SafetyConfig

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
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    gateway: "GatewaySettings" = field(default_factory=lambda: GatewaySettings())

    def bus_load(self, schema: Schema | None = None) -> dict:
        return self.drivers.bus_load(schema or load_schema(), self.transport.bitrate, self.sample_period_s)

    def resolved(self) -> dict[str, Any]:
        """The rig as loaded (overrides applied, defaults of the transport filled in)."""
        out = copy.deepcopy(self.data)
        out["transport"] = self.transport.describe()
        out.setdefault("rig", {})["source"] = self.source
        return out


@dataclass(frozen=True)
class GatewaySettings:
    """``[gateway]``: endpoints and the clocks' budgets."""

    endpoints: Endpoints | None = None
    lockstep_timeout_s: float = 1.0
    measure_budget: float = 0.4
    command_deadline: float = 0.85
    wait_controller_s: float = 10.0
    join_grace_s: float = 0.2

    @classmethod
    def from_section(cls, sec: Section, rig_name: str) -> "GatewaySettings":
        table = {k: sec.get_any(k) for k in ("control", "observe", "status", "tcp_port") if sec.has(k)}
        try:
            eps = endpoints_from_table(rig_name, table)
        except ValueError as exc:
            key, _, msg = str(exc).partition(": ")
            raise ConfigError(key, msg) from None
        out = cls(
            endpoints=eps,
            lockstep_timeout_s=sec.get_float("lockstep_timeout_s", 1.0, above=0.0, maxval=600.0),
            measure_budget=sec.get_float("measure_budget", 0.4, above=0.0, maxval=0.9),
            command_deadline=sec.get_float("command_deadline", 0.85, above=0.0, maxval=0.95),
            wait_controller_s=sec.get_float("wait_controller_s", 10.0, minval=0.0, maxval=3600.0),
            join_grace_s=sec.get_float("join_grace_s", 0.2, minval=0.0, maxval=60.0),
        )
        if out.command_deadline <= out.measure_budget:
            raise ConfigError(sec.key("command_deadline"), f"{out.command_deadline} must be later than measure_budget = {out.measure_budget}")
        sec.finish()
        return out


def load_rig(name_or_path: str | Path, overrides: Sequence[str] = (), schema: Schema | None = None) -> RigConfig:
    """Read, override and check a rig description."""
    data, source = read_rig_data(name_or_path, overrides)
    return parse_rig(data, source, schema)


def parse_rig(data: dict, source: str = "<memory>", schema: Schema | None = None) -> RigConfig:
    schema = schema or load_schema()
    top = Section(data, "")
    h = parse_header(top, source)
    drivers = parse_drivers(top.get_section("drivers"), schema, h.sample_period_s, h.heartbeat_every, h.nodes)
    inputs = {s.name: s.kind for s in drivers.specs if s.kind != "dac"}
    outputs = tuple(s.name for s in drivers.specs if s.kind == "dac")
    safety = SafetyConfig.from_section(top.get_section("safety", {}), inputs, outputs)
    gw = GatewaySettings.from_section(top.get_section("gateway", {}), h.name)
    top.get_any("devices", None)  # device tables are read by virtual_hw (the virtual nodes)
    top.finish()
    return RigConfig(h.name, h.machine, h.description, h.sample_period_s, h.heartbeat_every, h.transport,
                     drivers, source, data, safety, gw)
