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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from drivers.build import OUTPUT_KINDS, DriverSpecs, parse_drivers
from drivers.config import Section
from drivers.rigfile import (BUILTIN_RIGS_DIR, MACHINES, apply_overrides, list_rigs, parse_header,
                             parse_override, read_rig_data, rig_path)
from drivers.schema import Schema, load_schema
from drivers.errors import ConfigError
from drivers.transport import TransportConfig

from hilconf import SettingsError, derived, setting
from hilconf.shm import store_order_refusal

from hillink.protocol import Endpoints, endpoints_from_table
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
    """``[gateway]``: endpoints and the clocks' budgets (fractions of the sample period)."""

    control: str | None = setting(None, doc="the controller's endpoint (default ipc in the temp directory)")
    observe: str | None = setting(None, doc="the observers' endpoint")
    status: str | None = setting(None, doc="the status endpoint")
    tcp_port: int | None = setting(None, minval=1024, maxval=65533, doc="serve the three on TCP ports from this one")
    curve_public_key: str | None = setting(None, doc="the gateway's CURVE public key (`hil keys init`): required for TCP endpoints")
    curve_secret_file: str | None = setting(None, doc="the gateway's secret key file (default: the key directory's gateway.key_secret)")
    curve_clients_dir: str | None = setting(None, doc="the allowed clients' public keys (default: the key directory's clients/)")
    client_secret_file: str | None = setting(None, doc="a client's secret key file (default: the key directory's client.key_secret)")
    lockstep_timeout_s: float = setting(1.0, unit="s", above=0.0, maxval=600.0,
                                        doc="lockstep: the longest wait for a device answer or a command")
    measure_budget: float = setting(0.4, unit="period", above=0.0, maxval=0.9,
                                    doc="realtime: how long after SYNC the measurements are collected")
    command_deadline: float = setting(0.85, unit="period", above=0.0, maxval=0.95,
                                      doc="realtime: how long after SYNC a command is waited for")
    wait_controller_s: float = setting(10.0, unit="s", minval=0.0, maxval=3600.0,
                                       doc="lockstep: how long the first sample waits for a controller")
    join_grace_s: float = setting(0.2, unit="s", minval=0.0, maxval=60.0,
                                  doc="how long the device join waits for late nodes")
    record_writer: str = setting("auto", choices=("auto", "thread", "process"),
                                 doc="who writes the record: a process of its own, or a thread of the gateway (its h5py "
                                     "calls hold the loop's GIL ~4-7 ms every 50 ms); auto: the process on x86-64 "
                                     "(it reads the ring without locks), else the thread (docs/gateway.md, Recording)")
    record_rotate_s: float = setting(0.0, unit="s", minval=0.0, maxval=30 * 86400.0,
                                     doc="start a new part of the record after this long (0: one file); each part "
                                         "is RECORD-NNNN.h5, readable on its own")
    record_rotate_mb: float = setting(0.0, unit="MB", minval=0.0, maxval=1e7,
                                      doc="start a new part of the record once the current one is this big (0: no limit)")
    endpoints: Endpoints | None = derived(None, doc="from control/observe/status/tcp_port and the rig's name")

    def __post_init__(self):
        if self.command_deadline <= self.measure_budget:
            raise SettingsError("command_deadline", f"{self.command_deadline} must be later than measure_budget = {self.measure_budget}")
        why = store_order_refusal()
        if self.record_writer == "process" and why:
            raise SettingsError("record_writer", f"'process' is not allowed here: {why}; allowed: thread, auto")
        if self.record_writer == "auto":        # resolved at load: what runs is what the settings say
            object.__setattr__(self, "record_writer", "thread" if why else "process")

    def check(self, rig_name: str, path: str) -> "GatewaySettings":
        table = {k: getattr(self, k) for k in ("control", "observe", "status", "tcp_port", "curve_public_key",
                                               "client_secret_file") if getattr(self, k) is not None}
        try:
            eps = endpoints_from_table(rig_name, table)
        except ValueError as exc:
            key, _, msg = str(exc).partition(": ")
            raise ConfigError(key, msg) from None
        return replace(self, endpoints=eps)


def load_rig(name_or_path: str | Path, overrides: Sequence[str] = (), schema: Schema | None = None) -> RigConfig:
    """Read, override and check a rig description."""
    data, source = read_rig_data(name_or_path, overrides)
    return parse_rig(data, source, schema)


def parse_rig(data: dict, source: str = "<memory>", schema: Schema | None = None) -> RigConfig:
    schema = schema or load_schema()
    top = Section(data, "")
    h = parse_header(top, source)
    drivers = parse_drivers(top.get_section("drivers"), schema, h.sample_period_s, h.heartbeat_every, h.nodes)
    inputs = {s.name: s.kind for s in drivers.specs if s.kind not in OUTPUT_KINDS}
    outputs = tuple(s.name for s in drivers.specs if s.kind == "dac")
    safety = SafetyConfig.from_section(top.get_section("safety", {}), inputs, outputs)
    gw = top.get_section("gateway", {}).load(GatewaySettings, h.name)
    top.get_any("devices", None)  # device tables are read by virtual_hw (the virtual nodes)
    top.finish()
    return RigConfig(h.name, h.machine, h.description, h.sample_period_s, h.heartbeat_every, h.transport,
                     drivers, source, data, safety, gw)
