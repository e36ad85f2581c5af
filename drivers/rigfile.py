"""Reading rig descriptions: the TOML file, ``--set`` overrides, and the tables every side shares.

A rig file is read by two programs: the gateway (``[rig]``, ``[transport]``, ``[drivers.*]``) and,
for a virtual rig, the virtual device process (``[rig]``, ``[transport]``, ``[devices.*]``, and the
encoder resolutions of ``[drivers.*]``, which state the encoders once for both). This module holds
what both need, so neither imports the other.
"""
from __future__ import annotations

import copy
import dataclasses
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hilconf.rigpath import BUILTIN_RIGS_DIR, RIGS_ENV, RigNotFound, find_rig, list_rigs, rig_dirs  # noqa: F401

from .config import Section
from .errors import ConfigError
from .node_status import NODE_NUMBERS
from .transport import TransportConfig
from .machines import MACHINES  # noqa: E402 - the registry of machine kinds


@dataclass(frozen=True)
class RigHeader:
    """``[rig]`` and ``[transport]``: what every reader of a rig file needs."""

    name: str
    machine: str
    description: str
    sample_period_s: float
    heartbeat_every: int
    transport: TransportConfig
    source: str
    nodes: tuple[str, ...] | None = None     # the device nodes on the bus (``[rig] nodes``); None: from the drivers


def rig_path(name_or_path: str | Path) -> Path:
    """The rig file of a name or path (:func:`hilconf.rigpath.find_rig`), as a ConfigError."""
    try:
        return find_rig(name_or_path)
    except RigNotFound as exc:
        raise ConfigError("rig", str(exc)) from None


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


def read_rig_data(name_or_path: str | Path, overrides: Sequence[str] = ()) -> tuple[dict, str]:
    """The rig file as a dict with the overrides applied, and its path."""
    path = rig_path(name_or_path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(str(path), "is not a text file (a rig file is UTF-8 TOML)") from None
    except OSError as exc:
        raise ConfigError(str(path), f"cannot be read: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"is not valid TOML: {exc}") from None
    return apply_overrides(data, overrides), str(path)


#: a rig's name: what its ipc endpoints, lock file and shared-memory segment are named after
MAX_RIG_NAME = 64
RIG_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._-]{0,%d}" % (MAX_RIG_NAME - 1))


def parse_header(top: Section, source: str) -> RigHeader:
    """Read ``[rig]`` and ``[transport]`` from the top-level section (marks them used)."""
    rig = top.get_section("rig")
    name = rig.get_str("name")
    if not RIG_NAME.fullmatch(name):
        raise ConfigError(rig.key("name"), f"{name!r}: a rig's name is 1-{MAX_RIG_NAME} letters, digits, '-', '_' or '.', "
                                           "not starting with '.' or '-' (it names the rig's endpoints, lock and "
                                           "shared memory: no path characters)")
    machine = rig.get_str("machine", choices=tuple(MACHINES.names()))
    description = rig.get_str("description", "")
    period = rig.get_float("sample_period_s", 1e-3, minval=1e-4, maxval=0.1)
    heartbeat = rig.get_int("heartbeat_every_samples", 10, minval=1, maxval=10_000)
    nodes = parse_nodes(rig)
    rig.finish()
    transport = TransportConfig.from_section(top.get_section("transport"))
    if transport.carrier == "shm" and not transport.name:
        transport = dataclasses.replace(transport, name=f"hil-{name}")
    return RigHeader(name, machine, description, period, heartbeat, transport, source, nodes)


def parse_nodes(rig: Section) -> tuple[str, ...] | None:
    """``[rig] nodes``: the device nodes the rig has, by their DBC names (each sends its own heartbeat)."""
    if not rig.has("nodes"):
        rig.get_any("nodes", None)
        return None
    raw = rig.get_any("nodes")
    allowed = ", ".join(NODE_NUMBERS)
    if not isinstance(raw, list) or not raw or not all(isinstance(n, str) for n in raw):
        raise ConfigError(rig.key("nodes"), f"expected a non-empty list of node names ({allowed}), got {raw!r}")
    for n in raw:
        if n not in NODE_NUMBERS:
            raise ConfigError(rig.key("nodes"), f"{n!r} is not a node of the wire schema; allowed: {allowed}")
    if len(set(raw)) != len(raw):
        raise ConfigError(rig.key("nodes"), f"{raw!r} names a node twice")
    return tuple(raw)
