"""Command-line arguments declared once: an :class:`Arg` is one ``add_argument`` call, and the groups
every command line of the project shares (a rig and its ``--set`` overrides, ``--json``, a run's
mode and record) are defined here, so each package's parser (``hil``, ``python -m virtual_hw``,
``python -m experiments``) takes them the same way."""
from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Arg:
    """One ``add_argument`` call, declared once and given to every parser that takes it."""
    flags: tuple[str, ...]
    options: dict[str, Any]

    def add_to(self, p: argparse.ArgumentParser) -> None:
        p.add_argument(*self.flags, **self.options)


def arg(*flags: str, **options: Any) -> Arg:
    return Arg(flags, options)


def add(p: argparse.ArgumentParser, *arguments: "Arg | tuple[Arg, ...]") -> argparse.ArgumentParser:
    """Add each argument (or group of them) to ``p``."""
    for a in arguments:
        for one in (a if isinstance(a, tuple) else (a,)):
            one.add_to(p)
    return p


#: ``--set dotted.key=value``, repeatable: the rig's values, into ``args.overrides``
OVERRIDES = arg("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                help="override one rig value, e.g. --set transport.channel=can1 (repeatable)")
JSON = arg("--json", action="store_true", help="print the result as JSON")


def rig(default: str | None = None) -> tuple[Arg, ...]:
    """``--rig`` (required, or with a default) and its ``--set`` overrides."""
    return (arg("--rig", required=default is None, default=default,
                help="built-in rig name (see `hil rigs`) or a path to a rig .toml"
                     + (f" (default {default})" if default else "")),
            OVERRIDES)


RIG = rig()
#: how a run through the gateway is clocked, and where its record goes
RUN = (arg("--mode", choices=("lockstep", "realtime"), default="lockstep",
           help="lockstep (deterministic, as fast as the processes go) or realtime (default lockstep)"),
       arg("--record", default=None, help="keep the record here (HDF5)"))
