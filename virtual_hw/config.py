"""Rig descriptions as the virtual devices read them: ``[rig]``, ``[transport]``, ``[devices.*]``.

The sensor scales (encoder resolution, load-cell gain and offset, PMAC analog scales) are read from
the rig's ``[drivers.*]`` tables: a rig states its instruments once, and the virtual device then
produces exactly the counts the real one would for the gateway's drivers.

``[devices.cnc]`` (+ ``.friction``), ``[devices.milling]``, ``[devices.fef]`` (+ ``.friction``,
``.bubbles``), ``[devices.pmac]``, ``[devices.line_sensor]``, ``[devices.faults]`` and ``[devices.sync]``: every key is optional and range-checked;
the defaults are in :mod:`virtual_hw.cnc`, :mod:`virtual_hw.milling`, :mod:`virtual_hw.extruder`,
:mod:`virtual_hw.pmac`, :mod:`virtual_hw.node` (fault injection, the SYNC policy).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from drivers.build import DriverSpecs, parse_drivers
from drivers.config import Section
from drivers.errors import ConfigError
from drivers.machines import MACHINES
from drivers.rigfile import RigHeader, parse_header, read_rig_data
from drivers.schema import Schema, load_schema

from .cnc import CncParams, VirtualCnc
from .extruder import PASTES, ExtruderParams
from .fef import FefScales, LineSensorParams, VirtualFef
from .machines import VIRTUAL, virtual_machine
from .milling import MillingParams
from .node import FaultInjection, SyncPolicy
from .pmac import DashProgram


@dataclass(frozen=True)
class VirtualRigConfig:
    header: RigHeader
    drivers: DriverSpecs
    cnc: CncParams | None = None
    fef: ExtruderParams | None = None
    pmac: DashProgram | None = None
    scales: FefScales | None = None
    faults: FaultInjection = FaultInjection()
    sync: SyncPolicy = SyncPolicy()
    start_frame: bool = False                     # the rig has a pmac_start output
    line_sensor: LineSensorParams | None = None   # the rig has a line_profile input
    line_every_samples: int = 10                  # ... reporting this often

    def build(self, schema: Schema | None = None):
        schema = schema or load_schema()
        T = self.header.sample_period_s
        if self.header.machine == "cnc":
            return VirtualCnc(self.cnc, schema, T)
        return VirtualFef(self.fef, self.pmac, self.scales, schema, T, self.start_frame, self.line_sensor,
                          self.line_every_samples)

    def describe(self) -> dict:
        d = {"machine": self.header.machine, "sample_period_s": self.header.sample_period_s}
        for k in ("cnc", "fef", "pmac", "scales", "faults", "sync", "line_sensor"):
            v = getattr(self, k)
            if v is not None:
                d[k] = asdict(v)
        if self.fef is not None:                 # the paste preset's line, and the program's length
            d["paste_preset"] = asdict(PASTES[self.fef.paste])
        if self.pmac is not None:
            d["pmac_duration_s"] = self.pmac.duration_s
        return d


def _driver(specs: DriverSpecs, kind: str, message: str, signal: str | None = None, required: bool = True):
    for s in specs.specs:
        if s.kind == kind and s.config.message == message and (signal is None or getattr(s.config, "signal", None) == signal):
            return s.config
    if not required:
        return None
    raise ConfigError("drivers", f"a virtual rig needs a {kind} driver on {message}{'.' + signal if signal else ''} for its scale")


def load_virtual_rig(name_or_path: str | Path, overrides: Sequence[str] = (), machine: str | None = None,
                     schema: Schema | None = None) -> VirtualRigConfig:
    data, source = read_rig_data(name_or_path, overrides)
    schema = schema or load_schema()
    top = Section(data, "")
    h = parse_header(top, source)
    if machine is not None and h.machine != machine:
        raise ConfigError("rig.machine", f"rig {h.name!r} is a {h.machine} rig, not a {machine} rig")
    drivers = parse_drivers(top.get_section("drivers"), schema, h.sample_period_s, h.heartbeat_every, h.nodes)
    dev = top.get_section("devices", {})
    faults = dev.get_section("faults", {}).load(FaultInjection)
    sync = dev.get_section("sync", {}).load(SyncPolicy)
    top.get_any("gateway", None)   # the gateway's tables: read and checked by the gateway
    top.get_any("safety", None)
    top.finish()
    if h.machine not in VIRTUAL:
        raise ConfigError("rig.machine", f"{h.machine!r} ({MACHINES.help(h.machine)}) has no virtual twin; "
                                         f"virtual machines: {', '.join(VIRTUAL.names())}")
    cfg = VIRTUAL.get(h.machine)(h, drivers, dev, faults)
    dev.finish()
    return replace(cfg, sync=sync)


@virtual_machine("cnc", "the two-axis table-top CNC (+ micro end milling and its dynamometer)")
def _cnc(h: RigHeader, drivers: DriverSpecs, dev: Section, faults: FaultInjection) -> VirtualRigConfig:
    ex = _driver(drivers, "encoder", "CNC_ENCODER", "x_counts")
    ey = _driver(drivers, "encoder", "CNC_ENCODER", "y_counts")
    head = tuple(_driver(drivers, "dac", "CNC_SPINDLE", sig, required=False) for sig in ("u_spindle", "u_z"))
    milling = dev.get_section("milling", {}).load(MillingParams, head)
    cnc = dev.get_section("cnc", {}).load(CncParams, (ex.resolution_mm, ey.resolution_mm, milling))
    return VirtualRigConfig(h, drivers, cnc=cnc, faults=faults)


@virtual_machine("fef", "the FEF ram extruder (ram, paste, air bubbles, load cell, PMAC)")
def _fef(h: RigHeader, drivers: DriverSpecs, dev: Section, faults: FaultInjection) -> VirtualRigConfig:
    ram = _driver(drivers, "encoder", "RAM_ENCODER", "ram_counts")
    lc = _driver(drivers, "load_cell", "LOAD_CELL")
    pm = _driver(drivers, "pmac_feed", "PMAC_FEED")
    fef = dev.get_section("fef", {}).load(ExtruderParams)
    prog = dev.get_section("pmac", {}).load(DashProgram)
    scales = FefScales(ram.resolution_mm, lc.gain_N_per_count, lc.offset_counts, pm.feed_mm_s_per_count,
                       pm.ram_ref_mm_s_per_count)
    kinds = {s.kind for s in drivers.specs}
    ls = dev.get_section("line_sensor", {}).load(LineSensorParams)
    if "line_profile" in kinds and ls.offset_mm > prog.gap_mm:
        raise ConfigError("devices.line_sensor.offset_mm", f"{ls.offset_mm} mm behind the nozzle, the sensor would not "
                          f"see the last {ls.offset_mm - prog.gap_mm:g} mm of a dash: the table travels only "
                          f"devices.pmac.gap_mm = {prog.gap_mm} mm past it (allowed: offset_mm <= gap_mm)")
    line = _driver(drivers, "line_profile", "LINE_PROFILE") if "line_profile" in kinds else None
    return VirtualRigConfig(h, drivers, fef=fef, pmac=prog, scales=scales, faults=faults,
                            start_frame="pmac_start" in kinds, line_sensor=ls if line else None,
                            line_every_samples=line.every_samples if line else 10)
