"""Rig descriptions: TOML files checked at load, with ``--set dotted.key=value`` overrides.

A rig is named after a built-in file in ``gateway/rigs/`` (``cnc-virtual``) or given as a path.
Top-level tables::

    [rig]        name, machine ("cnc" | "fef"), description, sample_period_s, heartbeat_every_samples
    [transport]  the carrier (see drivers.transport)
    [drivers.N]  one driver each (see drivers.build)

Every value is range-checked where it is read; an unknown key, a wrong type or a value out of its
range is refused with the dotted key and the allowed range, before anything is opened.
"""
from __future__ import annotations

import copy
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.config import Section
from drivers.errors import ConfigError
from drivers.build import DriverSpecs, parse_drivers
from drivers.schema import Schema, load_schema
from drivers.transport import TransportConfig

RIGS_DIR = Path(__file__).with_name("rigs")
MACHINES = ("cnc", "fef")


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


def list_rigs() -> list[str]:
    return sorted(p.stem for p in RIGS_DIR.glob("*.toml"))


def rig_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ConfigError("rig", f"rig file {p} does not exist")
        return p
    cand = RIGS_DIR / f"{name_or_path}.toml"
    if not cand.is_file():
        raise ConfigError("rig", f"no rig named {name_or_path!r}; built-in rigs: {', '.join(list_rigs())} (or give a path to a .toml file)")
    return cand


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"a.b.c=value"`` -> (["a", "b", "c"], value); value read as TOML, else as a plain string."""
    if "=" not in text:
        raise ConfigError("--set", f"{text!r} is not KEY=VALUE (for example drivers.x.resolution_mm=1e-4)")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError("--set", f"{text!r}: the key must be dotted names, for example transport.channel=can1")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def apply_overrides(data: dict, overrides: Sequence[str]) -> dict:
    """Apply ``--set`` overrides to a copy of ``data``. The tables on the path must exist."""
    out = copy.deepcopy(data)
    for text in overrides:
        path, value = parse_override(text)
        node = out
        for i, part in enumerate(path[:-1]):
            nxt = node.get(part)
            if not isinstance(nxt, dict):
                have = ", ".join(k for k, v in node.items() if isinstance(v, dict)) or "(none)"
                raise ConfigError(".".join(path[: i + 1]), f"no such table in the rig (--set {text}); tables here: {have}")
            node = nxt
        node[path[-1]] = value
    return out


def load_rig(name_or_path: str | Path, overrides: Sequence[str] = (), schema: Schema | None = None) -> RigConfig:
    """Read, override and check a rig description."""
    path = rig_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"is not valid TOML: {exc}") from None
    data = apply_overrides(data, overrides)
    return parse_rig(data, str(path), schema)


def parse_rig(data: dict, source: str = "<memory>", schema: Schema | None = None) -> RigConfig:
    schema = schema or load_schema()
    top = Section(data, "")
    rig = top.get_section("rig")
    name = rig.get_str("name")
    machine = rig.get_str("machine", choices=MACHINES)
    description = rig.get_str("description", "")
    period = rig.get_float("sample_period_s", 1e-3, minval=1e-4, maxval=0.1)
    heartbeat = rig.get_int("heartbeat_every_samples", 10, minval=1, maxval=10_000)
    rig.finish()
    transport = TransportConfig.from_section(top.get_section("transport"))
    drivers = parse_drivers(top.get_section("drivers"), schema, period, heartbeat)
    top.get_any("devices", None)  # device tables are read by virtual_hw (the virtual nodes)
    top.finish()
    return RigConfig(name, machine, description, period, heartbeat, transport, drivers, source, data)
